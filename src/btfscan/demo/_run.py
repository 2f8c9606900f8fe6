"""The demo's pipeline: simulate, process, reconstruct, tile, render and evaluate one material.

Two paths to the material's BTF are compared with its dense reference, as in the
paper's Fig. 6 (paper §V): the "sparse reference" path (the rig's 240 slice
directions sampled from the material itself) and the full path (eight simulated
videos, processed). Stage times are kept next to the paper's (paper §IV-C,
"Timings").
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from btfscan import BtfscanError

#: The paper's processing times on an i7-3610QM laptop (paper §IV-C, "Timings"), seconds.
PAPER_TIMES_S = {
    "decode": 60.0,
    "sharp frames": 15 * 60.0,
    "registration": 15 * 60.0,
    "tiling": 5 * 60.0,
}
#: The paper's reconstruction time per texel (s; paper §IV-C).
PAPER_RECONSTRUCTION_S_PER_TEXEL = 0.2
#: The marker file of a demo output folder (what ``--force`` may replace).
MARKER = "demo.json"
REPORT = "report.html"


@dataclass
class DemoSettings:
    """What the demo runs (``btfscan demo --help``; see ``README.md``, "A worked example").

    ``size`` is the texel patch of the dense reference and of the sparse path (the
    capture's crop is the processing's, 300×300 at the rig's 340 DPI);
    ``gantry`` and ``process`` override the simulator's and processing's
    settings (``seconds_per_slice`` and ``seed`` are set from this object);
    ``capture`` names a capture folder the simulator wrote before (its
    ``truth/`` is needed), which the demo then processes instead of simulating;
    ``processed`` (with ``capture``) names that capture's slice set and the report
    ``btfscan process --report`` wrote for it, which the demo then uses as they are.
    """

    material: str = "fabric38"
    seconds_per_slice: float = 30.0
    size: int = 48
    truth_size: int = 48
    render_size: int = 320
    methods: tuple[str, ...] = ("additive", "model")
    scene: str = "sphere-point"
    seed: int = 0
    gantry: Any = None  # btfscan.simulate.GantrySettings
    process: Any = None  # btfscan.process.ProcessSettings
    capture: str | None = None  # an existing simulated capture folder (with truth/) instead of simulating
    processed: tuple[str, str] | None = None  # (slice set, processing report) of ``capture``, already made


@dataclass
class StageClock:
    """Times the demo's stages and reports them on stderr (silent when ``quiet``)."""

    quiet: bool = False
    times: dict[str, float] = field(default_factory=dict)
    prefix: str = ""

    def say(self, msg: str) -> None:
        if not self.quiet:
            print(msg, file=sys.stderr, flush=True)

    def run(self, name: str, msg: str, fn: Callable[[], Any]) -> Any:
        self.say(f"== {self.prefix}{msg}")
        t0 = time.perf_counter()
        out = fn()
        dt = time.perf_counter() - t0
        self.times[name] = self.times.get(name, 0.0) + dt
        self.say(f"   {dt:.1f} s")
        return out


def _features_of(path: Path) -> Any:
    from btfscan.io import open_imageset
    from btfscan.tile import feature_stack

    return feature_stack(open_imageset(path).images, components=0)


def run_material(out: Path, settings: DemoSettings, *, quiet: bool = False, prefix: str = "") -> dict[str, Any]:
    """Run every stage for one material into the folder ``out``; returns the results (JSON-able but images).

    The result holds the stage times, the processing accuracy, the renderings and
    their metrics, the BTF metrics of each tile against the reference tile and
    the paths of every store (see :func:`btfscan.demo.write_report`).
    """
    from btfscan.evaluate import evaluate, rendering_metrics
    from btfscan.io import open_imageset
    from btfscan.materials import write_reference
    from btfscan.process import ProcessSettings, process_capture
    from btfscan.reconstruct import reconstruct
    from btfscan.render import load_scene, render
    from btfscan.simulate import GantrySettings, simulate, sparse_slices
    from btfscan.studies import ACCURACY_TARGETS, process_accuracy
    from btfscan.tile import match_origin, tile_btf

    s = settings
    progress = not quiet
    clock = StageClock(quiet=quiet, prefix=prefix)
    out.mkdir(parents=True, exist_ok=True)
    mat = s.material
    gantry = dataclasses.replace(s.gantry or GantrySettings(truth_size=s.truth_size),
                                 seconds_per_slice=float(s.seconds_per_slice), seed=int(s.seed))
    if s.capture is None:
        capture = out / "capture"
        clock.run("simulate", f"virtual gantry: eight {s.seconds_per_slice:g}-s videos of {mat} -> {capture}",
                  lambda: simulate(mat, capture, settings=gantry, progress=progress))
    else:
        capture = Path(s.capture)
        clock.say(f"== {prefix}the capture {capture} (simulated before)")
    if s.processed is not None:
        if s.capture is None:
            raise BtfscanError("demo settings: 'processed' needs the 'capture' it was made from")
        captured, report_dir = Path(s.processed[0]), Path(s.processed[1])
        clock.say(f"== {prefix}the slice set {captured} (processed before)")
    else:
        captured = out / "captured-slices.zarr"
        report_dir = out / "process-report"
        clock.run("process", f"processing the videos -> {captured} (report {report_dir})",
                  lambda: process_capture(capture, captured, report=report_dir,
                                          settings=s.process or ProcessSettings(), progress=progress))
    accuracy = clock.run("accuracy", "accuracy against the simulator's truth",
                         lambda: process_accuracy(capture, captured))

    ref = out / "reference.zarr"
    clock.run("reference", f"dense reference BTF of {mat} ({s.size}×{s.size} texels, 6561 images) -> {ref}",
              lambda: write_reference(mat, ref, size=s.size, seed=s.seed, progress=progress))
    sparse = out / "sparse-slices.zarr"
    clock.run("sparse", f"the rig's 240 slice directions sampled from {mat} -> {sparse}",
              lambda: sparse_slices(mat, sparse, size=s.size, seed=s.seed, progress=progress))

    # tiles: the reference's own; the sparse slices cut at the same texels (same grid); the captured
    # slices cut where their mean image matches the sparse slices' tile (paper §V: similar tiles)
    tiles: dict[str, Path] = {}

    def _tiles() -> None:
        tiles["reference"] = tile_btf(ref, out / "reference-tile.zarr", progress=progress)
        info = open_imageset(tiles["reference"]).attrs["tile"]
        size, origin, band = tuple(info["size"]), tuple(info["origin"]), int(info["seam_band"])
        tiles["sparse"] = tile_btf(sparse, out / "sparse-tile.zarr", size=size, origin=origin, progress=progress)
        t0 = time.perf_counter()
        template = _features_of(sparse)[:, origin[0]:origin[0] + size[0], origin[1]:origin[1] + size[1]]
        where = match_origin(_features_of(captured), template, margin=(band + 1, band + 1))
        tiles["captured"] = tile_btf(captured, out / "captured-tile.zarr", size=size, origin=where, progress=progress)
        clock.times["tiling (capture)"] = time.perf_counter() - t0

    clock.run("tile", "seamless tiles: reference, sparse slices, captured slices (one cut for all images)", _tiles)

    btfs: dict[str, Path] = {"reference": tiles["reference"]}
    rec_time = {"texels": 0, "s": 0.0}
    for m in s.methods:
        for path_name in ("sparse", "captured"):
            dst = out / f"{path_name}-{m}.zarr"
            t0 = time.perf_counter()
            clock.run(f"reconstruct ({m})", f"reconstruction '{m}' of the {path_name} tile -> {dst}",
                      lambda src=tiles[path_name], dst=dst, m=m: reconstruct(src, dst, method=m, progress=progress))
            if path_name == "captured":
                ts = open_imageset(dst).shape
                rec_time["texels"] += ts[1] * ts[2]
                rec_time["s"] += time.perf_counter() - t0
            btfs[f"{path_name}-{m}"] = dst

    scene = dataclasses.replace(load_scene(s.scene), width=int(s.render_size), height=int(s.render_size))
    renders: dict[str, np.ndarray] = {}

    def _render() -> None:
        for name, path in btfs.items():
            renders[name] = render(path, scene)

    clock.run("render", f"renderings ({s.scene}, {s.render_size}² px) of {len(btfs)} BTF tiles", _render)

    metrics: dict[str, dict[str, float]] = {}
    btf_metrics: dict[str, dict[str, float]] = {}

    def _evaluate() -> None:
        for name, path in btfs.items():
            if name == "reference":
                continue
            metrics[name] = rendering_metrics(renders["reference"], renders[name])
            e = evaluate(btfs["reference"], path, progress=False)
            btf_metrics[name] = {k: float(e[k]) for k in ("psnr_db", "psnr_linear_db", "ssim") if k in e}

    clock.run("evaluate", "PSNR / SSIM / FLIP of the renderings, PSNR / SSIM of the BTFs", _evaluate)

    tile_info = {k: open_imageset(v).attrs["tile"] for k, v in tiles.items()}
    st = open_imageset(captured).provenance.get("stage_times_s", {})
    return {
        "material": mat,
        "settings": {k: v for k, v in dataclasses.asdict(s).items() if k not in ("gantry", "process")},
        "frames_per_slice": int(accuracy.get("frames_per_slice", round(gantry.seconds_per_slice * gantry.fps))),
        "stage_times_s": dict(clock.times),
        "process_stage_times_s": {k: float(v) for k, v in st.items()},
        "reconstruction_s_per_texel": rec_time["s"] / max(rec_time["texels"], 1),
        "accuracy": accuracy,
        "accuracy_targets": dict(ACCURACY_TARGETS),
        "tiles": tile_info,
        "rendering_metrics": metrics,
        "btf_metrics": btf_metrics,
        "renders": renders,
        "paths": {"capture": str(capture), "captured": str(captured), "report": str(report_dir),
                  "reference": str(ref), "sparse": str(sparse), **{k: str(v) for k, v in btfs.items()}},
    }


def _check_out(out: Path, force: bool) -> None:
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return
    if not force:
        raise BtfscanError(f"{out}: exists (use --force to replace it)")
    if not (out / MARKER).is_file():
        raise BtfscanError(f"{out}: exists and was not written by btfscan demo (no {MARKER}); "
                           "refusing to replace it, choose another output folder")


def run_demo(
    out: str | os.PathLike,
    *,
    materials: Sequence[str] = ("fabric38",),
    settings: DemoSettings | None = None,
    quiet: bool = False,
    overwrite: bool = False,
) -> Path:
    """Run the demo for ``materials`` into the folder ``out`` and write ``out/report.html``; returns its path.

    Each material gets a sub-folder with every store it made (capture folder,
    slice sets, tiles, reconstructions, the processing report); the report
    holds the paper's figures for each (:func:`btfscan.demo.write_report`) and,
    for several materials, the summary table. The folder is written as
    ``<out>.partial`` and renamed at the end; an existing ``out`` is replaced
    only with ``overwrite`` and only when the demo wrote it
    (``docs/conventions.md``, "Outputs").
    """
    from btfscan.demo._report import write_report

    final = Path(out)
    _check_out(final, overwrite)
    part = Path(str(final) + ".partial")
    if part.exists():
        shutil.rmtree(part)
    part.mkdir(parents=True)
    base = settings or DemoSettings()
    t0 = time.perf_counter()
    results = []
    for k, mat in enumerate(materials):
        s = dataclasses.replace(base, material=mat)
        prefix = f"[{k + 1}/{len(materials)} {mat}] " if len(materials) > 1 else ""
        results.append(run_material(part / mat, s, quiet=quiet, prefix=prefix))
    total = time.perf_counter() - t0
    write_report(part / REPORT, results, total_s=total, root=part)
    summary = [{k: v for k, v in r.items() if k != "renders"} for r in results]
    (part / MARKER).write_text(json.dumps({"total_s": total, "materials": summary}, indent=1, default=str))
    # paths inside the results name the .partial folder; the JSON is rewritten with the final names
    text = (part / MARKER).read_text().replace(str(part), str(final))
    (part / MARKER).write_text(text)
    if final.exists():
        old = Path(str(final) + ".replaced")
        if old.exists():
            shutil.rmtree(old)
        os.replace(final, old)
        shutil.rmtree(old)
    os.replace(part, final)
    if not quiet:
        print(f"demo finished in {total:.0f} s", file=sys.stderr)
    return final / REPORT
