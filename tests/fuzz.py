"""Fuzzing of every reader a user can point at a file, and kill tests of the writing commands.

Each fuzz target builds a small valid input once (a template), then for every case draws a
mutation of it with hypothesis (truncated, overwritten, inserted or deleted bytes; TOML fields
set to wrong types, NaN, out-of-range values or removed; store attributes and arrays replaced
by ones of the wrong shape or dtype or holding NaN; files removed or replaced by folders) and
runs the reader on it. The only acceptable failure is :class:`btfscan.BtfscanError`; any other
exception is a crash and a case over 5 s is a slow case.

``python -m tests.fuzz --cases 100000`` (``make fuzz``) runs the targets with that many cases in
all and prints per reader the cases, crashes and slow cases, then the kill tests
(``--kills 10`` per command; a kill counts only when it lands while the command runs, runs that end
first are retried); ``tests/test_fuzz.py`` runs a short profile in ``make test``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tomli_w
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from btfscan import BtfscanError

SLOW_S = 5.0
ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------
# mutations


def mutate_bytes(data: st.DataObject, blob: bytes) -> bytes:
    """One to three random edits of ``blob``: truncate, overwrite, insert, delete, NaN/∞ patterns."""
    b = bytearray(blob)
    for _ in range(data.draw(st.integers(1, 3), label="edits")):
        op = data.draw(st.sampled_from(["truncate", "overwrite", "insert", "delete", "nan", "big", "empty"]),
                       label="op")
        n = len(b)
        at = data.draw(st.integers(0, max(n - 1, 0)), label="at")
        if op == "truncate":
            del b[at:]
        elif op == "overwrite":
            b[at:at + 8] = data.draw(st.binary(min_size=1, max_size=8), label="bytes")
        elif op == "insert":
            b[at:at] = data.draw(st.binary(min_size=1, max_size=16), label="bytes")
        elif op == "delete":
            del b[at:at + data.draw(st.integers(1, 64), label="len")]
        elif op == "nan":
            pat = data.draw(st.sampled_from([np.float64(np.nan).tobytes(), np.float32(np.nan).tobytes(),
                                             np.float32(np.inf).tobytes(), b"\xff\xff\xff\xff",
                                             b"\x00\x00\x00\x80"]), label="pattern")
            b[at:at + len(pat)] = pat
        elif op == "big":  # a huge count or size field
            b[at:at + 4] = data.draw(st.sampled_from([b"\xff\xff\xff\x7f", b"\x00\x00\x00\x40",
                                                      b"\xff\xff\xff\xff"]), label="big")
        else:
            b = bytearray()
    return bytes(b)


_WEIRD = st.one_of(
    st.none(), st.booleans(), st.integers(-10**12, 10**12), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12), st.lists(st.floats(allow_nan=True), max_size=4),
    st.lists(st.integers(-5, 5), max_size=4), st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


def _paths(d, prefix=()) -> list[tuple]:
    out = []
    if isinstance(d, dict):
        for k, v in d.items():
            out.append((*prefix, k))
            out += _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out.append((*prefix, i))
            out += _paths(v, (*prefix, i))
    return out


def mutate_tree(data: st.DataObject, tree: dict, *, weird=_WEIRD) -> dict:
    """Set, delete or add fields of a nested dict/list (a parsed TOML or JSON document)."""
    tree = json.loads(json.dumps(tree, default=float))
    for _ in range(data.draw(st.integers(1, 3), label="edits")):
        paths = _paths(tree)
        if not paths:
            break
        path = data.draw(st.sampled_from(paths), label="path")
        parent = tree
        for k in path[:-1]:
            parent = parent[k]
        op = data.draw(st.sampled_from(["set", "delete", "add"]), label="op")
        if op == "delete":
            del parent[path[-1]]
        elif op == "add" and isinstance(parent, dict):
            parent[data.draw(st.text(min_size=1, max_size=6), label="key")] = data.draw(weird, label="value")
        else:
            parent[path[-1]] = data.draw(weird, label="value")
    return tree


def _toml_safe(x):
    """Values TOML can hold (None dropped), so that a mutated tree can be written back."""
    if isinstance(x, dict):
        return {str(k): _toml_safe(v) for k, v in x.items() if v is not None}
    if isinstance(x, list):
        return [_toml_safe(v) for v in x if v is not None]
    return x


def write_toml_or_bytes(data: st.DataObject, path: Path, tree: dict, text: bytes) -> None:
    """A mutated TOML document at ``path``: fields edited, or the text's bytes edited."""
    if data.draw(st.booleans(), label="edit fields"):
        try:
            path.write_bytes(tomli_w.dumps(_toml_safe(mutate_tree(data, tree))).encode())
            return
        except (TypeError, ValueError):
            pass
    path.write_bytes(mutate_bytes(data, text))


# --------------------------------------------------------------------------------------------
# templates (built once per run, in a temporary folder)


