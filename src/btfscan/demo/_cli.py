"""``btfscan demo``: the end-to-end run with the paper's figures in ``report.html``."""

from __future__ import annotations

import argparse


def _demo(args: argparse.Namespace) -> int:
    from btfscan import UsageError
    from btfscan.demo import DemoSettings, run_demo
    from btfscan.materials import REFERENCE_MATERIALS, list_materials

    if not args.seconds_per_slice > 0:
        raise UsageError(f"--seconds-per-slice must be > 0, got {args.seconds_per_slice}")
    if args.size < 24:
        raise UsageError(f"--size must be at least 24 texels (a tile and its seam band), got {args.size}")
    known = [n for n, _ in list_materials()]
    if args.material not in known:
        raise UsageError(f"--material: unknown material {args.material!r}; known: {', '.join(known)}")
    materials = tuple(REFERENCE_MATERIALS) if args.all else (args.material,)
    settings = DemoSettings(material=materials[0], seconds_per_slice=args.seconds_per_slice, size=args.size,
                            truth_size=args.truth_size, render_size=args.render_size, seed=args.seed)
    report = run_demo(args.out, materials=materials, settings=settings, quiet=args.quiet, overwrite=args.force)
    print(report)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="the whole pipeline on a built-in material, with the paper's figures in report.html",
        description="Simulate a full-length capture of a material, process it, reconstruct, tile, render "
        "and evaluate against the truth; write OUT/report.html (self-contained) with the paper's Fig. 6 "
        "(renderings of the reference, the sparse reference and the capture, with PSNR / SSIM / FLIP, for "
        "additive and model), the mean ABRDF (Fig. 1-b), the captured images (Fig. 5), the processing "
        "report's key pictures, the accuracy against the simulator's truth and the time of every stage "
        "next to the paper's.",
    )
    p.add_argument("--out", default="demo-output", help="output folder (default demo-output)")
    p.add_argument("--material", default="fabric38", help="material (default fabric38; see `btfscan materials`)")
    p.add_argument("--all", action="store_true", help="run the seven reference materials and add a summary table")
    p.add_argument("--seconds-per-slice", type=float, default=30.0,
                   help="video length of each slice (default 30: a full-length capture)")
    p.add_argument("--size", type=int, default=48, help="texels per side of the reference patch (default 48)")
    p.add_argument("--truth-size", type=int, default=48,
                   help="texels per side of the simulator's truth reference (default 48)")
    p.add_argument("--render-size", type=int, default=320, help="rendering size in pixels (default 320)")
    p.add_argument("--seed", type=int, default=0, help="material and rig seed (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or messages")
    p.add_argument("--force", action="store_true", help="replace an existing demo output folder")
    p.set_defaults(func=_demo)
