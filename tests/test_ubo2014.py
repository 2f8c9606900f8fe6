"""Bonn UBO2014 .btf files: export and import, files built by hand for the format's variants,
btf-extractor reading our export, and rejection of truncated or inconsistent files."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from btfscan import BtfscanError
from btfscan.geometry import btf_directions, utia81
from btfscan.io import export_ubo2014, import_ubo2014, open_imageset, read_ubo2014, write_ubo2014

ROOT = Path(__file__).resolve().parents[1]
UBO_PYTHON = ROOT / ".venv-ubo" / "bin" / "python"
READER = Path(__file__).parent / "helpers" / "btf_extractor_read.py"
EPS = 1e-5
_YUV2RGB = np.array([[1.0, 0.0, 1.13983], [1.0, -0.39465, -0.5806], [1.0, 2.03211, 0.0]])
_YCOCG2RGB = np.array([[1.0, 1.0, -1.0], [1.0, 0.0, 1.0], [1.0, -1.0, -1.0]])


def _utia_angles() -> np.ndarray:
    return np.asarray(utia81(), dtype=np.float64)


def _low_rank_btf(h: int, w: int, seed: int = 0) -> np.ndarray:
    """(6561, h, w, 3) of rank ≤ 2 in every colour channel: two ABRDFs × two texture maps × two colours."""
    rng = np.random.default_rng(seed)
    d = btf_directions()
    ci = np.cos(np.radians(d[:, 0]))
    a = np.stack([ci, ci * (1 + np.cos(np.radians(d[:, 1] - d[:, 3])))], axis=1)  # (N, 2)
    maps = rng.uniform(0.2, 1.0, (2, h, w))
    maps[0, 0, 0], maps[0, -1, 0] = 1.0, 0.2  # top-left bright, bottom-left dark: orientation shows
    colours = np.array([[0.8, 0.5, 0.3], [0.1, 0.2, 0.4]])
    return np.einsum("nj,jhw,jc->nhwc", a, maps, colours).astype(np.float32)


def _file_matrix(x: np.ndarray) -> np.ndarray:
    """(N, H, W, 3) in btfscan's orientation -> the file's (N, T, 3), texel y·W + x, y from the bottom."""
    n, h, w, _ = x.shape
    return x[:, ::-1].reshape(n, h * w, 3)


def _svd_plane(m: np.ndarray):
    u, s, vt = np.linalg.svd(m.astype(np.float64), full_matrices=False)
    return s, u, (s[:, None] * vt).T


def _hand_file(path, x, *, variant="FMF1", dtype="float32", colour_model=0, drr=False, **kw) -> Path:
    """A UBO2014 file of the images ``x`` (UTIA 81 × 81) built by exact SVD, as another tool would write it."""
    ang = _utia_angles()
    n, h, w, _ = x.shape
    f = _file_matrix(x).astype(np.float64)
    mean, matrix = np.zeros(3), np.eye(3)
    if variant == "DFMF":
        if colour_model in (1, 9, 10, 11):
            f = f @ np.linalg.inv(_YUV2RGB).T
            if colour_model in (9, 10, 11):
                y = f[..., 0].copy()
                f[..., 0] = np.log(y + EPS)
                if colour_model == 10:
                    assert np.all(np.abs(f[..., 1:]) > EPS)
                    f[..., 1:] = np.sign(f[..., 1:]) * np.log(np.abs(f[..., 1:]) / EPS)
                elif colour_model == 11:
                    f[..., 1:] /= (y + EPS)[..., None]
        elif colour_model == 4:
            f = f @ np.linalg.inv(_YCOCG2RGB).T
        elif colour_model == 3:
            q, _ = np.linalg.qr(np.random.default_rng(3).standard_normal((3, 3)))
            mean, matrix = np.array([0.1, 0.2, 0.05]), q
            f = (f - mean) @ np.linalg.inv(q)
        elif colour_model == 12:
            f = np.log(f + EPS)
        planes = [_svd_plane(f[..., c]) for c in range(3)]
    else:
        if drr:
            f = np.log(f + EPS)
        planes = [_svd_plane(f.transpose(0, 2, 1).reshape(n * 3, h * w))]
    return write_ubo2014(path, lights=ang, views=ang, width=w, height=h, planes=planes, variant=variant,
                         dtype=dtype, colour_model=colour_model, colour_mean=mean, colour_matrix=matrix,
                         dynamic_range_reduction=drr, **kw)


# ------------------------------------------------------------------------------------ our export
@pytest.fixture(scope="module")
def low_rank_export(tmp_path_factory, write_btf):
    d = tmp_path_factory.mktemp("ubo")
    x = _low_rank_btf(6, 8)
    store = write_btf(d / "lr.zarr", x, pixel_pitch_mm=0.1, provenance={"material": "two-lobe test"})
    out = export_ubo2014(store, d / "lr.btf", components=4, chroma_components=4, progress=False)
    return x, store, out


def test_export_layout_orientation_and_values(low_rank_export):
    x, _, out = low_rank_export
    assert out.read_bytes()[:10] == b"!FMF12FCER"
    b = read_ubo2014(out)
    assert (b.variant, b.width, b.height, b.shape) == ("FMF1", 8, 6, (6561, 6, 8, 3))
    assert b.cosine_flag == 1 and b.channel_names == ["R", "G", "B"]
    np.testing.assert_allclose(b.directions, btf_directions(), atol=1e-4)
    assert b.pixels_per_mm == pytest.approx(10.0)
    # the raw factors, independently of the decoder: file texel 0 is the bottom-left texel (row H-1),
    # U's rows are (image·3 + channel)
    a = b.attributes
    tol = a["max_abs_error"] * (1 + 1e-4) + 1e-7  # the eigen-images are float16-rounded
    assert a["max_abs_error"] < 1e-3
    _, u, sxv = b.planes[0]
    m = u @ sxv.T  # (N·3, T)
    np.testing.assert_allclose(m[5 * 3 + 1, 0], x[5, -1, 0, 1], atol=tol)
    np.testing.assert_allclose(m[7 * 3 + 2, 8 * 5 + 7], x[7, 0, 7, 2], atol=tol)
    np.testing.assert_allclose(m.reshape(6561, 3, 6, 8)[:, :, ::-1].transpose(0, 2, 3, 1), x, atol=tol)
    np.testing.assert_allclose(b.images(slice(None)), x, atol=tol)
    # the stated error is that of the file's factors
    rms = float(np.sqrt(np.mean(np.square(b.images(slice(None)).astype(np.float64) - x))))
    assert a["rms_error"] == pytest.approx(rms, rel=1e-3, abs=1e-9)
    assert a["components"] == [4, 4, 4]
    assert a["provenance"]["material"] == "two-lobe test"


def test_import_round_trip(low_rank_export, tmp_path):
    x, store, out = low_rank_export
    back = open_imageset(import_ubo2014(out, tmp_path / "back.zarr", dtype="float32", progress=False))
    assert back.sampling == "utia81" and back.kind == "btf" and back.shape == x.shape
    np.testing.assert_array_equal(back.directions, btf_directions())
    np.testing.assert_allclose(back.texels(slice(None), slice(None)), x,
                               atol=read_ubo2014(out).attributes["max_abs_error"] * 1.001 + 1e-6)
    assert back.pixel_pitch_mm == pytest.approx(0.1)
    assert back.provenance["source_provenance"]["material"] == "two-lobe test"
    with pytest.raises(BtfscanError, match="exists"):
        import_ubo2014(out, tmp_path / "back.zarr", progress=False)


def test_export_float16_and_truncation_error(tmp_path, write_btf):
    """Fewer components than the data's rank: the stated error is the true one and is not tiny."""
    rng = np.random.default_rng(1)
    x = rng.uniform(0.0, 1.0, (6561, 4, 4, 3)).astype(np.float32)
    store = write_btf(tmp_path / "noise.zarr", x)
    out = export_ubo2014(store, tmp_path / "n.btf", components=3, chroma_components=1, dtype="float16",
                         progress=False)
    b = read_ubo2014(out)
    assert b.scalar_size == 2 and b.components == (5,)
    y = b.images(slice(None)).astype(np.float64)
    rms = float(np.sqrt(np.mean(np.square(y - x))))
    assert rms > 0.05
    assert b.attributes["rms_error"] == pytest.approx(rms, rel=1e-3)
    assert b.attributes["max_abs_error"] == pytest.approx(float(np.max(np.abs(y - x))), rel=1e-3)
    s = b.planes[0][0]
    assert np.all(np.diff(s) <= 0)  # components sorted by singular value


