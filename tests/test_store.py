"""The image-set store (docs/conventions.md): round trips, interrupted writes, bad input."""

import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from btfscan import BtfscanError
from btfscan.geometry import btf_directions, rig_slices
from btfscan.io import create_imageset, open_imageset, write_imageset


def _dirs(n):
    rng = np.random.default_rng(0)
    return np.column_stack([rng.uniform(0, 75, n), rng.uniform(0, 360, n), rng.uniform(0, 75, n), rng.uniform(0, 360, n)])


@pytest.mark.parametrize("dtype,tol", [("float16", 1e-3), ("float32", 0.0)])
def test_round_trip(tmp_path, dtype, tol):
    rng = np.random.default_rng(3)
    imgs = rng.uniform(0, 1, (10, 7, 9, 3)).astype(np.float32)
    dirs = _dirs(10)
    p = write_imageset(tmp_path / "a.zarr", imgs, dirs, kind="btf", sampling="custom", dtype=dtype,
                       pixel_pitch_mm=0.0747, provenance={"material": "test"})
    ds = open_imageset(p)
    assert ds.shape == (10, 7, 9, 3)
    assert ds.images.dtype == np.dtype(dtype)
    np.testing.assert_allclose(ds.texels(slice(None), slice(None)), imgs, rtol=tol, atol=tol)
    np.testing.assert_array_equal(ds.directions, dirs)
    assert ds.kind == "btf" and ds.sampling == "custom" and ds.pixel_pitch_mm == 0.0747
    assert ds.provenance["material"] == "test" and ds.provenance["tool"] == "btfscan"
    np.testing.assert_allclose(ds.image(4), imgs[4], rtol=tol, atol=tol)
    np.testing.assert_allclose(ds.image_at(*dirs[6]), imgs[6], rtol=tol, atol=tol)
    np.testing.assert_allclose(ds.texels(slice(2, 5), slice(1, 8)), imgs[:, 2:5, 1:8], rtol=tol, atol=tol)
    np.testing.assert_allclose(np.asarray(ds.to_dask()[3]), imgs[3], rtol=tol, atol=tol)


def test_chunked_append_and_block_writes(tmp_path):
    dirs = btf_directions()[:200]
    rng = np.random.default_rng(5)
    full = rng.uniform(0, 2, (200, 70, 66, 3)).astype(np.float32)
    with create_imageset(tmp_path / "b.zarr", directions=dirs, height=70, width=66, kind="btf",
                         sampling="custom", dtype="float32") as w:
        for start in range(0, 200, 37):
            w.write(start, full[start : start + 37])
    np.testing.assert_array_equal(open_imageset(tmp_path / "b.zarr").texels(slice(None), slice(None)), full)
    with create_imageset(tmp_path / "c.zarr", directions=dirs, height=70, width=66, kind="btf",
                         sampling="custom", dtype="float32") as w:
        for r in range(0, 70, 32):
            for c in range(0, 66, 32):
                w.write_block(slice(r, r + 32), slice(c, c + 32), full[:, r : r + 32, c : c + 32])
    np.testing.assert_array_equal(open_imageset(tmp_path / "c.zarr").texels(slice(None), slice(None)), full)


def test_image_at_theta_zero_ignores_azimuth(tmp_path):
    dirs = btf_directions()[:3]
    imgs = np.arange(3 * 2 * 2 * 3, dtype=np.float32).reshape(3, 2, 2, 3)
    ds = open_imageset(write_imageset(tmp_path / "z.zarr", imgs, dirs, kind="btf", sampling="custom", dtype="float32"))
    np.testing.assert_array_equal(ds.image_at(0, 0, 0, 123.0), imgs[0])
    with pytest.raises(BtfscanError, match="no image at"):
        ds.image_at(30, 7, 0, 0)


def test_slice_set_metadata(tmp_path):
    slices = rig_slices(arm_offset=90.0)
    n = 16
    si = np.repeat(np.arange(8), 2)
    p = write_imageset(tmp_path / "s.zarr", np.zeros((n, 3, 3, 3)), _dirs(n), kind="slices", sampling="slices",
                       slice_index=si, slices=slices)
    ds = open_imageset(p, kind="slices")
    np.testing.assert_array_equal(ds.slice_index, si)
    assert ds.slices == slices


