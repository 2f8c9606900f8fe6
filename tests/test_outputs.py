"""Safe outputs: btfscan refuses an existing output without --force and never replaces what it did not write.

Library level (prepare_output / commit_output / create_imageset) and every writing command of the CLI:
an existing store, an existing foreign folder (whose files must survive), an existing file, and a
``.partial`` left by a killed run (which is cleaned and does not count as an output).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from btfscan import BtfscanError
from btfscan.io import (
    commit_output,
    create_imageset,
    is_btfscan_output,
    open_imageset,
    partial_path,
    prepare_output,
    write_imageset,
)

# integer-degree directions (exportable to the UTIA layout), 3 images of 2×2 texels
_DIRS = np.array([[0.0, 0.0, 0.0, 0.0], [30.0, 0.0, 30.0, 180.0], [60.0, 90.0, 45.0, 0.0]])


def _store(path: Path, value: float = 0.5, *, overwrite: bool = False) -> Path:
    imgs = np.full((3, 2, 2, 3), value, np.float32)
    return write_imageset(path, imgs, _DIRS, kind="btf", sampling="custom", overwrite=overwrite)


def _foreign(path: Path) -> Path:
    path.mkdir()
    (path / "thesis.tex").write_text("years of work")
    return path


def _intact(path: Path) -> bool:
    return sorted(p.name for p in path.iterdir()) == ["thesis.tex"] and (path / "thesis.tex").read_text() == "years of work"


# --------------------------------------------------------------------------------------------- library
def test_store_refuses_then_replaces_its_own(tmp_path):
    p = _store(tmp_path / "a.zarr", 0.25)
    with pytest.raises(BtfscanError, match=r"a\.zarr: exists \(use --force"):
        _store(p, 0.75)
    np.testing.assert_allclose(open_imageset(p).image(0), 0.25)
    _store(p, 0.75, overwrite=True)
    np.testing.assert_allclose(open_imageset(p).image(0), 0.75)
    assert not partial_path(p).exists() and not Path(str(p) + ".replaced").exists()


@pytest.mark.parametrize("overwrite", [False, True])
def test_store_never_replaces_a_foreign_folder_or_file(tmp_path, overwrite):
    folder = _foreign(tmp_path / "mine.zarr")
    with pytest.raises(BtfscanError, match="mine.zarr") as e:
        _store(folder, overwrite=overwrite)
    assert ("not written by btfscan" in str(e.value)) == overwrite
    assert _intact(folder) and not partial_path(folder).exists()
    f = tmp_path / "notes.zarr"
    f.write_text("keep me")
    with pytest.raises(BtfscanError, match="notes.zarr"):
        _store(f, overwrite=overwrite)
    assert f.read_text() == "keep me"


def test_foreign_folder_appearing_during_a_write_survives(tmp_path):
    """The check is repeated when the finished store is renamed into place."""
    p = tmp_path / "late.zarr"
    with pytest.raises(BtfscanError, match="not written by btfscan"):
        with create_imageset(p, directions=_DIRS, height=2, width=2, kind="btf", sampling="custom",
                             overwrite=True) as w:
            w.write(0, np.ones((3, 2, 2, 3), np.float32))
            _foreign(p)
    assert _intact(p)
    assert partial_path(p).exists()  # the finished result is left under its .partial name


def test_stale_partial_is_cleaned_and_is_no_output(tmp_path):
    p = tmp_path / "k.zarr"
    part = partial_path(p)
    part.mkdir()
    (part / "zarr.json").write_text("{half")  # what a killed run leaves
    with pytest.raises(BtfscanError, match="no such image set.*interrupted"):
        open_imageset(p)
    _store(p)  # no --force needed: a .partial is not an output
    assert open_imageset(p).n_images == 3 and not part.exists()


def test_empty_folder_is_free(tmp_path):
    p = tmp_path / "e.zarr"
    p.mkdir()
    _store(p)
    assert open_imageset(p).n_images == 3


@pytest.mark.parametrize("kind,mark", [("export", "btfscan-utia.json"), ("capture", "rig.toml"),
                                       ("report", "index.html")])
def test_folder_kinds_are_recognised_by_their_mark(tmp_path, kind, mark):
    own = tmp_path / "own"
    own.mkdir()
    body = {"export": json.dumps({"format": "utia-btf"}), "capture": "[gantry]\n",
            "report": "<!doctype html><meta charset='utf-8'><title>btfscan process report</title>"}[kind]
    (own / mark).write_text(body)
    assert is_btfscan_output(own, kind=kind)
    assert not is_btfscan_output(_foreign(tmp_path / "theirs"), kind=kind)
    with pytest.raises(BtfscanError, match="exists"):
        prepare_output(own, force=False, kind=kind)
    part = prepare_output(own, force=True, kind=kind)
    (part / "new.txt").write_text("new")
    assert commit_output(part, own, force=True, kind=kind) == own
    assert sorted(p.name for p in own.iterdir()) == ["new.txt"]
    with pytest.raises(BtfscanError, match="not written by btfscan"):
        prepare_output(tmp_path / "theirs", force=True, kind=kind)
    assert _intact(tmp_path / "theirs")


def test_file_outputs(tmp_path):
    f = tmp_path / "r.json"
    f.write_text("old")
    with pytest.raises(BtfscanError, match="exists"):
        prepare_output(f, force=False, kind="file")
    part = prepare_output(f, force=True, kind="file")
    part.write_text("new")
    commit_output(part, f, force=True, kind="file")
    assert f.read_text() == "new"
    folder = _foreign(tmp_path / "r2.json")
    with pytest.raises(BtfscanError, match="not written by btfscan"):
        prepare_output(folder, force=True, kind="file")
    assert _intact(folder)
    with pytest.raises(BtfscanError, match="output kind"):
        prepare_output(f, force=True, kind="nonsense")


# --------------------------------------------------------------------------------------------- commands
@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A tiny slice set, BTF store and UTIA folder for the commands that read one."""
    from btfscan.geometry import btf_directions, rig_slices
    from btfscan.io import export_utia
    from btfscan.simulate import slice_directions

    d = tmp_path_factory.mktemp("inputs")
    specs = rig_slices()
    dirs, idx = slice_directions(specs, [np.arange(0.0, 360.0, 15.0)] * len(specs))
    slices = write_imageset(d / "slices.zarr", np.full((len(dirs), 2, 2, 3), 0.5, np.float32), dirs, kind="slices",
                            sampling="slices", slice_index=idx, slices=specs)
    btf = _store(d / "btf.zarr")
    utia = export_utia(btf, d / "utia", format="png", progress=False)
    dense = write_imageset(d / "dense.zarr", np.full((6561, 2, 2, 3), 0.5, np.float32), btf_directions(),
                           kind="btf", sampling="utia81")
    return {"slices": slices, "btf": btf, "utia": utia, "dense": dense}