def test_export_rejects(tmp_path, write_btf):
    x = np.ones((4, 2, 2, 3), np.float32)
    d = np.array([[0, 0, 0, 0], [15, 0, 0, 0], [0, 0, 15, 0], [30, 0, 15, 0]], float)  # not a product
    store = write_btf(tmp_path / "odd.zarr", x, directions=d)
    with pytest.raises(BtfscanError, match="full light × view product"):
        export_ubo2014(store, tmp_path / "odd.btf", progress=False)
    assert not (tmp_path / "odd.btf").exists() and not (tmp_path / "odd.btf.partial").exists()
    (tmp_path / "taken.btf").write_bytes(b"x")
    store2 = write_btf(tmp_path / "ok.zarr", np.ones((6561, 2, 2, 3), np.float32))
    with pytest.raises(BtfscanError, match="exists"):
        export_ubo2014(store2, tmp_path / "taken.btf", progress=False)


# -------------------------------------------------------------------------------- btf-extractor
def _extractor(jobs: list[dict], tmp_path: Path) -> None:
    if not UBO_PYTHON.exists():
        pytest.fail(f"{UBO_PYTHON} is missing: the btf-extractor environment is built by `make ubo-venv` "
                    "(a prerequisite of `make test`)")
    spec = tmp_path / "jobs.json"
    spec.write_text(json.dumps(jobs))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # one tiny image per call: threads cost more than they give
    r = subprocess.run([str(UBO_PYTHON), str(READER), str(spec)], capture_output=True, text=True, timeout=300,
                       env=env)
    assert r.returncode == 0, r.stderr[-3000:]