def test_interrupted_write_is_not_complete(tmp_path):
    path = tmp_path / "int.zarr"
    with pytest.raises(RuntimeError):
        with create_imageset(path, directions=_dirs(4), height=2, width=2, kind="btf", sampling="custom") as w:
            w.write(0, np.ones((2, 2, 2, 3)))
            raise RuntimeError("simulated crash")
    assert not path.exists()
    assert Path(str(path) + ".partial").exists()
    with pytest.raises(BtfscanError, match="interrupted"):
        open_imageset(path)
    with pytest.raises(BtfscanError, match="incomplete"):
        open_imageset(str(path) + ".partial")
    # running again starts clean and completes
    write_imageset(path, np.ones((4, 2, 2, 3)), _dirs(4), kind="btf", sampling="custom")
    assert open_imageset(path).n_images == 4 and not Path(str(path) + ".partial").exists()


def test_overwrite_replaces_previous_complete_store(tmp_path):
    path = tmp_path / "o.zarr"
    write_imageset(path, np.ones((4, 2, 2, 3)), _dirs(4), kind="btf", sampling="custom")
    with pytest.raises(BtfscanError, match="exists"):
        write_imageset(path, np.full((5, 2, 2, 3), 2.0), _dirs(5), kind="btf", sampling="custom")
    assert open_imageset(path).n_images == 4
    write_imageset(path, np.full((5, 2, 2, 3), 2.0), _dirs(5), kind="btf", sampling="custom", overwrite=True)
    assert open_imageset(path).n_images == 5


def test_bad_inputs(tmp_path):
    with pytest.raises(BtfscanError, match="no such image set"):
        open_imageset(tmp_path / "missing.zarr")
    f = tmp_path / "file.zarr"
    f.write_text("hello")
    with pytest.raises(BtfscanError, match="not an image set"):
        open_imageset(f)
    g = zarr.open_group(str(tmp_path / "other.zarr"), mode="w")
    g.attrs["format"] = "something-else"
    with pytest.raises(BtfscanError, match="not a btfscan image set"):
        open_imageset(tmp_path / "other.zarr")
    p = write_imageset(tmp_path / "btf.zarr", np.ones((4, 2, 2, 3)), _dirs(4), kind="btf", sampling="custom")
    with pytest.raises(BtfscanError, match="expected a 'slices' image set"):
        open_imageset(p, kind="slices")
    with pytest.raises(BtfscanError, match="end in '.zarr'"):
        create_imageset(tmp_path / "x.npy", directions=_dirs(2), height=1, width=1, kind="btf", sampling="custom")
    with pytest.raises(BtfscanError, match=r"directions must be \(N, 4\)"):
        create_imageset(tmp_path / "x.zarr", directions=np.zeros((3, 3)), height=1, width=1, kind="btf", sampling="custom")
    with pytest.raises(BtfscanError, match="4 directions for 3 images"):
        write_imageset(tmp_path / "y.zarr", np.ones((3, 2, 2, 3)), _dirs(4), kind="btf", sampling="custom")
    with pytest.raises(BtfscanError, match="float16 or float32"):
        create_imageset(tmp_path / "x.zarr", directions=_dirs(2), height=1, width=1, kind="btf", sampling="custom", dtype="uint8")
    with pytest.raises(BtfscanError, match="slice_index"):
        write_imageset(tmp_path / "s.zarr", np.ones((4, 2, 2, 3)), _dirs(4), kind="slices", sampling="slices")


def test_mismatched_shapes_detected(tmp_path):
    p = write_imageset(tmp_path / "m.zarr", np.ones((4, 2, 2, 3)), _dirs(4), kind="btf", sampling="custom")
    g = zarr.open_group(str(p), mode="r+")
    d = g.create_array("directions", shape=(5, 4), dtype="float64", overwrite=True)
    d[...] = _dirs(5)
    with pytest.raises(BtfscanError, match=r"'directions' has shape \(5, 4\), expected \(4, 4\)"):
        open_imageset(p)


@pytest.mark.parametrize("compression", ["none", "lz4"])
def test_write_region_matches_zarr_including_edge_chunks(tmp_path, compression):
    from btfscan.io import write_region

    rng = np.random.default_rng(7)
    full = rng.uniform(0, 1, (200, 70, 66, 3)).astype(np.float16)
    with create_imageset(tmp_path / "r.zarr", directions=_dirs(200), height=70, width=66, kind="btf",
                         sampling="custom", chunks=(81, 32, 32, 3), compression=compression) as w:
        # regions that hit full chunks, edge chunks and chunks shared by two writes
        for t0, t1 in ((0, 81), (81, 200)):
            for r0, r1 in ((0, 32), (32, 70)):
                for c0, c1 in ((0, 40), (40, 66)):
                    write_region(w.images, (t0, r0, c0, 0), full[t0:t1, r0:r1, c0:c1])
    np.testing.assert_array_equal(open_imageset(tmp_path / "r.zarr").texels(slice(None), slice(None)), full)
    leftovers = [p for p in (tmp_path / "r.zarr").rglob("*") if ".tmp" in p.name]
    assert leftovers == []
