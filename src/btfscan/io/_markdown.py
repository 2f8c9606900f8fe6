"""Generated blocks in Markdown pages: a command's output between two marker comments.

A page such as ``docs/quality.md`` mixes hand-written text with tables a command writes. The
command owns only the text between its start and end markers; everything around them is kept.
The page is written to a temporary name and renamed into place (``docs/conventions.md``,
"Outputs").

>>> import tempfile, os
>>> path = os.path.join(tempfile.mkdtemp(), "page.md")
>>> _ = open(path, "w").write("# Notes\\n\\nhand-written\\n")
>>> _ = write_markdown_block(path, "| a |", start="<!-- t:start -->", end="<!-- t:end -->", heading="## Table")
>>> _ = write_markdown_block(path, "| b |", start="<!-- t:start -->", end="<!-- t:end -->", heading="## Table")
>>> print(open(path).read(), end="")
# Notes
<BLANKLINE>
hand-written
<BLANKLINE>
## Table
<BLANKLINE>
<!-- t:start -->
| b |
<!-- t:end -->
>>> read_markdown_block(path, start="<!-- t:start -->", end="<!-- t:end -->")
'| b |'
"""

from __future__ import annotations

import os
from pathlib import Path


def read_markdown_block(path: str | os.PathLike, *, start: str, end: str) -> str | None:
    """The text between the ``start`` and ``end`` markers of ``path`` (without the newline after
    ``start`` and before ``end``), or None when the file or the markers are absent."""
    p = Path(path)
    if not p.exists():
        return None
    text = p.read_text(encoding="utf-8")
    a = text.find(start)
    b = text.find(end, a + len(start)) if a >= 0 else -1
    if a < 0 or b < 0:
        return None
    body = text[a + len(start) : b]
    body = body[1:] if body.startswith("\n") else body
    return body[:-1] if body.endswith("\n") else body


def write_markdown_block(
    path: str | os.PathLike,
    body: str,
    *,
    start: str,
    end: str,
    heading: str | None = None,
    page: str | None = None,
) -> Path:
    """Write ``start``, ``body`` and ``end`` (one line break between each) into the Markdown page ``path``.

    An existing block between the markers is replaced and the text around it kept; a page without
    the markers gets the block appended (after ``heading`` when given); a missing page is
    ``page.format(block=...)`` when ``page`` is given, else the block alone (after ``heading``).
    Returns the path.
    """
    p = Path(path)
    block = f"{start}\n{body}\n{end}"
    text = p.read_text(encoding="utf-8") if p.exists() else None
    if text is not None and start in text and end in text[text.index(start) :]:
        a = text.index(start)
        b = text.index(end, a) + len(end)
        text = text[:a] + block + text[b:]
    elif text is None and page is not None:
        text = page.format(block=block)
    else:
        text = (text or "").rstrip("\n") + "\n\n" + (f"{heading}\n\n" if heading else "") + block + "\n"
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".partial")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, p)
    return p