# command -> (argv for an output OUT, the output kind)
_COMMANDS = {
    "reference": (lambda i, out: ["reference", "lambert-white", "--size", "1", "--out", out], "imageset"),
    "sparse": (lambda i, out: ["sparse", str(i["dense"]), "--out", out], "imageset"),
    "reconstruct": (lambda i, out: ["reconstruct", str(i["slices"]), "--out", out], "imageset"),
    "import": (lambda i, out: ["import", str(i["utia"]), "--out", out], "imageset"),
    "export": (lambda i, out: ["export", str(i["btf"]), "--format", "utia-png", "--out", out], "export"),
}


@pytest.fixture
def run_quiet(run_cli, capsys):
    """``run_quiet(argv) -> (exit status, captured stdout and stderr)`` of a command with ``--quiet``."""

    def run(argv):
        rc = run_cli([*argv, "--quiet"])
        return rc, capsys.readouterr()

    return run


@pytest.mark.parametrize("command", list(_COMMANDS))
def test_command_partial_then_existing_own_output(command, inputs, tmp_path, run_quiet):
    argv, kind = _COMMANDS[command]
    out = tmp_path / ("out.zarr" if kind == "imageset" else "out")
    part = partial_path(out)
    part.mkdir()
    (part / "half-written").write_text("")  # what a killed run leaves
    rc, io = run_quiet(argv(inputs, str(out)))  # no --force needed: a .partial is no output
    assert rc == 0 and io.out.strip() == str(out) and is_btfscan_output(out, kind=kind)
    assert not part.exists() and not (out / "half-written").exists()
    stamp = out / "stamp"
    stamp.write_text("first run")  # to see whether the second run replaced the output
    rc, io = run_quiet(argv(inputs, str(out)))
    assert rc == 1 and "exists (use --force" in io.err and str(out) in io.err and io.out == ""
    assert stamp.exists()
    rc, io = run_quiet([*argv(inputs, str(out)), "--force"])
    assert rc == 0 and not stamp.exists() and is_btfscan_output(out, kind=kind)
    assert not partial_path(out).exists() and not Path(str(out) + ".replaced").exists()