@pytest.fixture(scope="module")
def material_btf(tmp_path_factory):
    from btfscan.materials import write_reference

    d = tmp_path_factory.mktemp("ubo-mat")
    return write_reference("fabric38", d / "fabric38.zarr", size=(6, 8), progress=False)


def test_btf_extractor_reads_our_export(material_btf, tmp_path):
    """btf-extractor reads every one of the 6561 direction pairs at every texel of our export and gets the
    store's values within the error the file states, and our decoder's values to float rounding
    (half-float scalars: test_btf_extractor_reads_hand_built_variants)."""
    out = export_ubo2014(material_btf, tmp_path / "m.btf", components=16, chroma_components=6, progress=False)
    ds = open_imageset(material_btf)
    texels = [(r, c) for r in range(6) for c in range(8)]
    np.save(tmp_path / "dirs.npy", ds.directions)
    job = {"path": str(out), "directions": str(tmp_path / "dirs.npy"), "texels": texels,
           "out": str(tmp_path / "ext.npy")}
    _extractor([job], tmp_path)
    info = json.loads((tmp_path / "ext.npy.json").read_text())
    assert info == {"img_shape": [8, 6, 3], "n_directions": 6561}  # the reader reports (width, height, 3)
    ext = np.load(tmp_path / "ext.npy").astype(np.float64)  # (N, T, 3)
    truth = ds.texels(slice(None), slice(None)).reshape(6561, -1, 3).astype(np.float64)
    ours = read_ubo2014(out).images(slice(None)).reshape(6561, -1, 3)
    a = read_ubo2014(out).attributes
    peak = float(np.max(np.abs(truth)))
    np.testing.assert_allclose(ext, ours, atol=2e-6 * peak + 1e-7)
    assert float(np.max(np.abs(ext - truth))) <= a["max_abs_error"] * (1 + 1e-4) + 1e-6
    rms = float(np.sqrt(np.mean(np.square(ext - truth))))
    assert rms == pytest.approx(a["rms_error"], rel=1e-3)
    assert a["rms_error"] < 0.05 * peak  # a useful approximation, not noise


def test_btf_extractor_reads_hand_built_variants(tmp_path):
    """btf-extractor and our reader agree on the variants both decode: FMF0, FMF1 with the log
    encoding, DFMF RGB, half-float scalars."""
    x = _low_rank_btf(3, 4, seed=2) + 0.01
    files = {
        "fmf0": _hand_file(tmp_path / "a.btf", x, variant="FMF0", meta_version=1, rotations=False),
        "fmf1-drr-half": _hand_file(tmp_path / "b.btf", x, drr=True, dtype="float16", extension_version=2),
        "dfmf": _hand_file(tmp_path / "c.btf", x, variant="DFMF", dtype="float64"),
    }
    np.save(tmp_path / "dirs.npy", btf_directions())
    texels = [(r, c) for r in range(3) for c in range(4)]
    jobs = [{"path": str(p), "directions": str(tmp_path / "dirs.npy"), "texels": texels,
             "out": str(tmp_path / f"{k}.npy")} for k, p in files.items()]
    _extractor(jobs, tmp_path)
    for k, p in files.items():
        ext = np.load(tmp_path / f"{k}.npy")
        ours = read_ubo2014(p).images(slice(None)).reshape(6561, -1, 3)
        np.testing.assert_allclose(ext, ours, rtol=1e-4, atol=1e-5, err_msg=k)
        np.testing.assert_allclose(ours, x.reshape(6561, -1, 3), rtol=2e-2 if "half" in k else 1e-4,
                                   atol=1e-3 if "half" in k else 1e-5, err_msg=k)


