"""One command-line style (CONTRIBUTING.md, "Command-line style"): options, exit codes, stdout/stderr, pipes, Ctrl-C."""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from btfscan.cli import build_parser, main

#: Options that name an output: a command that has one writes, and so takes --force.
OUTPUT_OPTIONS = {"--out", "--json", "--png", "--report"}


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def _options(p: argparse.ArgumentParser) -> set[str]:
    return {o for a in p._actions for o in a.option_strings}


def test_every_command_has_quiet_and_every_writer_force():
    cmds = _subcommands()
    assert {"materials", "reference", "sparse", "simulate", "process", "reconstruct", "evaluate", "export",
            "import", "quality-table", "compare-methods", "design-study", "process-accuracy"} <= set(cmds)
    writers = set()
    for name, p in cmds.items():
        opts = _options(p)
        assert "--quiet" in opts, name
        assert "--no-progress" not in opts, name
        if opts & OUTPUT_OPTIONS:
            assert "--force" in opts, name
            writers.add(name)
    assert {"reference", "sparse", "simulate", "process", "reconstruct", "export", "import", "evaluate",
            "quality-table", "compare-methods", "design-study"} <= writers
    assert "--force" not in _options(cmds["materials"])


def test_one_name_per_quantity():
    """The arm offset is --arm-offset (one value) or --arm-offsets (several); a picture file is --png."""
    for name, p in _subcommands().items():
        opts = _options(p)
        assert not opts & {"--alpha", "--alphas", "--plot", "--no-progress"}, name


def test_help_texts_speak_of_the_code_not_its_history():
    for name, p in _subcommands().items():
        text = p.format_help()
        # history (tracker numbers, team roles) and the internal design notes are not user documentation
        assert not re.search(r"\bissue\s*\d", text, re.IGNORECASE), name
        assert not re.search(r"\bS[P]EC\b", text), name
        assert not re.search(r"e[n]gineer|o[w]ner:", text, re.IGNORECASE), name


def test_stdout_has_the_output_path_and_stderr_the_messages(tmp_path, capsys):
    out = tmp_path / "r.zarr"
    assert main(["reference", "lambert-white", "--size", "1", "--out", str(out)]) == 0
    io = capsys.readouterr()
    assert io.out == f"{out}\n"
    assert str(out) not in io.err


def test_exit_codes(tmp_path, capsys):
    # usage errors (argparse and option values): 2, message on stderr, nothing on stdout
    assert main(["reference", "lambert-white"]) == 2
    io = capsys.readouterr()
    assert "usage:" in io.err and "--size" in io.err and io.out == ""
    assert main(["reference", "lambert-white", "--size", "0", "--out", str(tmp_path / "a.zarr")]) == 2
    assert "--size must be a positive" in capsys.readouterr().err
    assert main(["no-such-command"]) == 2
    capsys.readouterr()
    # bad input data (a BtfscanError): 1, one line naming the file
    missing = tmp_path / "missing.zarr"
    assert main(["reconstruct", str(missing), "--out", str(tmp_path / "b.zarr")]) == 1
    io = capsys.readouterr()
    assert io.out == "" and io.err.count("\n") == 1
    assert io.err.startswith("btfscan reconstruct: error: ") and str(missing) in io.err
    # --help and --version: 0
    assert main(["--version"]) == 0
    assert "btfscan" in capsys.readouterr().out
    assert main(["materials", "--help"]) == 0
    assert "usage:" in capsys.readouterr().out


def test_ctrl_c_in_process_exits_130_without_traceback(monkeypatch, capsys):
    import btfscan.materials

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(btfscan.materials, "list_materials", interrupted)
    assert main(["materials"]) == 130
    io = capsys.readouterr()
    assert "interrupted" in io.err and "Traceback" not in io.err


def _btfscan(*args: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "0"}
    return subprocess.Popen([sys.executable, "-m", "btfscan", *args], env=env, stderr=subprocess.PIPE,
                            text=True, **kw)


def test_closed_pipe_is_quiet():
    """``btfscan materials | head -0``: the reader is gone before the first line; exit 0, no traceback."""
    p = _btfscan("materials", stdout=subprocess.PIPE)
    p.stdout.close()  # as `head` does when it has read enough
    err = p.stderr.read()
    assert p.wait(timeout=120) == 0, err
    assert "Traceback" not in err and "BrokenPipe" not in err and err == ""


def test_shell_pipe_to_head():
    r = subprocess.run(["bash", "-c", f"{sys.executable} -m btfscan materials | head -1; exit ${{PIPESTATUS[0]}}"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.count("\n") == 1 and r.stderr == ""


def test_sigint_exits_130_and_leaves_no_output(tmp_path):
    out = tmp_path / "big.zarr"
    p = _btfscan("reference", "fabric38", "--size", "96", "--out", str(out), "--quiet", stdout=subprocess.PIPE)
    part = Path(str(out) + ".partial")
    deadline = time.monotonic() + 120
    while not (part / "images").exists() and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    if p.poll() is not None:  # pragma: no cover - finished before it could be interrupted
        pytest.fail(f"the command ended before SIGINT: {p.stderr.read()}")
    p.send_signal(signal.SIGINT)
    err = p.stderr.read()
    assert p.wait(timeout=120) == 130
    assert "interrupted" in err and "Traceback" not in err
    assert not out.exists() and p.stdout.read() == ""


def _helps(parser: argparse.ArgumentParser) -> dict[str, str]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {a.dest: a.help for a in sub._choices_actions}


def test_quick_start_parser_lists_the_commands_their_modules_register():
    """``btfscan --help`` lists each command without importing its module: the same names and help
    texts as the modules register, and a command's own parser is the real one."""
    full = _helps(build_parser())
    assert _helps(build_parser(None, lazy=True)) == full
    lazy = build_parser("reconstruct", lazy=True)
    sub = next(a for a in lazy._actions if isinstance(a, argparse._SubParsersAction))
    assert "--method" in _options(sub.choices["reconstruct"]) and _options(sub.choices["tile"]) == set()
