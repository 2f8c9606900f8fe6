"""``btfscan batch``: two small captures on a local two-worker Dask cluster give the stores the
single commands give, bit for bit; a second run skips them; a capture whose BTF is missing is only
reconstructed; the errors name the capture folder at fault."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from btfscan import BtfscanError
from btfscan.batch import BTF, RECORD, SLICES, capture_fingerprint, run_batch
from btfscan.process import ProcessSettings
from btfscan.reconstruct import reconstruct
from tests.helpers.captures import linked_capture

#: the settings the session's tiny captures were processed with (tests/conftest.py, TINY_SETTINGS)
SETTINGS = ProcessSettings(plane_frames_per_slice=4, plane_fit_size=48)
#: the tiny capture the batch runs on (shared with its end-to-end test in test_video_formats.py)
FORMAT = ("mjpeg", "avi", "limited")


def _assert_same_store(a, b) -> None:
    """Every array of two stores bit for bit, a run of images at a time (bounded memory)."""
    x, y = zarr.open_group(str(a), mode="r"), zarr.open_group(str(b), mode="r")
    names = sorted(n for n, _ in x.arrays())
    assert names == sorted(n for n, _ in y.arrays())
    for name in names:
        u, v = x[name], y[name]
        assert u.dtype == v.dtype and u.shape == v.shape, name
        step = max(1, 81 if u.ndim == 4 else u.shape[0] if u.ndim else 1)
        for i in range(0, max(u.shape[0] if u.ndim else 1, 1), step):
            p, q = (np.asarray(u[i:i + step]), np.asarray(v[i:i + step])) if u.ndim else (u[...], v[...])
            assert p.tobytes() == q.tobytes(), f"{name} from {i}"


@pytest.fixture(scope="module")
def cluster():
    # two workers of one thread each, as threads of this process: no worker process to start (and
    # no library to import and kernel cache to load in each); the task stream shows both at work
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None,
                      silence_logs=40) as c, Client(c, set_as_default=False) as client:
        yield client


@pytest.mark.xdist_group("tiny-mjpeg-avi-limited")
@pytest.mark.filterwarnings("ignore:Port 8787 is already in use:UserWarning")  # another cluster's dashboard
def test_batch_matches_single_runs_and_resumes(tiny_capture, cluster, tmp_path, run_cli, capsys):
    from distributed import get_task_stream

    cap, single = tiny_capture(*FORMAT)
    # a second capture: the same recording in another folder (its own outputs, same results)
    cap_b = linked_capture(cap, tmp_path / "second")
    ref_btf = reconstruct(single, tmp_path / "single-btf.zarr", progress=False)
    out = tmp_path / "batch"
    # Both captures start from the single run's stage cache, as an interrupted batch would: the
    # workers resume it (keeping the test cheap) and must still write the single run's stores.
    for name in (cap.name, "second"):
        shutil.copytree(str(single) + ".work", out / name / (SLICES + ".work"))
    steps = []
    with get_task_stream(cluster) as stream:
        results = run_batch([cap, cap_b], out, scheduler=cluster, settings=SETTINGS, progress=False,
                            report=lambda r, step: steps.append((r.capture.name, step, getattr(r, step))))
    # the two captures were processed at once, one on each worker
    assert len({t["worker"] for t in stream.data if str(t["key"]).startswith("btfscan-process")}) == 2
    assert [r.folder for r in results] == [out / cap.name, out / "second"]
    assert sorted(steps) == sorted((c, s, "done") for c in (cap.name, "second") for s in ("process", "reconstruct"))
    for r in results:
        _assert_same_store(r.slices, single)
        _assert_same_store(r.btf, ref_btf)
        assert (r.folder / RECORD).is_file() and not list(r.folder.glob("*.partial"))

    # a second run: everything is complete, nothing is rewritten
    stamp = {r.btf: (r.btf / "zarr.json").stat().st_mtime_ns for r in results}
    again = run_batch([cap, cap_b], out, scheduler=cluster, settings=SETTINGS, progress=False)
    assert [(r.process, r.reconstruct) for r in again] == [("skipped", "skipped")] * 2
    assert stamp == {r.btf: (r.btf / "zarr.json").stat().st_mtime_ns for r in results}

    # the second capture's BTF lost (an interrupted run): only its reconstruction is redone (the
    # cluster reached by its address this time)
    shutil.rmtree(out / "second" / BTF)
    again = run_batch([cap, cap_b], out, scheduler=cluster.scheduler.address, settings=SETTINGS, progress=False)
    assert [(r.process, r.reconstruct) for r in again] == [("skipped", "skipped"), ("skipped", "done")]
    _assert_same_store(out / "second" / BTF, ref_btf)
    assert (out / cap.name / BTF / "zarr.json").stat().st_mtime_ns == stamp[out / cap.name / BTF]

    # another request (the command line's default settings, another method): refused without --force
    code = run_cli(["batch", str(cap), "--out", str(out), "--scheduler", cluster.scheduler.address,
                    "--method", "isotropic", "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and f"{out / cap.name / SLICES}: exists" in err and "--force" in err


def test_capture_fingerprint_lists_every_file(tmp_path):
    cap = tmp_path / "cap"
    (cap / "videos").mkdir(parents=True)
    (cap / "rig.toml").write_text("x")
    (cap / "videos" / "a.avi").write_bytes(b"12345")
    fp = capture_fingerprint(cap)
    assert [(f["file"], f["size"]) for f in fp] == [("rig.toml", 1), ("videos/a.avi", 5)]
    with pytest.raises(BtfscanError, match="no rig.toml"):
        capture_fingerprint(tmp_path)


def _case_missing(tmp):
    return ["batch", str(tmp / "nothere"), "--out", str(tmp / "o")], "nothere: capture folder not found"


def _case_not_a_capture(tmp):
    (tmp / "empty").mkdir()
    return ["batch", str(tmp / "empty"), "--out", str(tmp / "o")], "empty: not a capture folder"


def _case_name_clash(tmp):
    for d in ("a/cap", "b/cap"):
        (tmp / d).mkdir(parents=True)
        (tmp / d / "rig.toml").write_text("")
    return ["batch", str(tmp / "a/cap"), str(tmp / "b/cap"), "--out", str(tmp / "o")], "two capture folders named 'cap'"


def _case_foreign(tmp):
    (tmp / "cap").mkdir()
    (tmp / "cap" / "rig.toml").write_text("")
    (tmp / "o" / "cap" / SLICES).mkdir(parents=True)
    return ["batch", str(tmp / "cap"), "--out", str(tmp / "o")], f"{tmp / 'o' / 'cap' / SLICES}: exists"


def _case_scheduler(tmp):
    (tmp / "cap").mkdir()
    (tmp / "cap" / "rig.toml").write_text("")
    return ["batch", str(tmp / "cap"), "--out", str(tmp / "o"), "--scheduler", "tcp://127.0.0.1:9"], "tcp://127.0.0.1:9"


@pytest.mark.parametrize("setup, status", [(_case_missing, 1), (_case_not_a_capture, 1), (_case_name_clash, 1),
                                           (_case_foreign, 1), (_case_scheduler, 1)],
                         ids=["batch-capture-missing", "batch-not-a-capture", "batch-name-clash", "batch-foreign-outputs",
                              "batch-scheduler"])
def test_batch_errors_name_the_culprit(setup, status, tmp_path, run_cli, capsys):
    argv, culprit = setup(tmp_path)
    code = run_cli(argv + ["--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == status, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert culprit in err, err
    assert not (tmp_path / "o" / "cap" / BTF).exists()


def test_batch_usage_errors(tmp_path, run_cli, capsys):
    assert run_cli(["batch", str(tmp_path), "--out", str(tmp_path / "o"), "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err
    assert run_cli(["batch", str(tmp_path), "--out", str(tmp_path / "o"), "--method", "nosuch"]) == 2
    assert "nosuch" in capsys.readouterr().err
