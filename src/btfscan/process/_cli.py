"""``btfscan process CAPTURE_DIR --out slices.zarr [--report DIR]`` (issue 4)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

from btfscan.process._pipeline import WARP_INTERPOLATION, ProcessSettings


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "process",
        help="capture folder (8 videos + calibration + targets) -> registered, calibrated slice set",
        description="Process a capture folder (docs/capture-format.md) into a slice set (SPEC §4). "
        "Stage results are cached in OUT.work/, so an interrupted run resumes.",
    )
    p.add_argument("capture", help="capture folder with rig.toml")
    p.add_argument("--out", required=True, help="output slice set (.zarr)")
    p.add_argument("--report", default=None, metavar="DIR", help="write an HTML report into DIR")
    d = ProcessSettings()
    p.add_argument("--no-plane-fit", action="store_true", help="skip the height/tilt fit (sample on the border plane)")
    p.add_argument("--no-resample", action="store_true", help="keep measured azimuths (no uniform grid; the chosen frames, no averaging)")
    p.add_argument("--no-colour", action="store_true", help="skip the colour matrix (identity)")
    p.add_argument("--grid-average", type=float, default=d.grid_average_deg, metavar="DEG",
                   help="each grid image is the mean of the registered frames within ± DEG of its azimuth "
                        "(equal weights, tapered over the outermost frame; default %(default)s°, twice the "
                        "paper's ±4 frames); 0: the paper's sharpest frame alone, resampled")
    p.add_argument("--no-flatten", action="store_true",
                   help="keep each image's large-scale trend across the crop (by default it is removed: texels "
                        "off the centre see the LED and camera from their own directions; not in the paper)")
    p.add_argument("--flatten-degree", type=int, default=d.flatten_degree, choices=(0, 1, 2),
                   help="the trend's log surface: 0 plane, 1 bilinear, 2 quadratic (default)")
    p.add_argument("--window", type=int, default=d.window, help="± frames searched for the sharpest (default: the paper's 4 at 900 frames a turn, scaled to the video length)")
    p.add_argument("--black-degree", type=int, default=d.black_degree, choices=(0, 1, 2),
                   help="black-reference surface: 0 plane, 1 bilinear (default), 2 quadratic")
    p.add_argument("--dtype", default=d.dtype, choices=("float16", "float32"))
    p.add_argument("--warp", default=d.warp_interpolation, choices=tuple(WARP_INTERPOLATION),
                   help="interpolation of the raw frame at the registered texels (default: %(default)s)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="slices processed at once (threads; default: one per core, at most 8)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)

    a = subparsers.add_parser(
        "process-accuracy",
        help="check a processed slice set against a simulated capture's truth (issue 4 targets)",
        description="Compare SLICES (from `btfscan process CAPTURE`) with CAPTURE/truth/: view-direction, "
        "registration, height, exposure and colour errors; optionally write the table into a docs file.",
    )
    a.add_argument("capture", help="simulated capture folder (with truth/)")
    a.add_argument("--slices", required=True, help="the slice set processed from it")
    a.add_argument("--docs", default=None, help="markdown file to (re)write the accuracy table into")
    a.add_argument("--name", default=None, help="row label (default: the capture folder's name)")
    a.add_argument("--end-to-end", default=None, metavar="WORK_DIR",
                   help="also reconstruct process(simulate(M)) and sparse(M) and compare their PSNR against "
                   "truth/reference.zarr (needs a fine reference: simulate --truth-size >= 48)")
    a.add_argument("--budget", action="store_true",
                   help="also split the per-image error at full resolution into rig geometry, camera blur "
                   "and noise/compensation (one grid image per slice; for a slice set processed with --no-flatten; see "
                   "docs/processing.md)")
    a.set_defaults(func=_accuracy)


def _run(args: argparse.Namespace) -> int:
    from btfscan.process._pipeline import process_capture

    s = dataclasses.replace(ProcessSettings(), fit_plane=not args.no_plane_fit, resample=not args.no_resample,
                            colour=not args.no_colour, window=args.window, black_degree=args.black_degree,
                            dtype=args.dtype, warp_interpolation=args.warp,
                            grid_average_deg=args.grid_average, flatten=not args.no_flatten,
                            flatten_degree=args.flatten_degree)
    path = process_capture(args.capture, args.out, report=args.report, settings=s,
                            progress=not args.no_progress, workers=args.workers)
    from btfscan.io import open_imageset

    for w in open_imageset(path).provenance.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    print(path)
    return 0


def _accuracy(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from btfscan.process._accuracy import accuracy, target_summary, write_docs_table

    r = accuracy(args.capture, args.slices)
    if args.end_to_end:
        from btfscan.process._accuracy import end_to_end

        r.update(end_to_end(args.capture, args.slices, args.end_to_end, texels="area"))
        point = end_to_end(args.capture, args.slices, Path(args.end_to_end) / "point", texels="point")
        r.update({f"{k}_point": v for k, v in point.items() if k.startswith("psnr")})
    if args.budget:
        from btfscan.process._accuracy import error_budget

        r["error_budget"] = error_budget(args.capture, args.slices)["rms"]
    print(json.dumps(r, indent=1))
    if args.docs:
        name = args.name or Path(args.capture).name
        write_docs_table(args.docs, name, r, command="btfscan process-accuracy CAPTURE --slices SLICES --docs DOCS")
    summary = target_summary(r)
    if summary:
        print(summary)
    return 0
