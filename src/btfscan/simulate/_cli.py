"""``btfscan sparse`` (and, via the simulator's module, ``btfscan simulate``)."""

from __future__ import annotations

import argparse

from btfscan.cli import add_output_options, print_output
from btfscan.geometry import DEFAULT_ARM_OFFSET_DEG, DEFAULT_PITCH_MM, MEASURED_ELEVATIONS_DEG
from btfscan.simulate._gantry_cli import register as register_gantry


def _sparse(args: argparse.Namespace) -> int:
    from btfscan.simulate._sparse import sparse_slices

    path = sparse_slices(
        args.source,
        args.out,
        size=args.size,
        arm_offset=args.arm_offset,
        elevations=(args.elevations[0], args.elevations[1]),
        pitch_mm=args.pitch_mm,
        seed=args.seed,
        progress=not args.quiet,
        dtype=args.dtype,
        overwrite=args.force,
    )
    print_output(path)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sparse",
        help="sample the rig's eight slices (240 images) from a material or a dense BTF",
        description="Write a slice set (kind 'slices') of the rig's 8 slices × 30 azimuths (paper §IV-B, §IV-C), "
        "sampled exactly from a material or interpolated (barycentric over directions) from a dense BTF store.",
    )
    p.add_argument("source", help="material name (see `btfscan materials`) or a dense BTF store (.zarr, utia81)")
    p.add_argument("--out", required=True, help="output slice set (.zarr)")
    p.add_argument("--size", type=int, default=None, help="texel patch side (material: default 64; BTF: centre crop)")
    p.add_argument("--arm-offset", type=float, default=DEFAULT_ARM_OFFSET_DEG, help="arm offset α in degrees")
    p.add_argument("--elevations", type=float, nargs=2, default=MEASURED_ELEVATIONS_DEG, metavar=("LOW", "HIGH"),
                   help="the two light/camera elevations in degrees (default %g %g)" % MEASURED_ELEVATIONS_DEG)
    p.add_argument("--pitch-mm", type=float, default=DEFAULT_PITCH_MM,
                   help="texel pitch in mm (material source; default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="material texture seed")
    p.add_argument("--dtype", choices=("float16", "float32"), default="float32", help="stored image type")
    add_output_options(p, what="slice set")
    p.set_defaults(func=_sparse)
    register_gantry(subparsers)