def tiny_video(path: Path, *, n: int = 6, w: int = 64, h: int = 48, fps: int = 10) -> Path:
    import av

    with av.open(str(path), "w", format="avi") as out:
        s = out.add_stream("mjpeg", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuvj420p"
        rng = np.random.default_rng(0)
        for k in range(n):
            img = np.clip(rng.normal(128, 40, (h, w, 3)) + 10 * k, 0, 255).astype(np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    return path


def damage_frame(src: Path, dst: Path, frame: int) -> Path:
    """A copy of the M-JPEG video ``src`` at ``dst`` whose frame ``frame`` is cut short by an
    end-of-image marker in the middle of its data (as a dropped transfer leaves it): a frame the
    decoder conceals silently (the rest of the image made up) unless asked to detect errors."""
    import av

    with av.open(str(src)) as c:
        packets = [(p.pos, p.size) for p in c.demux(c.streams.video[0]) if p.size]
    pos, size = packets[frame]
    blob = bytearray(src.read_bytes())
    blob[pos + size // 2: pos + size // 2 + 2] = b"\xff\xd9"
    dst.write_bytes(bytes(blob))
    return dst


def png_bomb(path: Path, side: int = 9000, *, rows: int = 1) -> Path:
    """An 8-bit RGB PNG whose header says side × side pixels, with the first ``rows`` rows of data
    (all of them: a valid image of a few hundred kB that decodes to side²·3 bytes)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    z = zlib.compressobj(1)
    row = bytes(1 + 3 * side)
    idat = b"".join(z.compress(row) for _ in range(rows)) + z.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0))
                     + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


class Templates:
    """Valid small inputs of every reader, built lazily in ``root``."""

    def __init__(self, root: Path):
        self.root = root
        self._cache: dict[str, object] = {}

    def get(self, name: str, build: Callable[[Path], object]):
        if name not in self._cache:
            d = self.root / name
            d.mkdir(parents=True, exist_ok=True)
            self._cache[name] = build(d)
        return self._cache[name]

    def brdf(self) -> bytes:
        def build(d):
            from btfscan.io import black_reference_brdf, write_utia_brdf

            return write_utia_brdf(black_reference_brdf(), d / "black.brdf").read_bytes()

        return self.get("brdf", build)

    def rig(self) -> tuple[dict, bytes]:
        def build(d):
            from btfscan.io import default_rig, save_rig

            p = save_rig(default_rig(), d / "rig.toml")
            text = p.read_bytes()
            return tomllib.loads(text.decode()), text

        return self.get("rig", build)

    def chart(self) -> tuple[dict, bytes]:
        def build(d):
            from btfscan.io import default_chart_path

            text = default_chart_path().read_bytes()
            return tomllib.loads(text.decode()), text

        return self.get("chart", build)

    def video(self) -> bytes:
        return self.get("video", lambda d: tiny_video(d / "v.avi").read_bytes())

    def store(self) -> Path:
        def build(d):
            from btfscan.geometry import rig_slices
            from btfscan.io import write_imageset

            rng = np.random.default_rng(1)
            specs = rig_slices()
            dirs = np.concatenate([s.directions(np.array([0.0, 120.0])) for s in specs])
            si = np.repeat(np.arange(8), 2)
            return write_imageset(d / "s.zarr", rng.random((16, 4, 5, 3), np.float32), dirs, kind="slices",
                                  sampling="slices", slice_index=si, slices=specs, dtype="float32")

        return self.get("store", build)

    def factorised(self) -> Path:
        def build(d):
            from btfscan.geometry import btf_directions
            from btfscan.io import compress_btf, write_imageset

            rng = np.random.default_rng(2)
            dirs = btf_directions()[::81][:40]
            src = write_imageset(d / "b.zarr", rng.random((40, 4, 4, 3), np.float32), dirs, kind="btf",
                                 sampling="custom", dtype="float32")
            return compress_btf(src, d / "f.zarr", components=2, progress=False)

        return self.get("factorised", build)

    def ubo(self) -> dict[str, bytes]:
        def build(d):
            from btfscan.io import write_ubo2014

            rng = np.random.default_rng(3)
            lights = np.array([[0.0, 0.0], [30.0, 90.0]])
            views = np.array([[0.0, 0.0], [45.0, 180.0]])
            w = h = 2
            out = {}
            for variant in ("FMF0", "FMF1", "DFMF"):
                if variant == "DFMF":
                    planes = [(np.ones(1), rng.random((4, 1)), rng.random((w * h, 1))) for _ in range(3)]
                else:
                    planes = [(np.ones(1), rng.random((12, 1)), rng.random((w * h, 1)))]
                p = write_ubo2014(d / f"{variant}.btf", lights=lights, views=views, width=w, height=h,
                                  planes=planes, variant=variant)
                out[variant] = p.read_bytes()
            return out

        return self.get("ubo", build)

    def utia_folder(self) -> Path:
        def build(d):
            from btfscan.io import export_utia

            rng = np.random.default_rng(4)
            from btfscan.geometry import btf_directions
            from btfscan.io import write_imageset

            dirs = btf_directions()[:3]
            src = write_imageset(d / "b.zarr", rng.random((3, 3, 4, 3), np.float32), dirs, kind="btf",
                                 sampling="custom", dtype="float32")
            return export_utia(src, d / "utia", format="png", progress=False)

        return self.get("utia", build)

    def capture(self) -> Path:
        """A capture folder whose files all parse: rig (64×48 at 10 fps), 8 tiny videos, targets."""

        def build(d):
            import dataclasses

            import cv2

            from btfscan.io import default_chart_path, default_rig, save_rig

            rig = default_rig()
            rig = dataclasses.replace(rig, camera=dataclasses.replace(rig.camera, resolution=(64, 48), fps=10.0))
            cap = d / "cap"
            (cap / "videos").mkdir(parents=True)
            (cap / "targets").mkdir()
            (cap / "calibration").mkdir()
            save_rig(rig, cap / "rig.toml")
            video = self.video()
            for s in rig.slices:
                (cap / s.video).write_bytes(video)
            (cap / "targets" / "black.brdf").write_bytes(self.brdf())
            shutil.copy(default_chart_path(), cap / "targets" / "chart.toml")
            cv2.imwrite(str(cap / "calibration" / "000.png"), np.full((48, 64), 128, np.uint8))
            return cap

        return self.get("capture", build)


# --------------------------------------------------------------------------------------------
# targets: each writes one drawn mutation into the empty folder ``work`` and returns the reading
# step (timed on its own, and run again on the same input when it is slow)

Reader = Callable[[], object]


def _target_utia_brdf(T: Templates, data: st.DataObject, work: Path) -> Reader:
    from btfscan.io import read_utia_brdf

    p = work / "x.brdf"
    kind = data.draw(st.sampled_from(["bytes", "missing", "folder"]), label="kind")
    if kind == "bytes":
        p.write_bytes(mutate_bytes(data, T.brdf()))
    elif kind == "folder":
        p.mkdir()
    return lambda: read_utia_brdf(p).evaluate(30.0, 0.0, 30.0, 180.0)


def _target_rig(T: Templates, data: st.DataObject, work: Path) -> Reader:
    from btfscan.io import load_rig

    tree, text = T.rig()
    p = work / "rig.toml"
    write_toml_or_bytes(data, p, tree, text)

    def read():
        rig = load_rig(p)
        rig.slice_specs()
        [rig.canonical_index(e) for e in rig.slices]

    return read


def _target_chart(T: Templates, data: st.DataObject, work: Path) -> Reader:
    from btfscan.io import Chart, load_chart

    tree, text = T.chart()
    p = work / "chart.toml"
    write_toml_or_bytes(data, p, tree, text)
    return lambda: load_chart(p).patch_centers_mm(Chart())


def _target_video(T: Templates, data: st.DataObject, work: Path) -> Reader:
    from btfscan.process import decode_frames, scan_video, video_info

    p = work / "v.avi"
    blob = T.video()
    frames: list[int] = []
    if data.draw(st.integers(0, 3), label="damaged frames") == 0:  # frames cut short, the rest intact
        frames = data.draw(st.lists(st.integers(0, 5), min_size=1, max_size=4, unique=True), label="frames")
        p.write_bytes(blob)
        for k in frames:
            damage_frame(p, p, k)
        blob = p.read_bytes()
    elif data.draw(st.booleans(), label="middle"):  # a corrupt frame in the middle: overwrite bytes there
        at = data.draw(st.integers(len(blob) // 3, 2 * len(blob) // 3), label="at")
        junk = data.draw(st.binary(min_size=1, max_size=256), label="junk")
        blob = blob[:at] + junk + blob[at + len(junk):]
    else:
        blob = mutate_bytes(data, blob)
    p.write_bytes(blob)

    def read():
        info = video_info(p)
        scan = scan_video(p, progress=False)
        decode_frames(p, np.arange(len(scan.brightness)), progress=False)
        assert info.width > 0
        if frames:  # every damaged frame found (more than half damaged is an error instead)
            assert sorted(scan.corrupt.tolist()) == sorted(frames), (scan.corrupt, frames)

    return read


def _edit_store(data: st.DataObject, store: Path) -> None:
    """Edit a copied store: its attributes, an array's metadata or chunks, or remove parts."""
    import zarr

    arrays = sorted(p.name for p in store.iterdir() if (p / "zarr.json").exists())
    op = data.draw(st.sampled_from(["attrs", "array", "chunks", "metadata", "remove", "complete-lies"]),
                   label="store op")
    if op == "attrs":
        meta_p = store / "zarr.json"
        meta = json.loads(meta_p.read_text())
        meta["attributes"] = mutate_tree(data, meta["attributes"])
        meta_p.write_text(json.dumps(meta))
    elif op == "array":
        name = data.draw(st.sampled_from(arrays + ["images", "directions"]), label="array")
        shape = tuple(data.draw(st.lists(st.integers(0, 20), min_size=0, max_size=5), label="shape"))
        dtype = data.draw(st.sampled_from(["float32", "float64", "float16", "int16", "uint8", "bool", "int64"]),
                          label="dtype")
        fill = data.draw(st.sampled_from([0.0, np.nan, np.inf, -1.0, 1e30]), label="value")
        shutil.rmtree(store / name, ignore_errors=True)
        g = zarr.open_group(str(store), mode="a")
        a = np.full(shape, fill if np.dtype(dtype).kind == "f" else 1, dtype=dtype)
        g.create_array(name, data=a) if hasattr(g, "create_array") else g.array(name, a)
    elif op == "chunks":
        name = data.draw(st.sampled_from(arrays), label="array")
        chunks = sorted(p for p in (store / name).rglob("*") if p.is_file() and p.name != "zarr.json")
        if chunks:
            c = data.draw(st.sampled_from(chunks), label="chunk")
            if data.draw(st.booleans(), label="delete"):
                c.unlink()
            else:
                c.write_bytes(mutate_bytes(data, c.read_bytes()))
    elif op == "metadata":
        name = data.draw(st.sampled_from(arrays + [""]), label="array")
        p = store / name / "zarr.json" if name else store / "zarr.json"
        p.write_bytes(mutate_bytes(data, p.read_bytes()))
    elif op == "remove":
        name = data.draw(st.sampled_from(arrays + ["zarr.json"]), label="remove")
        q = store / name
        shutil.rmtree(q) if q.is_dir() else q.unlink()
    else:  # "complete" says done, but an image chunk is gone (a write killed half-way, renamed by hand)
        chunks = sorted(p for p in (store / "images").rglob("*") if p.is_file() and p.name != "zarr.json")
        for c in chunks[data.draw(st.integers(0, max(len(chunks) - 1, 0)), label="from"):]:
            c.unlink()


def _read_store(p: Path) -> None:
    from btfscan.io import open_imageset

    ds = open_imageset(p)
    ds.image(0)
    ds.texels(slice(0, 2), slice(0, 2))
    ds.slices
    ds.index_of(*ds.directions[0]) if len(ds.directions) else None


def _target_store(T: Templates, data: st.DataObject, work: Path) -> Reader:
    p = work / "s.zarr"
    shutil.copytree(T.store(), p)
    _edit_store(data, p)
    return lambda: _read_store(p)


def _target_factorised(T: Templates, data: st.DataObject, work: Path) -> Reader:
    p = work / "f.zarr"
    shutil.copytree(T.factorised(), p)
    _edit_store(data, p)
    return lambda: _read_store(p)


def _target_ubo2014(T: Templates, data: st.DataObject, work: Path) -> Reader:
    from btfscan.io import read_ubo2014

    blobs = T.ubo()
    variant = data.draw(st.sampled_from(sorted(blobs)), label="variant")
    p = work / "x.btf"
    p.write_bytes(mutate_bytes(data, blobs[variant]))

    def read():
        b = read_ubo2014(p)
        b.images(slice(0, b.n_images))

    return read


def _target_ubo2014_import(T: Templates, data: st.DataObject, work: Path) -> Reader:
    from btfscan.io import import_ubo2014, open_imageset

    blobs = T.ubo()
    p = work / "x.btf"
    p.write_bytes(mutate_bytes(data, blobs[data.draw(st.sampled_from(sorted(blobs)), label="variant")]))
    return lambda: open_imageset(import_ubo2014(p, work / "o.zarr", progress=False)).image(0)


def _target_utia_folder(T: Templates, data: st.DataObject, work: Path) -> Reader:
    from btfscan.io import import_utia, open_imageset

    src = work / "utia"
    shutil.copytree(T.utia_folder(), src)
    files = sorted(p for p in src.rglob("*") if p.is_file())
    for _ in range(data.draw(st.integers(1, 3), label="edits")):
        op = data.draw(st.sampled_from(["corrupt", "delete", "rename", "folder", "sidecar", "extra", "huge"]),
                       label="op")
        files = sorted(p for p in src.rglob("*") if p.is_file())
        if not files:
            break
        f = data.draw(st.sampled_from(files), label="file")
        if op == "corrupt":
            f.write_bytes(mutate_bytes(data, f.read_bytes()))
        elif op == "huge":  # a PNG whose header declares a huge image (a damaged size, a decompression bomb)
            png_bomb(f, data.draw(st.sampled_from([5000, 9000, 70000]), label="side"))
        elif op == "delete":
            f.unlink()
        elif op == "rename":
            name = data.draw(st.sampled_from(["tl000_pl000_tv000_pv000.png", "tl999_pl999_tv030_pv000.png",
                                              "tl015_pl000_tv000_pv000.exr", "TL000_PL000_TV000_PV000.PNG",
                                              "tl015_pl000_tv000_pv000.png"]), label="name")
            dest = f.parent / name
            if dest.exists() and dest.is_dir():
                continue
            f.rename(dest)
        elif op == "folder":
            f.unlink()
            f.mkdir()
        elif op == "sidecar":
            side = [p for p in files if p.suffix == ".json"]
            if side:
                try:
                    tree = json.loads(side[0].read_text())
                    side[0].write_text(json.dumps(mutate_tree(data, tree)))
                except ValueError:
                    side[0].write_bytes(mutate_bytes(data, side[0].read_bytes()))
        else:
            (f.parent / "tl030_pl000_tv000_pv000.png").write_bytes(data.draw(st.binary(max_size=64), label="png"))
    return lambda: open_imageset(import_utia(src, work / "o.zarr", progress=False, workers=1)).image(0)


def _target_capture(T: Templates, data: st.DataObject, work: Path) -> Reader:
    from btfscan.process import calibration_frames, load_inputs

    cap = work / "cap"
    shutil.copytree(T.capture(), cap)
    files = sorted(p.relative_to(cap) for p in cap.rglob("*") if p.is_file())
    for _ in range(data.draw(st.integers(1, 2), label="edits")):
        f = cap / data.draw(st.sampled_from(files), label="file")
        op = data.draw(st.sampled_from(["corrupt", "delete", "folder", "empty", "swap-chart", "rig-field"]),
                       label="op")
        if not f.is_file() or (op in ("swap-chart", "rig-field") and not (cap / "rig.toml").is_file()) or (
                op == "swap-chart" and (cap / "targets" / "chart.toml").is_dir()):
            continue  # an earlier edit removed (or replaced by a folder) what this one edits
        if op == "corrupt":
            f.write_bytes(mutate_bytes(data, f.read_bytes()))
        elif op == "delete":
            f.unlink()
        elif op == "folder":
            f.unlink()
            f.mkdir()
        elif op == "empty":
            f.write_bytes(b"")
        elif op == "swap-chart":  # the wrong file named as the chart
            (cap / "targets" / "chart.toml").write_bytes((cap / "rig.toml").read_bytes())
        else:
            tree, text = T.rig()
            tree = dict(tree)
            tree["camera"] = dict(tree["camera"], resolution=[64, 48], fps=10.0)
            write_toml_or_bytes(data, cap / "rig.toml", tree, tomli_w.dumps(tree).encode())
    return lambda: list(calibration_frames(load_inputs(cap).capture))


TARGETS: dict[str, Callable[[Templates, st.DataObject, Path], None]] = {
    "utia-brdf": _target_utia_brdf,
    "rig-file": _target_rig,
    "chart-file": _target_chart,
    "video": _target_video,
    "capture-folder": _target_capture,
    "store": _target_store,
    "factorised-store": _target_factorised,
    "ubo2014-read": _target_ubo2014,
    "ubo2014-import": _target_ubo2014_import,
    "utia-folder-import": _target_utia_folder,
}

# the template each target mutates (built before the timed cases)
TEMPLATE_OF = {"utia-brdf": "brdf", "rig-file": "rig", "chart-file": "chart", "video": "video",
               "capture-folder": "capture", "store": "store", "factorised-store": "factorised",
               "ubo2014-read": "ubo", "ubo2014-import": "ubo", "utia-folder-import": "utia_folder"}

# share of the cases per target: most go to the readers that take milliseconds a case (the store,
# capture and folder readers copy a template each case and take 0.1-0.3 s)
WEIGHTS = {"utia-brdf": 2.5, "rig-file": 28.0, "chart-file": 18.0, "video": 4.0, "capture-folder": 2.0,
           "store": 3.0, "factorised-store": 1.5, "ubo2014-read": 40.0, "ubo2014-import": 2.0,
           "utia-folder-import": 1.0}


@dataclass
class FuzzResult:
    target: str
    cases: int = 0
    rejected: int = 0  # BtfscanError: a named refusal
    accepted: int = 0
    slow: int = 0  # reading took over SLOW_S, and again when rerun on the same input
    stalls: int = 0  # over SLOW_S once, under it when rerun on the same input (the machine, not the reader)
    crashes: list[str] = field(default_factory=list)
    slowest: list[tuple[float, float, float, str]] = field(default_factory=list)  # (s, CPU s, rerun s, kept input)
    max_read_s: float = 0.0
    seconds: float = 0.0


def _read_once(read: Reader) -> tuple[str, str | None, float, float]:
    """Run one reading step: (outcome, crash description, seconds, CPU seconds of the process)."""
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        read()
        outcome, crash = "accepted", None
    except BtfscanError:
        outcome, crash = "rejected", None
    except Exception as exc:  # a crash: anything but a named refusal
        tb = traceback.extract_tb(exc.__traceback__)[-1]
        outcome = "crash"
        crash = f"{type(exc).__name__}: {str(exc)[:160]} at {Path(tb.filename).name}:{tb.lineno}"
    return outcome, crash, time.perf_counter() - t0, time.process_time() - c0


def _clear_outputs(work: Path) -> None:
    """Remove what a reading step wrote (the importers' ``o.zarr``), so that it can run again."""
    for p in (work / "o.zarr", work / "o.zarr.partial"):
        shutil.rmtree(p, ignore_errors=True)


def run_target(name: str, cases: int, *, templates: Templates, seed: int | None = None,
               keep: Path | None = None) -> FuzzResult:
    """Run ``cases`` hypothesis cases of target ``name``; every case's outcome is counted (no shrinking).

    Only the reading step is timed. A case over ``SLOW_S`` is read again on the same input: slow
    when the rerun is over ``SLOW_S`` too, a stall of the machine otherwise (both are counted, and
    the input of each is kept under ``keep`` when given)."""
    import btfscan.process  # noqa: F401  (imports outside the timed cases)

    fn = TARGETS[name]
    getattr(templates, TEMPLATE_OF[name])()
    res = FuzzResult(name)
    base = templates.root / f"work-{name}"
    base.mkdir(parents=True, exist_ok=True)

    @settings(max_examples=cases, deadline=None, database=None, derandomize=seed is None,
              phases=[Phase.generate], suppress_health_check=list(HealthCheck))
    @given(st.data())
    def case(data):
        work = Path(tempfile.mkdtemp(dir=base))
        try:
            with np.errstate(all="ignore"):  # the mutations themselves (e.g. 1e30 into a float16 array)
                read = fn(templates, data, work)
            outcome, crash, secs, cpu = _read_once(read)
            if secs > SLOW_S:
                _clear_outputs(work)
                kept = ""
                if keep is not None:
                    kept = str(keep / f"{name}-{res.cases:06d}")
                    shutil.copytree(work, kept, dirs_exist_ok=True)
                again = _read_once(read)[2]
                res.slow += again > SLOW_S
                res.stalls += again <= SLOW_S
                res.slowest.append((round(secs, 2), round(cpu, 2), round(again, 2), kept))
            res.max_read_s = max(res.max_read_s, secs)
        finally:
            shutil.rmtree(work, ignore_errors=True)
        # hypothesis's own control flow (a draw past the end of its buffer) skips the lines below
        if outcome == "crash":
            res.crashes.append(crash)
        else:
            setattr(res, outcome, getattr(res, outcome) + 1)
        res.cases += 1

    t0 = time.perf_counter()
    if seed is not None:
        case = settings(case._hypothesis_internal_use_settings)(case)  # noqa: SLF001
        from hypothesis import seed as hseed

        case = hseed(seed)(case)
    case()
    res.seconds = time.perf_counter() - t0
    return res


# --------------------------------------------------------------------------------------------
# kill tests


@dataclass
class KillResult:
    command: str
    kills: int = 0  # SIGKILLs that landed while the command ran
    kills_while_writing: int = 0  # ... of which with the output's .partial (or stage cache) already there
    finished_before_kill: int = 0  # runs that ended before their kill moment (retried, not counted)
    complete_after_kill: int = 0  # an output at the name after a kill (must equal the clean run's)
    complete_but_different: int = 0
    rerun_failures: int = 0
    clean_s: float = 0.0  # the clean run's seconds
    shortest_run_s: float = 0.0  # the shortest run seen (the kill moments are drawn within it)
    notes: list[str] = field(default_factory=list)


def _btfscan(*args: str) -> list[str]:
    return [sys.executable, "-m", "btfscan", *args, "--quiet"]


def same_output(a: Path, b: Path) -> bool:
    """True when two outputs hold the same data (image sets: arrays; folders/files: bytes)."""
    if a.suffix == ".zarr":
        from btfscan.io import open_imageset

        x, y = open_imageset(a), open_imageset(b)
        return (x.shape == y.shape and np.array_equal(x.directions, y.directions)
                and np.array_equal(np.asarray(x.images[...]), np.asarray(y.images[...]), equal_nan=True))
    if a.is_dir():
        fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
        fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
        # metadata files record provenance (the output's path, times); the data files must be equal
        meta = (".json", ".toml", ".html", ".md", ".txt")
        return fa == fb and all(
            p.suffix in meta or (a / p).read_bytes() == (b / p).read_bytes() for p in fa)
    return a.read_bytes() == b.read_bytes()


def _looks_complete(out: Path) -> bool:
    """Would a user take what stands at ``out`` for a finished output?"""
    if not out.exists():
        return False
    if out.suffix == ".zarr":
        from btfscan.io import open_imageset

        try:
            open_imageset(out)
            return True
        except BtfscanError:
            return False
    return True


def tiny_slices(path: Path, *, size: int = 8, step_deg: float = 15.0, seed: int = 0) -> Path:
    """A slice set on the rig's 8 slices every ``step_deg`` of φv, random positive images (fast to build)."""
    from btfscan.geometry import rig_slices
    from btfscan.io import write_imageset

    specs = rig_slices()
    pv = np.arange(0.0, 360.0, step_deg)
    dirs = np.concatenate([s.directions(pv) for s in specs])
    rng = np.random.default_rng(seed)
    return write_imageset(path, rng.uniform(0.05, 1.0, (len(dirs), size, size, 3)).astype(np.float32), dirs,
                          kind="slices", sampling="slices", slice_index=np.repeat(np.arange(8), len(pv)),
                          slices=specs)


def kill_setups(root: Path) -> dict[str, tuple[list[str], Path, float]]:
    """Per command: (argv, output, typical seconds) of a tiny run; inputs are built once in ``root``."""
    from btfscan.io import export_utia
    from btfscan.materials import write_reference

    root.mkdir(parents=True, exist_ok=True)
    slices = root / "slices.zarr"
    if not slices.exists():
        tiny_slices(slices, size=16)
    ref = root / "ref.zarr"
    if not ref.exists():
        write_reference("fabric38", ref, size=4, progress=False)
    utia = root / "utia"
    if not utia.exists():
        export_utia(ref, utia, format="png", progress=False)
    sim = ["simulate", "fabric38", "--seconds-per-slice", "2", "--fps", "10", "--resolution", "320x180",
           "--truth-size", "4", "--workers", "1"]
    # a capture that processing handles (every frame-selection rule applies), processed by the kills of process
    sim_for_process = ["simulate", "fabric38", "--seconds-per-slice", "4", "--fps", "15", "--resolution",
                       "480x270", "--truth-size", "0", "--workers", "1"]
    return {
        "reconstruct": (["reconstruct", str(slices), "--method", "additive"], root / "out-rec.zarr", 0.0),
        "export": (["export", str(ref), "--format", "utia-png"], root / "out-export", 0.0),
        "import": (["import", str(utia)], root / "out-import.zarr", 0.0),
        "simulate": (sim, root / "out-cap", 0.0),
        "simulate-for-process": (sim_for_process, root / "cap-for-process", 0.0),
        "process": (["process", str(root / "cap-for-process")], root / "out-proc.zarr", 0.0),
    }


def _remove(p: Path) -> None:
    if p.is_dir():
        shutil.rmtree(p)
    elif p.exists():
        p.unlink()


def run_kills(kills: int, *, root: Path, commands: list[str] | None = None, seed: int = 0,
              log=print) -> list[KillResult]:
    """SIGKILL each command at random moments ``kills`` times; check the output name and a rerun.

    The kill moment is drawn uniformly within the shortest run seen so far (the clean run's time at
    first; a run that ends before its kill moment shortens it and is retried), so every counted kill
    lands while the command runs. ``process`` starts half of its killed runs without a stage cache
    and half from the one the previous run left (its rerun resumes from it)."""
    rng = np.random.default_rng(seed)
    setups = kill_setups(root)
    commands = commands or [c for c in setups if c != "simulate-for-process"]
    if "process" in commands and not (root / "cap-for-process").exists():
        argv, cap, _ = setups["simulate-for-process"]
        subprocess.run(_btfscan(*argv, "--out", str(cap)), check=True, stdout=subprocess.DEVNULL)
    results = []
    for cmd in commands:
        argv, out, _ = setups[cmd]
        clean = out.with_name(out.stem + "-clean" + out.suffix)
        partial = Path(str(out) + ".partial")
        work = Path(str(out) + ".work")  # process's stage cache
        t0 = time.perf_counter()
        if not clean.exists():
            subprocess.run(_btfscan(*argv, "--out", str(clean)), check=True, stdout=subprocess.DEVNULL)
        r = KillResult(cmd, clean_s=round(time.perf_counter() - t0, 2))
        shortest = {True: r.clean_s, False: r.clean_s}  # per "starts without a stage cache"
        k = -1
        while r.kills < kills and k < 6 * kills:
            k += 1
            _remove(out)
            _remove(partial)
            fresh = cmd != "process" or bool(rng.integers(2)) or not work.exists()
            if cmd == "process" and fresh:
                _remove(work)
            # half the kills at a moment of the whole run, half while the output is being written
            writing_mode = bool(k % 2)
            t_start = time.perf_counter()
            proc = subprocess.Popen(_btfscan(*argv, "--out", str(out)), stdout=subprocess.DEVNULL,
                                    stderr=subprocess.DEVNULL, start_new_session=True)
            marker = work if cmd == "process" else partial
            delay = float(rng.uniform(0.02, 0.95) * shortest[fresh])
            if writing_mode:  # wait for the .partial (process: its stage cache), then kill within the rest
                while not marker.exists() and proc.poll() is None:
                    time.sleep(0.005)
                t_mark = time.perf_counter() - t_start
                delay = t_mark + float(rng.uniform(0.0, 0.95) * max(shortest[fresh] - t_mark, 0.0))
            try:
                proc.wait(timeout=max(delay - (time.perf_counter() - t_start), 0.0))
                ran = time.perf_counter() - t_start
                shortest[fresh] = min(shortest[fresh], ran)
                r.finished_before_kill += 1
                if proc.returncode != 0 or not same_output(out, clean):
                    r.rerun_failures += 1
                    r.notes.append(f"run {k} (not killed, {ran:.2f}s): exit {proc.returncode} or differs from clean")
                continue
            except subprocess.TimeoutExpired:
                writing = marker.exists()
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
                r.kills += 1
                r.kills_while_writing += writing
            if _looks_complete(out):
                r.complete_after_kill += 1
                try:
                    same = same_output(out, clean)
                except BtfscanError:
                    same = False
                if not same:
                    r.complete_but_different += 1
                    r.notes.append(f"kill {k} at {delay:.2f}s: {out.name} looks complete but differs")
            force = ["--force"] if out.exists() else []
            rerun = subprocess.run(_btfscan(*argv, "--out", str(out), *force), capture_output=True, text=True)
            if rerun.returncode != 0 or not same_output(out, clean):
                r.rerun_failures += 1
                r.notes.append(f"rerun after kill {k} at {delay:.2f}s: exit {rerun.returncode} "
                               f"{rerun.stderr.strip()[-200:]}")
        r.shortest_run_s = round(min(shortest.values()), 2)
        results.append(r)
        log(f"kill {cmd:12s} kills {r.kills:3d} (while writing {r.kills_while_writing:3d})  "
            f"finished-first {r.finished_before_kill:3d} (retried)  complete-after-kill {r.complete_after_kill:3d}  "
            f"complete-but-different {r.complete_but_different:3d}  rerun-failures {r.rerun_failures:3d}  "
            f"(clean {r.clean_s:.1f} s, shortest {r.shortest_run_s:.1f} s)")
        for n in r.notes[:5]:
            log(f"    {n}")
    return results


# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.fuzz", description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=100_000, help="fuzz cases in all, shared by the targets")
    ap.add_argument("--kills", type=int, default=10, help="kills per command (0: no kill tests)")
    ap.add_argument("--targets", nargs="*", default=None, choices=sorted(TARGETS))
    ap.add_argument("--kill-commands", nargs="*", default=None,
                    choices=("reconstruct", "export", "import", "simulate", "process"))
    ap.add_argument("--seed", type=int, default=None, help="hypothesis seed (default: derandomized)")
    ap.add_argument("--json", default=None, help="write the counts here")
    ap.add_argument("--keep", default=None, help="keep the input of every case over 5 s in this folder")
    a = ap.parse_args(argv)
    names = a.targets if a.targets is not None else list(TARGETS)
    total_w = sum(WEIGHTS[n] for n in names) or 1.0
    failed = 0
    report: dict = {"fuzz": [], "kills": []}
    with tempfile.TemporaryDirectory(prefix="btfscan-fuzz-") as tmp:
        T = Templates(Path(tmp))
        for n in names:
            k = max(1, math.ceil(a.cases * WEIGHTS[n] / total_w))
            keep = Path(a.keep) if a.keep else None
            if keep is not None:
                keep.mkdir(parents=True, exist_ok=True)
            r = run_target(n, k, templates=T, seed=a.seed, keep=keep)
            uniq = sorted(set(r.crashes))
            print(f"fuzz {n:20s} cases {r.cases:7d}  rejected {r.rejected:7d}  accepted {r.accepted:6d}  "
                  f"crashes {len(r.crashes):5d}  slow {r.slow:3d}  stalls {r.stalls:3d}  "
                  f"(slowest read {r.max_read_s:.2f} s; {r.seconds:.0f} s)", flush=True)
            for c in uniq[:8]:
                print(f"    {c}")
            for first, cpu, again, kept in r.slowest[:8]:
                print(f"    over {SLOW_S:.0f} s: {first:.2f} s ({cpu:.2f} CPU-s), rerun {again:.2f} s {kept}")
            failed += len(r.crashes) + r.slow
            report["fuzz"].append({"target": n, "cases": r.cases, "rejected": r.rejected, "accepted": r.accepted,
                                   "crashes": len(r.crashes), "slow": r.slow, "stalls": r.stalls,
                                   "slowest": r.slowest[:20], "max_read_s": round(r.max_read_s, 3),
                                   "seconds": round(r.seconds, 1), "crash_kinds": uniq[:20]})
        total = sum(x["cases"] for x in report["fuzz"])
        print(f"fuzz total cases {total}, crashes {sum(x['crashes'] for x in report['fuzz'])}, "
              f"slow {sum(x['slow'] for x in report['fuzz'])} (over {SLOW_S:.0f} s twice on the same input), "
              f"stalls {sum(x['stalls'] for x in report['fuzz'])} (over {SLOW_S:.0f} s once, not on the rerun)",
              flush=True)
        if a.kills > 0:
            res = run_kills(a.kills, root=Path(tmp) / "kills", commands=a.kill_commands,
                            log=lambda s: print(s, flush=True))
            for r in res:
                failed += r.complete_but_different + r.rerun_failures
                report["kills"].append({k: v for k, v in r.__dict__.items()})
            print(f"kill total kills {sum(r.kills for r in res)} (while writing "
                  f"{sum(r.kills_while_writing for r in res)}; {sum(r.finished_before_kill for r in res)} runs "
                  f"finished before their kill, retried), complete-after-kill {sum(r.complete_after_kill for r in res)}, "
                  f"complete-but-different {sum(r.complete_but_different for r in res)}, "
                  f"rerun failures {sum(r.rerun_failures for r in res)}")
    if a.json:
        Path(a.json).write_text(json.dumps(report, indent=1))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
