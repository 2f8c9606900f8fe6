"""``btfscan simulate``: the virtual gantry. Registered by ``btfscan.simulate._cli``."""

from __future__ import annotations

import argparse
import re

from btfscan._errors import UsageError
from btfscan.cli import add_output_options, print_output
from btfscan.geometry import DEFAULT_ARM_OFFSET_DEG


def _resolution(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 1280x720, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def _simulate(args: argparse.Namespace) -> int:
    from btfscan.simulate._gantry import GantrySettings, simulate

    if args.truth_size is not None and args.truth_size < 0:
        raise UsageError(f"--truth-size must be >= 0, got {args.truth_size}")
    kw = dict(seconds_per_slice=args.seconds_per_slice, fps=args.fps, resolution=args.resolution,
              arm_offset_deg=args.arm_offset, seed=args.seed, write_truth=not args.no_truth,
              workers=args.workers)
    if args.truth_size is not None:
        kw["truth_size"] = args.truth_size
    if args.shade_step is not None:
        if args.shade_step < 0:
            raise UsageError(f"--shade-step must be >= 0 degrees, got {args.shade_step}")
        kw["shade_step_deg"] = args.shade_step
    if args.supersample is not None:
        if args.supersample < 1:
            raise UsageError(f"--supersample must be >= 1, got {args.supersample}")
        kw["render_supersample"] = args.supersample
    path = simulate(args.material, args.out, settings=GantrySettings(**kw), progress=not args.quiet,
                    overwrite=args.force)
    print_output(path)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="record the eight slice videos of a material on the virtual gantry (a capture folder)",
        description="Simulate the portable gantry (paper §IV-A): eight M-JPEG videos, a calibration recording, "
        "rig.toml, targets/ and (unless --no-truth) truth/. Format: docs/capture-format.md.",
    )
    p.add_argument("material", help="material name (see `btfscan materials`)")
    p.add_argument("--out", required=True, help="capture folder to create")
    p.add_argument("--seconds-per-slice", type=float, default=30.0, help="video length of one slice (default 30)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    p.add_argument("--resolution", type=_resolution, default=(1280, 720), help="WIDTHxHEIGHT (default 1280x720)")
    p.add_argument("--arm-offset", type=float, default=DEFAULT_ARM_OFFSET_DEG, help="arm offset α in degrees")
    p.add_argument("--seed", type=int, default=0, help="seed of the material and of every random rig error")
    p.add_argument("--no-truth", action="store_true", help="do not write truth/")
    p.add_argument("--truth-size", type=int, default=None,
                   help="texels of the reference BTF over the crop (default 300; 0: none; small for tests)")
    p.add_argument("--shade-step", type=float, default=None, metavar="DEG",
                   help="shade the material exactly at key frames at most DEG degrees of rotation apart, "
                   "blend between (default 6; 0: every frame)")
    p.add_argument("--supersample", type=int, default=None, metavar="N",
                   help="average N×N point samples of the material per texel, as a sensor integrates over "
                   "its pixel (default 1; 2 removes most aliasing of sub-pixel texture such as fabric38's "
                   "fibres, at ~4.6x the shading time of each key frame)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    add_output_options(p, what="capture folder (one with rig.toml)")
    p.set_defaults(func=_simulate)
