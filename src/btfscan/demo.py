"""`make demo`: the end-to-end job on built-in data.

1. the sparse-reference path of the paper (its Fig. 6, middle column): a
   reference material's dense BTF, its 240 slice samples, the 81×81
   reconstruction, and PSNR/SSIM against the reference;
2. the full path:
   simulated videos → processed slice set → reconstruction → evaluation.

Run ``python -m btfscan.demo --help`` for options.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _step(msg: str) -> float:
    print(f"\n== {msg}", flush=True)
    return time.perf_counter()


def _done(t0: float) -> None:
    print(f"   done in {time.perf_counter() - t0:.1f} s", flush=True)


def run_sparse_path(out: Path, material: str, size: int, method: str) -> dict:
    from btfscan.evaluate import evaluate, save_comparison_png
    from btfscan.materials import write_reference
    from btfscan.reconstruct import reconstruct
    from btfscan.simulate import sparse_slices

    ref, slices, btf = out / f"{material}-ref.zarr", out / f"{material}-slices.zarr", out / f"{material}-{method}.zarr"
    t = _step(f"dense reference BTF of '{material}' ({size}×{size} texels, 6561 images) -> {ref}")
    write_reference(material, ref, size=size)
    _done(t)
    t = _step(f"the rig's 240 slice samples (8 slices × 30 frames) -> {slices}")
    sparse_slices(material, slices, size=size)
    _done(t)
    t = _step(f"reconstruction ('{method}') to all 81×81 directions -> {btf}")
    reconstruct(slices, btf, method=method)
    _done(t)
    t = _step("evaluation against the reference")
    result = evaluate(ref, btf)
    (out / f"{material}-{method}-evaluation.json").write_text(json.dumps(result, indent=2, default=float))
    png = out / f"{material}-{method}-comparison.png"
    save_comparison_png(ref, btf, png)
    print(f"   PSNR {result['psnr_db']:.2f} dB, SSIM {result['ssim']:.3f}; picture: {png}")
    _done(t)
    return result


def run_capture_path(out: Path, material: str, seconds: float) -> dict:
    from btfscan.cli import main as cli

    capture, slices = out / f"{material}-capture", out / f"{material}-captured-slices.zarr"
    t = _step(f"virtual gantry: eight {seconds:g}-s videos of '{material}' -> {capture}")
    if cli(["simulate", material, "--out", str(capture), "--seconds-per-slice", str(seconds),
            "--truth-size", "64"]) != 0:
        raise SystemExit("simulate failed")
    _done(t)
    t = _step(f"processing the capture -> {slices} (report in {out / 'process-report'})")
    if cli(["process", str(capture), "--out", str(slices), "--report", str(out / "process-report")]) != 0:
        raise SystemExit("process failed")
    _done(t)
    t = _step("accuracy against the simulator's truth, and the paper's comparison: the BTF reconstructed "
              "from the processed videos vs from the sparse reference, both against the dense reference")
    if cli(["process-accuracy", str(capture), "--slices", str(slices), "--end-to-end", str(out / "end-to-end")]) != 0:
        raise SystemExit("process-accuracy failed")
    _done(t)
    return {"capture": str(capture), "slices": str(slices)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=Path("demo-output"))
    ap.add_argument("--material", default="fabric38")
    ap.add_argument("--size", type=int, default=64, help="texels per side of the sparse-path patch")
    ap.add_argument("--method", default="additive")
    ap.add_argument("--seconds-per-slice", type=float, default=6.0, help="video length of the capture path")
    ap.add_argument("--skip-capture", action="store_true", help="run only the sparse-reference path")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    run_sparse_path(args.out, args.material, args.size, args.method)
    if not args.skip_capture:
        run_capture_path(args.out, args.material, args.seconds_per_slice)
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s; outputs in {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