# ----------------------------------------------------------------------- files written by others
@pytest.mark.parametrize("variant,kw,tol", [
    ("FMF0", {"meta_version": 1, "rotations": False, "dtype": "float64"}, 1e-6),
    ("FMF1", {"extension_version": 0, "meta_version": 3}, 1e-5),
    ("FMF1", {"drr": True}, 1e-5),
    ("FMF1", {"drr": True, "dtype": "float16", "extension_version": 2,
              "height_map": np.ones((3, 4), np.float16)}, 5e-3),
    ("DFMF", {"colour_model": 0, "dtype": "float16"}, 5e-3),
    ("DFMF", {"colour_model": 1}, 1e-5),
    ("DFMF", {"colour_model": 3}, 1e-5),
    ("DFMF", {"colour_model": 4}, 1e-5),
    ("DFMF", {"colour_model": 9}, 1e-5),
    ("DFMF", {"colour_model": 10}, 1e-5),
    ("DFMF", {"colour_model": 11}, 1e-5),
    ("DFMF", {"colour_model": 12}, 1e-5),
])
def test_reads_variants(tmp_path, variant, kw, tol):
    x = _low_rank_btf(3, 4, seed=4) + 0.05
    if kw.get("colour_model") == 10:  # the log-chroma model needs |U|, |V| > ε
        yuv = x @ np.linalg.inv(_YUV2RGB).T
        yuv[..., 1] = 0.05 + 0.5 * np.abs(yuv[..., 1])
        yuv[..., 2] = -0.05 - 0.5 * np.abs(yuv[..., 2])
        x = (yuv @ _YUV2RGB.T).astype(np.float32)
    p = _hand_file(tmp_path / "v.btf", x, variant=variant, **kw)
    b = read_ubo2014(p)
    assert b.variant == variant and b.shape == (6561, 3, 4, 3)
    if "height_map" in kw:
        assert b.height_map is not None and b.height_map.shape == (3, 4)
    got = b.images(slice(None))
    scale = np.maximum(np.abs(x), 0.05)
    assert float(np.max(np.abs(got - x) / scale)) < tol, float(np.max(np.abs(got - x) / scale))


def test_import_applies_cosine_when_flag_absent(tmp_path):
    """A file without the cosine flag (meta version 1) holds values without cos θi; import multiplies it."""
    x = _low_rank_btf(2, 2, seed=5) + 0.05
    p = _hand_file(tmp_path / "nocos.btf", x, variant="FMF0", meta_version=1, pixels_per_mm=20.0)
    ds = open_imageset(import_ubo2014(p, tmp_path / "nocos.zarr", dtype="float32", progress=False))
    cos_i = np.cos(np.radians(btf_directions()[:, 0]))[:, None, None, None]
    np.testing.assert_allclose(ds.texels(slice(None), slice(None)), x * cos_i, rtol=1e-4, atol=1e-6)
    assert ds.pixel_pitch_mm == pytest.approx(0.05)
    assert ds.provenance["format"] == "ubo2014-fmf0"


def test_import_custom_sampling(tmp_path):
    lights = np.array([[0.0, 0.0], [40.0, 10.0], [70.0, 200.0]])
    views = np.array([[10.0, 30.0], [55.0, 300.0]])
    rng = np.random.default_rng(0)
    m = rng.uniform(0.1, 1.0, (6 * 3, 4))
    p = write_ubo2014(tmp_path / "c.btf", lights=lights, views=views, width=2, height=2,
                      planes=[_svd_plane(m)], variant="FMF1")
    ds = open_imageset(import_ubo2014(p, tmp_path / "c.zarr", dtype="float32", progress=False))
    assert ds.sampling == "custom" and ds.shape == (6, 2, 2, 3)
    np.testing.assert_allclose(ds.directions[4], [40.0, 10.0, 55.0, 300.0], atol=1e-4)  # view 1, light 1
    want = m.reshape(6, 3, 2, 2)[:, :, ::-1].transpose(0, 2, 3, 1)
    np.testing.assert_allclose(ds.texels(slice(None), slice(None)), want, rtol=1e-5)


