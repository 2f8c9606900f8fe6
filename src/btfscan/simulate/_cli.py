"""``btfscan sparse`` (and, via the simulator's module, ``btfscan simulate``)."""

from __future__ import annotations

import argparse

from btfscan.geometry import DEFAULT_ARM_OFFSET_DEG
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
    )
    if not args.quiet:
        print(path)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sparse",
        help="sample the rig's eight slices (240 images) from a material or a dense BTF",
        description="Write a slice set (kind 'slices') of the rig's 8 slices × 30 azimuths (SPEC §4 step 1), "
        "sampled exactly from a material or interpolated (barycentric over directions) from a dense BTF store.",
    )
    p.add_argument("source", help="material name (see `btfscan materials`) or a dense BTF store (.zarr, utia81)")
    p.add_argument("--out", required=True, help="output slice set (.zarr)")
    p.add_argument("--size", type=int, default=None, help="texel patch side (material: default 64; BTF: centre crop)")
    p.add_argument("--arm-offset", type=float, default=DEFAULT_ARM_OFFSET_DEG, help="arm offset α in degrees")
    p.add_argument("--elevations", type=float, nargs=2, default=(30.0, 65.0), metavar=("LOW", "HIGH"),
                   help="the two light/camera elevations in degrees (default 30 65)")
    p.add_argument("--pitch-mm", type=float, default=0.0747, help="texel pitch in mm (material source)")
    p.add_argument("--seed", type=int, default=0, help="material texture seed")
    p.add_argument("--dtype", choices=("float16", "float32"), default="float32", help="stored image type")
    p.add_argument("--quiet", action="store_true", help="no progress bar or output path")
    p.set_defaults(func=_sparse)
    register_gantry(subparsers)