@pytest.mark.parametrize("command", list(_COMMANDS))
@pytest.mark.parametrize("force", [False, True])
def test_command_never_replaces_foreign_folder_or_file(command, force, inputs, tmp_path, run_quiet):
    argv, kind = _COMMANDS[command]
    extra = ["--force"] if force else []
    folder = _foreign(tmp_path / ("mine.zarr" if kind == "imageset" else "mine"))
    rc, io = run_quiet([*argv(inputs, str(folder)), *extra])
    assert rc == 1 and str(folder) in io.err and _intact(folder)
    f = tmp_path / ("file.zarr" if kind == "imageset" else "file")
    f.write_text("keep me")
    rc, io = run_quiet([*argv(inputs, str(f)), *extra])
    assert rc == 1 and str(f) in io.err and f.read_text() == "keep me"
    assert not partial_path(folder).exists() and not partial_path(f).exists()


@pytest.mark.parametrize("command,mark", [("simulate", "rig.toml"), ("process", None)])
def test_capture_commands_check_before_they_start(command, mark, tmp_path, run_quiet):
    """simulate and process refuse a taken output before any work; with --force an own output passes the
    check and survives a run that then fails; a .partial does not count."""
    if command == "simulate":
        def argv(out):
            return ["simulate", "no-such-material", "--out", str(out)]
        own = tmp_path / "cap"
        own.mkdir()
        (own / "rig.toml").write_text("[gantry]\n")
        later_error = "no-such-material"
    else:
        def argv(out):
            return ["process", str(tmp_path / "no-capture"), "--out", str(out)]
        own = _store(tmp_path / "own.zarr")
        later_error = "no-capture"
    rc, io = run_quiet(argv(own))
    assert rc == 1 and "exists (use --force" in io.err
    rc, io = run_quiet([*argv(own), "--force"])
    assert rc == 1 and later_error in io.err and is_btfscan_output(own, kind="capture" if mark else "imageset")
    for force in ([], ["--force"]):
        folder = tmp_path / f"theirs{len(force)}.zarr"
        _foreign(folder)
        rc, io = run_quiet([*argv(folder), *force])
        assert rc == 1 and str(folder) in io.err and later_error not in io.err and _intact(folder)
        f = tmp_path / f"file{len(force)}.zarr"
        f.write_text("keep me")
        rc, io = run_quiet([*argv(f), *force])
        assert rc == 1 and str(f) in io.err and later_error not in io.err and f.read_text() == "keep me"
    fresh = tmp_path / "fresh.zarr"
    partial_path(fresh).mkdir()
    rc, io = run_quiet(argv(fresh))
    assert rc == 1 and later_error in io.err  # got past the output check


def test_process_report_folder_is_checked(tmp_path, run_quiet):
    theirs = _foreign(tmp_path / "report")
    rc, io = run_quiet(["process", str(tmp_path / "no-capture"), "--out", str(tmp_path / "o.zarr"),
                   "--report", str(theirs), "--force"])
    assert rc == 1 and str(theirs) in io.err and _intact(theirs)


@pytest.mark.parametrize("argv,name", [
    (lambda i, d: ["evaluate", str(i["btf"]), str(i["btf"]), "--json", str(d / "r.json")], "r.json"),
    (lambda i, d: ["quality-table", "--materials", "no-such", "--out", str(d / "q.md"), "--json", str(d / "q.json")],
     "q.json"),
    (lambda i, d: ["design-study", "--materials", "no-such", "--out", str(d)], "design-study.json"),
    (lambda i, d: ["compare-methods", "--materials", "no-such", "--json", str(d / "c.json")], "c.json"),
])
def test_file_outputs_of_commands(argv, name, inputs, tmp_path, run_quiet):
    f = tmp_path / name
    f.write_text("old")
    rc, io = run_quiet(argv(inputs, tmp_path))
    assert rc == 1 and "exists (use --force" in io.err and f.read_text() == "old"
    rc, io = run_quiet([*argv(inputs, tmp_path), "--force"])
    assert "exists (use --force" not in io.err
    if name == "r.json":
        assert rc == 0 and json.loads(f.read_text())["n_images"] == 3
    else:  # got past the check, then the unknown material
        assert rc == 1 and "no-such" in io.err and f.read_text() == "old"
