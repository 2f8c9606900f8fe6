"""The error catalogue (docs/errors.md): every bad input listed there, run through the command line,
exits 1 (bad data) or 2 (usage) with one message that names the file, frame or field at fault."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from tests import fuzz

DOC = Path(__file__).resolve().parents[1] / "docs" / "errors.md"


@pytest.fixture(scope="module")
def T(tmp_path_factory) -> fuzz.Templates:
    return fuzz.Templates(tmp_path_factory.mktemp("errors"))


@dataclasses.dataclass(frozen=True)
class Case:
    """``setup(templates, tmp) -> (argv, the text the message must name)`` and the expected exit status."""

    code: str  # the catalogue's entry (a heading of docs/errors.md)
    setup: Callable[[fuzz.Templates, Path], tuple[list[str], str]]
    status: int = 1
    match: str = ""  # a regex the message must also match


def _store(T, tmp) -> Path:
    return shutil.copytree(T.store(), tmp / "s.zarr")


def _attrs(p: Path, **edit) -> None:
    meta = json.loads((p / "zarr.json").read_text())
    meta["attributes"].update(edit)
    (p / "zarr.json").write_text(json.dumps(meta))


def _capture(T, tmp) -> Path:
    return shutil.copytree(T.capture(), tmp / "cap")


def _process(cap: Path, tmp: Path) -> list[str]:
    return ["process", str(cap), "--out", str(tmp / "o.zarr")]


def _rig_edit(cap: Path, old: str, new: str) -> None:
    p = cap / "rig.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new, 1))


def _ubo(T, tmp, blob: bytes) -> list[str]:
    (tmp / "x.btf").write_bytes(blob)
    return ["import", str(tmp / "x.btf"), "--out", str(tmp / "o.zarr")]


def _case_store_missing(T, tmp):
    return ["reconstruct", str(tmp / "none.zarr"), "--out", str(tmp / "b.zarr")], "none.zarr"


def _case_store_partial(T, tmp):
    p = _store(T, tmp)
    p.rename(tmp / "s.zarr.partial")
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "s.zarr.partial"


def _case_store_not_folder(T, tmp):
    (tmp / "s.zarr").write_text("hello")
    return ["reconstruct", str(tmp / "s.zarr"), "--out", str(tmp / "b.zarr")], "s.zarr"


def _case_store_not_zarr(T, tmp):
    (tmp / "s.zarr").mkdir()
    (tmp / "s.zarr" / "notes.txt").write_text("x")
    return ["reconstruct", str(tmp / "s.zarr"), "--out", str(tmp / "b.zarr")], "s.zarr"


def _case_store_foreign(T, tmp):
    p = _store(T, tmp)
    _attrs(p, format="something-else")
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "s.zarr"


def _case_store_incomplete(T, tmp):
    p = _store(T, tmp)
    _attrs(p, complete=False)
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "s.zarr"


def _case_store_kind(T, tmp):
    p = _store(T, tmp)
    _attrs(p, kind="btf")
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "s.zarr"


def _case_store_missing_array(T, tmp):
    p = _store(T, tmp)
    shutil.rmtree(p / "directions")
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "'directions'"


def _case_store_directions_shape(T, tmp):
    import zarr

    p = _store(T, tmp)
    shutil.rmtree(p / "directions")
    zarr.open_group(str(p), mode="a").create_array("directions", data=np.zeros((16, 3)))
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "'directions'"


def _case_store_nan_directions(T, tmp):
    import zarr

    p = _store(T, tmp)
    g = zarr.open_group(str(p), mode="a")
    d = g["directions"][...]
    d[5, 2] = np.nan
    g["directions"][...] = d
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "'directions' row 5"


def _case_store_lost_chunk(T, tmp):
    p = _store(T, tmp)
    next(f for f in sorted((p / "images").rglob("*")) if f.is_file() and f.name != "zarr.json").unlink()
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "'images'"


def _case_store_images_dtype(T, tmp):
    import zarr

    p = _store(T, tmp)
    shutil.rmtree(p / "images")
    zarr.open_group(str(p), mode="a").create_array("images", data=np.zeros((16, 4, 5, 3), np.uint8))
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "'images'"


def _case_store_slices_attr(T, tmp):
    p = _store(T, tmp)
    _attrs(p, slices=[{"kind": "axial"}] * 8)
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "'slices'"


def _case_reconstruct_overflow(T, tmp):
    import zarr

    p = _store(T, tmp)
    images = zarr.open_array(str(p / "images"), mode="r+")
    images[...] = images[...] * np.float32(1e5)  # slices up to 1e5: beyond float16's 65504 (the BTF's type)
    return ["reconstruct", str(p), "--out", str(tmp / "b.zarr")], "b.zarr"


def _factorised_edit(T, tmp, name: str, values) -> Path:
    import zarr

    p = shutil.copytree(T.factorised(), tmp / "f.zarr")
    shutil.rmtree(p / name)
    zarr.open_group(str(p), mode="a").create_array(name, data=values)
    return p


def _case_factorised_not_finite(T, tmp):
    import zarr

    a = zarr.open_array(str(T.factorised() / "abrdf_1"), mode="r")[...]
    a[3, 0] = np.nan
    p = _factorised_edit(T, tmp, "abrdf_1", a)
    return ["evaluate", str(p), str(p)], "f.zarr: 'abrdf_1'"


def _case_factorised_range(T, tmp):
    import zarr

    a = zarr.open_array(str(T.factorised() / "abrdf_0"), mode="r")[...]
    p = _factorised_edit(T, tmp, "abrdf_0", np.full_like(a, 1e30))  # × eigen-images ≈ 1: 1e30, finite
    e = zarr.open_array(str(p / "eigen_images_0"), mode="r")[...].astype(np.float32)
    shutil.rmtree(p / "eigen_images_0")
    zarr.open_group(str(p), mode="a").create_array("eigen_images_0", data=e * np.float32(1e10))  # 1e40: not
    return ["evaluate", str(p), str(p)], "f.zarr: the products of 'abrdf_0' and 'eigen_images_0'"


def _case_out_suffix(T, tmp):
    return ["reconstruct", str(fuzz.tiny_slices(tmp / "t.zarr", size=2, step_deg=90)), "--out",
            str(tmp / "b.store")], "b.store"


def _case_out_exists(T, tmp):
    (tmp / "b.zarr").mkdir()
    (tmp / "b.zarr" / "mine.txt").write_text("keep")
    return ["reconstruct", str(fuzz.tiny_slices(tmp / "t.zarr", size=2, step_deg=90)), "--out",
            str(tmp / "b.zarr")], "b.zarr"


def _case_out_foreign_force(T, tmp):
    argv, name = _case_out_exists(T, tmp)
    return argv + ["--force"], name


def _case_method_unknown(T, tmp):
    return ["reconstruct", str(_store(T, tmp)), "--out", str(tmp / "b.zarr"), "--method", "magic"], "magic"


def _case_simulate_codec_container(T, tmp):
    return ["simulate", "fabric38", "--out", str(tmp / "c"), "--codec", "mjpeg", "--container", "mts"], "--container mts"


def _case_simulate_chart_gain(T, tmp):
    return ["simulate", "fabric38", "--out", str(tmp / "c"), "--chart-gain", "-1"], "--chart-gain"


def _case_simulate_dropped_frames(T, tmp):
    return ["simulate", "fabric38", "--out", str(tmp / "c"), "--dropped-frames", "0.1"], "--dropped-frames"


def _case_utia_missing(T, tmp):
    return ["import", str(tmp / "nothing"), "--out", str(tmp / "o.zarr")], "nothing"


def _case_utia_empty(T, tmp):
    (tmp / "u").mkdir()
    return ["import", str(tmp / "u"), "--out", str(tmp / "o.zarr")], "u"


def _case_utia_corrupt_png(T, tmp):
    src = shutil.copytree(T.utia_folder(), tmp / "u")
    f = sorted(src.rglob("*.png"))[1]
    f.write_bytes(b"\x89PNG broken")
    return ["import", str(src), "--out", str(tmp / "o.zarr")], f.name


def _case_utia_mixed(T, tmp):
    src = shutil.copytree(T.utia_folder(), tmp / "u")
    f = sorted(src.rglob("*.png"))[0]
    f.rename(f.with_name("tl075_pl000_tv000_pv000.exr"))
    return ["import", str(src), "--out", str(tmp / "o.zarr")], "u"


def _case_utia_folder_mismatch(T, tmp):
    src = shutil.copytree(T.utia_folder(), tmp / "u")
    f = sorted(src.rglob("*.png"))[0]
    f.rename(f.with_name("tl000_pl000_tv075_pv000.png"))
    return ["import", str(src), "--out", str(tmp / "o.zarr")], "tl000_pl000_tv075_pv000.png"


def _case_utia_size(T, tmp):
    import cv2

    src = shutil.copytree(T.utia_folder(), tmp / "u")
    f = sorted(src.rglob("*.png"))[2]
    cv2.imwrite(str(f), np.zeros((7, 7, 3), np.uint8))
    return ["import", str(src), "--out", str(tmp / "o.zarr")], f.name


def _case_utia_sidecar(T, tmp):
    src = shutil.copytree(T.utia_folder(), tmp / "u")
    side = next(src.glob("*.json"))
    side.write_text("{not json")
    return ["import", str(src), "--out", str(tmp / "o.zarr")], side.name


def _case_utia_too_large(T, tmp):
    src = shutil.copytree(T.utia_folder(), tmp / "u")
    f = fuzz.png_bomb(sorted(src.rglob("*.png"))[1])
    return ["import", str(src), "--out", str(tmp / "o.zarr")], f.name


def _case_utia_overflow(T, tmp):
    src = shutil.copytree(T.utia_folder(), tmp / "u")
    # values / 1e-6 reach 1e6: beyond float16's 65504 (the default store type)
    return ["import", str(src), "--exposure", "1e-6", "--out", str(tmp / "o.zarr")], ".png"


def _case_ubo_overflow(T, tmp):
    from btfscan.io import write_ubo2014

    planes = [(np.ones(1), np.full((12, 1), 400.0), np.full((6, 1), 400.0))]  # products 1.6e5 > 65504
    p = write_ubo2014(tmp / "x.btf", lights=np.array([[0.0, 0.0], [30.0, 90.0]]),
                      views=np.array([[0.0, 0.0], [45.0, 180.0]]), width=3, height=2, planes=planes, variant="FMF0")
    return ["import", str(p), "--out", str(tmp / "o.zarr")], "x.btf"


def _case_ubo_signature(T, tmp):
    return _ubo(T, tmp, b"NOTABTF" + bytes(100)), "x.btf"


def _case_ubo_truncated(T, tmp):
    b = T.ubo()["FMF1"]
    return _ubo(T, tmp, b[: len(b) // 2]), "x.btf"


def _case_ubo_trailing(T, tmp):
    return _ubo(T, tmp, T.ubo()["FMF1"] + b"\x00" * 9), "x.btf"


def _case_capture_missing(T, tmp):
    return _process(tmp / "nocap", tmp), "nocap"


def _case_rig_missing(T, tmp):
    cap = _capture(T, tmp)
    (cap / "rig.toml").unlink()
    return _process(cap, tmp), "rig.toml"


def _case_rig_toml(T, tmp):
    cap = _capture(T, tmp)
    (cap / "rig.toml").write_text("[camera\nfps = 3")
    return _process(cap, tmp), "rig.toml"


def _case_rig_field(T, tmp):
    cap = _capture(T, tmp)
    _rig_edit(cap, 'codec = "mjpeg"', 'codec = "vp9"')
    return _process(cap, tmp), "camera.codec"


def _case_rig_range(T, tmp):
    cap = _capture(T, tmp)
    _rig_edit(cap, "fps = 10.0", "fps = -5.0")
    return _process(cap, tmp), "camera.fps"


def _case_rig_slice_elevation(T, tmp):
    cap = _capture(T, tmp)
    _rig_edit(cap, "light_elevation_deg = 30.0", "light_elevation_deg = 40.0")
    return _process(cap, tmp), "slices[0].light_elevation_deg"


def _case_rig_slices_missing(T, tmp):
    cap = _capture(T, tmp)
    text = (cap / "rig.toml").read_text()
    head, *blocks = text.split("[[slices]]")
    (cap / "rig.toml").write_text(head + "[[slices]]" + "[[slices]]".join(blocks[:7]))
    (cap / "videos" / "axial_30_65.avi").unlink()
    return _process(cap, tmp), "[[slices]]"


def _case_video_missing(T, tmp):
    cap = _capture(T, tmp)
    (cap / "videos" / "axial_65_30.avi").unlink()
    return _process(cap, tmp), "slices[1].video"


def _case_video_extra(T, tmp):
    cap = _capture(T, tmp)
    shutil.copy(cap / "videos" / "axial_65_30.avi", cap / "videos" / "spare.avi")
    return _process(cap, tmp), "spare.avi"


def _case_video_garbage(T, tmp):
    cap = _capture(T, tmp)
    (cap / "videos" / "diagonal_65_30.avi").write_bytes(b"RIFF" + bytes(200))
    return _process(cap, tmp), "diagonal_65_30.avi"


def _case_video_resolution(T, tmp):
    cap = _capture(T, tmp)
    _rig_edit(cap, "resolution = [\n    64,\n    48,\n]", "resolution = [\n    640,\n    480,\n]")
    return _process(cap, tmp), "axial_30_30.avi"


def _case_video_fps(T, tmp):
    cap = _capture(T, tmp)
    fuzz.tiny_video(cap / "videos" / "diagonal_30_65.avi", fps=12)
    return _process(cap, tmp), "diagonal_30_65.avi"


def _case_chart_wrong(T, tmp):
    cap = _capture(T, tmp)
    shutil.copy(cap / "rig.toml", cap / "targets" / "chart.toml")
    return _process(cap, tmp), "chart.toml"


def _case_chart_patches(T, tmp):
    cap = _capture(T, tmp)
    p = cap / "targets" / "chart.toml"
    p.write_text(p.read_text().replace("rows = 4", "rows = 5", 1))
    return _process(cap, tmp), "patches"


def _case_black_size(T, tmp):
    cap = _capture(T, tmp)
    (cap / "targets" / "black.brdf").write_bytes(bytes(1000))
    return _process(cap, tmp), "black.brdf"


def _case_black_nan(T, tmp):
    cap = _capture(T, tmp)
    b = bytearray(T.brdf())
    b[800:808] = np.float64(np.nan).tobytes()
    (cap / "targets" / "black.brdf").write_bytes(bytes(b))
    return _process(cap, tmp), "black.brdf"


def _case_calibration_empty(T, tmp):
    cap = _capture(T, tmp)
    (cap / "calibration" / "000.png").unlink()
    return _process(cap, tmp), "calibration.path"


def _case_export_components(T, tmp):
    return ["export", str(tmp / "b.zarr"), "--format", "ubo2014", "--components", "0", "--out",
            str(tmp / "x.btf")], "--components"


def _case_evaluate_mismatch(T, tmp, ):
    from btfscan.geometry import btf_directions
    from btfscan.io import write_imageset

    d = btf_directions()[:4]
    a = write_imageset(tmp / "a.zarr", np.ones((4, 4, 4, 3), np.float32), d, kind="btf", sampling="custom")
    b = write_imageset(tmp / "b.zarr", np.ones((4, 5, 4, 3), np.float32), d, kind="btf", sampling="custom")
    return ["evaluate", str(a), str(b)], "b.zarr"


def _case_view_no_pitch(T, tmp):
    from btfscan.geometry import btf_directions
    from btfscan.io import write_imageset

    p = write_imageset(tmp / "np.zarr", np.ones((6561, 2, 2, 3), np.float16), btf_directions(), kind="btf",
                       sampling="utia81")
    return ["view", str(p), "--no-browser"], "np.zarr: pixel_pitch_mm"


def _case_view_not_a_product(T, tmp):
    from btfscan.geometry import btf_directions
    from btfscan.io import write_imageset

    p = write_imageset(tmp / "np.zarr", np.ones((6560, 2, 2, 3), np.float16), btf_directions()[1:], kind="btf",
                       sampling="custom", pixel_pitch_mm=0.1)
    return ["view", str(p), "--no-browser"], "np.zarr: directions"


def _case_view_components(T, tmp):
    return ["view", str(tmp / "b.zarr"), "--components", "0", "--no-browser"], "--components"


def _case_material_unknown(T, tmp):
    return ["reference", "velvet99", "--size", "4", "--out", str(tmp / "r.zarr")], "velvet99"


CASES = [
    Case("store-missing", _case_store_missing),
    Case("store-partial", _case_store_partial, match="interrupted|\\.partial|no such"),
    Case("store-not-a-folder", _case_store_not_folder),
    Case("store-not-zarr", _case_store_not_zarr),
    Case("store-foreign", _case_store_foreign, match="format"),
    Case("store-incomplete", _case_store_incomplete, match="incomplete"),
    Case("store-wrong-kind", _case_store_kind, match="slices"),
    Case("store-missing-array", _case_store_missing_array),
    Case("store-directions-shape", _case_store_directions_shape),
    Case("store-directions-nan", _case_store_nan_directions),
    Case("store-lost-chunks", _case_store_lost_chunk, match="chunk"),
    Case("store-images-dtype", _case_store_images_dtype, match="float"),
    Case("store-slices-attribute", _case_store_slices_attr),
    Case("reconstruct-values-overflow", _case_reconstruct_overflow, match="overflow float16.*--dtype float32"),
    Case("factorised-not-finite", _case_factorised_not_finite, match="not finite"),
    Case("factorised-range", _case_factorised_range, match="products of .* reach"),
    Case("output-name", _case_out_suffix, match="\\.zarr"),
    Case("output-exists", _case_out_exists, match="force|exists"),
    Case("output-foreign", _case_out_foreign_force),
    Case("method-unknown", _case_method_unknown, status=2),
    Case("utia-folder-missing", _case_utia_missing),
    Case("utia-folder-empty", _case_utia_empty),
    Case("utia-png-corrupt", _case_utia_corrupt_png),
    Case("utia-mixed-formats", _case_utia_mixed, match="png.*exr"),
    Case("utia-folder-mismatch", _case_utia_folder_mismatch),
    Case("utia-image-size", _case_utia_size),
    Case("utia-sidecar", _case_utia_sidecar, match="JSON"),
    Case("utia-image-too-large", _case_utia_too_large, match="9000×9000"),
    Case("import-values-overflow", _case_utia_overflow, match="overflow float16"),
    Case("ubo2014-values-overflow", _case_ubo_overflow, match="overflow float16"),
    Case("ubo2014-signature", _case_ubo_signature, match="signature"),
    Case("ubo2014-truncated", _case_ubo_truncated),
    Case("ubo2014-inconsistent", _case_ubo_trailing),
    Case("capture-missing", _case_capture_missing),
    Case("rig-missing", _case_rig_missing),
    Case("rig-not-toml", _case_rig_toml, match="TOML"),
    Case("rig-field-choice", _case_rig_field, match="vp9"),
    Case("rig-field-range", _case_rig_range),
    Case("rig-slice-elevation", _case_rig_slice_elevation),
    Case("rig-slices-incomplete", _case_rig_slices_missing, match="missing"),
    Case("video-missing", _case_video_missing),
    Case("video-not-listed", _case_video_extra),
    Case("video-unreadable", _case_video_garbage),
    Case("video-resolution", _case_video_resolution, match="64×48.*640×480"),
    Case("video-frame-rate", _case_video_fps, match="fps"),
    Case("chart-wrong-file", _case_chart_wrong, match="format"),
    Case("chart-patches", _case_chart_patches),
    Case("black-brdf-size", _case_black_size, match="bytes"),
    Case("black-brdf-values", _case_black_nan, match="NaN"),
    Case("calibration-empty", _case_calibration_empty),
    Case("export-components", _case_export_components, status=2),
    Case("simulate-codec-container", _case_simulate_codec_container, status=2, match="--codec mjpeg"),
    Case("simulate-chart-gain", _case_simulate_chart_gain, status=2, match=">= 0, got -1"),
    Case("simulate-dropped-frames", _case_simulate_dropped_frames, status=2, match="--container avi"),
    Case("evaluate-mismatch", _case_evaluate_mismatch),
    Case("material-unknown", _case_material_unknown, match="known materials"),
    Case("view-no-pitch", _case_view_no_pitch, match="physical size"),
    Case("view-not-a-product", _case_view_not_a_product, match="light × view product"),
    Case("view-components", _case_view_components, status=2),
]


@pytest.mark.parametrize("case", CASES, ids=[c.code for c in CASES])
def test_error_names_the_culprit(case, T, tmp_path, run_cli, capsys):
    argv, culprit = case.setup(T, tmp_path)
    code = run_cli(argv)
    err = capsys.readouterr().err.strip()
    assert code == case.status, err
    lines = [ln for ln in err.splitlines() if "error" in ln]
    assert len(lines) == 1 and "Traceback" not in err, err  # one line, no traceback
    assert culprit in lines[0], lines[0]
    if os.environ.get("BTFSCAN_ERRORS_DUMP"):  # the messages, for writing docs/errors.md
        with open(os.environ["BTFSCAN_ERRORS_DUMP"], "a") as fh:
            fh.write(f"{case.code}\t{code}\t{lines[0].replace(str(tmp_path) + '/', '')}\n")
    if case.match:
        assert re.search(case.match, lines[0]), lines[0]


@pytest.mark.parametrize("scheduler", [None, "synchronous"])  # the linear pipeline; one task per tile
def test_reconstruct_overflow_leaves_nothing(T, tmp_path, scheduler):
    """Reconstructed values beyond float16 (the BTF's default type): the error names the output and
    its texels, and neither the output nor its ``.partial`` stays; float32 holds the same values."""
    from btfscan import BtfscanError
    from btfscan.io import open_imageset
    from btfscan.reconstruct import reconstruct

    _case_reconstruct_overflow(T, tmp_path)
    src, out = tmp_path / "s.zarr", tmp_path / "b.zarr"
    with pytest.raises(BtfscanError, match=r"b\.zarr: texels from row \d+, column \d+: \d+ values \(largest "
                                           r"[\d.e+]+\) overflow float16 \(at most 65504\); reconstruct with --dtype float32"):
        reconstruct(src, out, scheduler=scheduler, block=2, progress=False)
    assert not out.exists() and not (tmp_path / "b.zarr.partial").exists()
    reconstruct(src, out, scheduler=scheduler, block=2, progress=False, dtype="float32")
    btf = open_imageset(out).images[...]
    assert np.isfinite(btf).all() and btf.max() > 65504


def test_factorised_reads_large_factors_or_refuses_them(T, tmp_path):
    """A factorised BTF is read without NumPy warnings: factors ×10⁴ give images ×10⁴ (finite, read
    as they are); factors whose products could leave float32 are refused with btfscan's error."""
    import warnings

    import zarr

    from btfscan import BtfscanError
    from btfscan.io import open_imageset

    big = shutil.copytree(T.factorised(), tmp_path / "big.zarr")
    for c in range(3):
        a = zarr.open_array(str(big / f"abrdf_{c}"), mode="r+")
        a[...] = a[...] * np.float32(1e4)
    _case_factorised_range(T, tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        want = open_imageset(T.factorised()).texels(slice(None), slice(None)) * np.float32(1e4)
        got = open_imageset(big).texels(slice(None), slice(None))
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * float(np.abs(want).max()))
        ds = open_imageset(tmp_path / "f.zarr")
        with pytest.raises(BtfscanError, match=r"f\.zarr: the products of 'abrdf_0' and 'eigen_images_0' reach"):
            ds.image(0)
        with pytest.raises(BtfscanError, match=r"f\.zarr: the products"):
            ds.sample([0], [0], [0])


def test_catalogue_lists_every_case():
    text = DOC.read_text(encoding="utf-8")
    headings = set(re.findall(r"^### `([a-z0-9-]+)`", text, flags=re.M))
    assert {c.code for c in CASES} <= headings
    assert len(CASES) >= 25 and len({c.code for c in CASES}) == len(CASES)


def _scan(saturated) -> object:
    from btfscan.process import FrameScan, VideoInfo

    n = len(saturated)
    return FrameScan(VideoInfo("v.avi", 64, 48, 10.0, n, "mjpeg"), np.full(n, 120.0), np.ones(n),
                     np.asarray(saturated, np.float64))


def test_capture_warnings_name_the_slice():
    """A border lost in most measured frames, a video clipped throughout: named warnings; a good slice: none."""
    from btfscan.process import CLIPPED_WARN, capture_warnings

    good = {k: object() for k in range(10)}
    assert capture_warnings(_scan(np.zeros(40)), good, "axial_30_30") == []
    lost = {**good, **{k: f"axial_30_30 frame {k}: border not found" for k in range(10, 25)}}
    (w,) = capture_warnings(_scan(np.zeros(40)), lost, "axial_30_30")
    assert w.startswith("axial_30_30: the border was found in only 10 of 25 measured frames")
    (w,) = capture_warnings(_scan(np.full(40, 0.6)), good, "diagonal_65_65")
    assert w.startswith("diagonal_65_65: 60 % of the sample's pixels are clipped")
    sat = np.zeros(40)
    sat[:19] = 0.9  # highlights in fewer than half the frames: not overexposed throughout
    assert capture_warnings(_scan(sat), good, "x") == [] and CLIPPED_WARN < 0.9


def test_damaged_video_frames_are_named_and_not_used(T, tmp_path):
    """M-JPEG frames cut short in the middle, which FFmpeg conceals silently: found by the scan,
    named in a warning and left out of the usable frames; most frames damaged is an error."""
    from btfscan import BtfscanError
    from btfscan.process import capture_warnings, scan_video

    v = tmp_path / "v.avi"
    v.write_bytes(T.video())
    clean = scan_video(v, progress=False)
    assert clean.corrupt.tolist() == [] and clean.outliers.tolist() == []
    fuzz.damage_frame(v, v, 2)
    scan = scan_video(v, progress=False)
    assert scan.n_frames == clean.n_frames == 6 and scan.corrupt.tolist() == [2]
    np.testing.assert_array_equal(np.delete(scan.brightness, 2), np.delete(clean.brightness, 2))
    (w,) = capture_warnings(scan, {}, "slice axial_30_30 (v.avi)")
    assert w.startswith("slice axial_30_30 (v.avi): 1 frame(s) hold damaged data (frame 2;"), w
    for k in (0, 4, 5):
        fuzz.damage_frame(v, v, k)
    with pytest.raises(BtfscanError, match=r"v\.avi: 4 of 6 frames hold damaged data \(first: frame 0\)"):
        scan_video(v, progress=False)


def test_outlier_frames_name_a_frame_off_both_neighbours():
    """A frame far from both neighbours, which agree, is an outlier; a steady fast change is not."""
    from btfscan.process import outlier_frames

    steady = np.full(20, 6.0)
    steady[0] = np.nan
    skip = np.full(20, 12.0)
    skip[:2] = np.nan
    assert outlier_frames(steady, skip).tolist() == []
    step, two = steady.copy(), skip.copy()
    step[[9, 10]] = 40.0  # frame 9 off frames 8 and 10 ...
    two[10] = 6.0  # ... which agree with each other
    assert outlier_frames(step, two).tolist() == [9]
    assert outlier_frames(step[:2], two[:2]).tolist() == []


BOUND_CASES = [  # (catalogue entry, options of the model method, the text the message must hold)
    ("model-bound-where", {"bound_where": "everywhere"}, "bound_where must be 'extrapolated' or 'unmeasured', got 'everywhere'"),
    ("model-bound-cone", {"bound_cone_deg": 0}, "bound_cone_deg must lie in (0, 90] degrees, got 0"),
    ("model-bound-cone", {"bound_cone_deg": 120.0}, "bound_cone_deg must lie in (0, 90] degrees, got 120.0"),
    ("model-residual-method", {"residual_method": "cubic"}, "unknown residual_method 'cubic'"),
    ("model-residual-method", {"residual_method": "model"}, "residual_method must be a linear method"),
]


@pytest.fixture(scope="module")
def slice_geometry():
    from btfscan.geometry import rig_slices

    specs = rig_slices()
    pv = np.arange(0.0, 360.0, 45.0)
    d = np.concatenate([s.directions(pv) for s in specs])
    return {"slice_directions": d, "slice_index": np.repeat(np.arange(8), len(pv)), "slices": specs,
            "target_directions": d[:16]}


@pytest.mark.parametrize("code, options, text", BOUND_CASES, ids=[f"{c[0]}-{i}" for i, c in enumerate(BOUND_CASES)])
def test_model_bound_option_errors_name_the_option(code, options, text, slice_geometry):
    from btfscan import BtfscanError
    from btfscan.reconstruct import prepare

    with pytest.raises(BtfscanError) as exc:
        prepare("model", **slice_geometry, **options)
    assert str(exc.value).startswith("method 'model': ") and text in str(exc.value), str(exc.value)
    assert f"### `{code}`" in DOC.read_text(encoding="utf-8")


def test_extrapolation_bound_needs_the_bound(slice_geometry):
    from btfscan import BtfscanError
    from btfscan.reconstruct import prepare

    p = prepare("model", **slice_geometry, bound=False)
    block = np.full((len(slice_geometry["slice_directions"]), 1, 1, 3), 0.5, np.float32)
    with pytest.raises(BtfscanError, match=r"^method 'model': extrapolation_bound needs the option bound=True$"):
        p.extrapolation_bound(block)
    assert "### `model-bound-needs-bound`" in DOC.read_text(encoding="utf-8")
    bounded = prepare("model", **slice_geometry).extrapolation_bound(block)
    assert bounded.shape == (16, 1, 1, 3) and not np.isnan(bounded).any()
