"""``btfscan process CAPTURE_DIR --out slices.zarr [--report DIR]``."""

from __future__ import annotations

import argparse
import sys

from btfscan.cli import add_output_options, print_output
from btfscan.process._settings import WARP_INTERPOLATION, ProcessSettings


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "process",
        help="capture folder (8 videos + calibration + targets) -> registered, calibrated slice set",
        description="Process a capture folder (docs/capture-format.md) into a slice set (paper §IV-C; docs/processing.md). "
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
    add_output_options(p, what="slice set or report folder")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from btfscan.process._pipeline import process_capture

    s = ProcessSettings(fit_plane=not args.no_plane_fit, resample=not args.no_resample,
                        colour=not args.no_colour, window=args.window, black_degree=args.black_degree,
                        dtype=args.dtype, warp_interpolation=args.warp,
                        grid_average_deg=args.grid_average, flatten=not args.no_flatten,
                        flatten_degree=args.flatten_degree)
    path = process_capture(args.capture, args.out, report=args.report, settings=s,
                            progress=not args.quiet, workers=args.workers, overwrite=args.force)
    from btfscan.io import open_imageset

    for w in open_imageset(path).provenance.get("warnings", []):  # printed even with --quiet
        print(f"warning: {w}", file=sys.stderr)
    print_output(path)
    return 0
