"""Pages served on localhost: the WebGL2 BTF viewer (``btfscan view``, ``docs/viewer.md``), the paper's
2AFC realism study (``btfscan study``, paper §V, ``docs/study.md``) and the shared server pieces (uvicorn
with Starlette).

``serve`` runs an app until Ctrl-C and then its shutdown hooks; ``running`` runs one in a background
thread for tests and scripts; ``static_route`` serves only the regular files under one folder (no
path traversal, no listing); ``BodySizeLimit`` answers 413 to an oversized request body.

>>> from starlette.applications import Starlette
>>> from btfscan.web import BodySizeLimit, running, static_route
>>> import urllib.request, urllib.error, pathlib, tempfile
>>> root = pathlib.Path(tempfile.mkdtemp())
>>> _ = (root / "a.txt").write_text("A")
>>> app = BodySizeLimit(Starlette(routes=[static_route("/files", root)]), max_body=16)
>>> with running(app) as url:
...     ok = urllib.request.urlopen(url + "files/a.txt").read()
...     try:
...         urllib.request.urlopen(url + "files/..%2F..%2Fetc%2Fpasswd")
...     except urllib.error.HTTPError as e:
...         refused = e.code
>>> ok, refused
(b'A', 404)
"""

from __future__ import annotations

import importlib
from typing import Any

#: Public name -> the private module that defines it (a new public name gets its line here). Imported
#: on first use, so that the command line (``btfscan --help``) and a page's server load only what
#: they need.
_EXPORTS: dict[str, str] = {
    # shared server pieces
    "DEFAULT_MAX_BODY": "_server",
    "BodySizeLimit": "_server",
    "open_browser": "_server",
    "running": "_server",
    "serve": "_server",
    "static_route": "_server",
    # the 2AFC realism study (paper §V, docs/study.md)
    "DEFAULT_SCENES": "_study",
    "STUDY_QUESTION": "_study",
    "AnswerStore": "_study",
    "Study": "_study",
    "StudyPair": "_study",
    "Trial": "_study",
    "binomial_summary": "_study",
    "create_study": "_study",
    "format_results": "_study",
    "load_study": "_study",
    "participant_plan": "_study",
    "participant_seed": "_study",
    "study_pair": "_study",
    "study_results": "_study",
    # the study's web app
    "STUDY_MAX_BODY": "_study_app",
    "results_html": "_study_app",
    "study_app": "_study_app",
    # the WebGL2 BTF viewer (docs/viewer.md)
    "VIEWER_COMPONENTS": "_viewer",
    "ViewerBtf": "_viewer",
    "ViewerSlices": "_viewer",
    "environment_blob": "_viewer",
    "load_viewer_btf": "_viewer",
    "load_viewer_slices": "_viewer",
    "load_viewer_source": "_viewer",
    "mesh_blob": "_viewer",
    "pack": "_viewer",
    "srgb_lut": "_viewer",
    "viewer_app": "_viewer",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'btfscan.web' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"btfscan.web.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