# ------------------------------------------------------------------------------ broken files
@pytest.fixture(scope="module")
def tiny_file(tmp_path_factory) -> bytes:
    d = tmp_path_factory.mktemp("ubo-tiny")
    ang = np.array([[0.0, 0.0], [30.0, 90.0], [60.0, 180.0]])
    m = np.random.default_rng(0).uniform(0.1, 1.0, (9 * 3, 4))
    p = write_ubo2014(d / "t.btf", lights=ang, views=ang, width=2, height=2, planes=[_svd_plane(m)],
                      xml="<btfscan/>")
    return p.read_bytes()


def test_rejects_truncated_and_inconsistent(tmp_path, tiny_file):
    p = tmp_path / "bad.btf"
    for cut in (0, 5, 12, 40, 300, len(tiny_file) // 2, len(tiny_file) - 1):
        p.write_bytes(tiny_file[:cut])
        with pytest.raises(BtfscanError, match=r"bad\.btf: (truncated|not a UBO2014|meta block)"):
            read_ubo2014(p)
    p.write_bytes(tiny_file + b"\0\0\0\0")
    with pytest.raises(BtfscanError, match="4 bytes after the factors"):
        read_ubo2014(p)
    p.write_bytes(b"!BDIF06R2!" + tiny_file[10:])
    with pytest.raises(BtfscanError, match="not a UBO2014 factorised BTF"):
        read_ubo2014(p)
    b = bytearray(tiny_file)
    b[10:14] = np.uint32(999).tobytes()  # meta block size
    p.write_bytes(bytes(b))
    with pytest.raises(BtfscanError, match="meta block is .* bytes but its header says 999"):
        read_ubo2014(p)
    with pytest.raises(BtfscanError, match="cannot open"):
        read_ubo2014(tmp_path / "missing.btf")
    ang = np.array([[0.0, 0.0], [30.0, 90.0]])
    wrong = tmp_path / "rows.btf"
    write_ubo2014(wrong, lights=ang, views=ang, width=2, height=2,
                  planes=[_svd_plane(np.ones((3 * 4 + 3, 4)))])
    with pytest.raises(BtfscanError, match="U has 15 rows; expected .* = 12"):
        read_ubo2014(wrong)
    write_ubo2014(wrong, lights=ang, views=ang, width=3, height=2, planes=[_svd_plane(np.ones((12, 4)))])
    with pytest.raises(BtfscanError, match="S·V has 4 rows; expected width × height = 6"):
        read_ubo2014(wrong)
    write_ubo2014(wrong, lights=[[95.0, 0.0]], views=ang, width=2, height=2, planes=[_svd_plane(np.ones((6, 4)))])
    with pytest.raises(BtfscanError, match="elevation θ lies outside"):
        read_ubo2014(wrong)


def test_cli_round_trip(tmp_path, low_rank_export, run_cli, capsys):
    _, store, _ = low_rank_export
    out = tmp_path / "cli.btf"
    assert run_cli(["export", str(store), "--format", "ubo2014", "--out", str(out), "--components", "4",
                    "--chroma-components", "2", "--quiet"]) == 0
    cap = capsys.readouterr()
    assert cap.out.strip() == str(out) and cap.err == ""
    assert run_cli(["export", str(store), "--format", "ubo2014", "--out", str(out), "--quiet"]) == 1
    assert "exists" in capsys.readouterr().err
    back = tmp_path / "cli.zarr"
    assert run_cli(["import", str(out), "--out", str(back), "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == str(back)
    assert open_imageset(back).shape == (6561, 6, 8, 3)
    (tmp_path / "junk.btf").write_bytes(b"!FMF12FCE")
    assert run_cli(["import", str(tmp_path / "junk.btf"), "--out", str(tmp_path / "j.zarr")]) == 1
    assert "junk.btf: truncated file" in capsys.readouterr().err
    assert run_cli(["export", str(store), "--format", "ubo2014", "--out", str(tmp_path / "k.btf"),
                    "--components", "0"]) == 2


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_fuzz_only_btfscan_errors(tiny_file, tmp_path_factory, data):
    """Truncated and corrupted files: the reader either reads them or raises BtfscanError, nothing else."""
    b = bytearray(tiny_file)
    for _ in range(data.draw(st.integers(0, 4))):
        i = data.draw(st.integers(0, len(b) - 1))
        b[i] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        b = b[: data.draw(st.integers(0, len(b)))]
    p = tmp_path_factory.getbasetemp() / "fuzz.btf"
    p.write_bytes(bytes(b))
    try:
        r = read_ubo2014(p)
    except BtfscanError as exc:
        assert str(p) in str(exc)
        return
    r.images(slice(None))
