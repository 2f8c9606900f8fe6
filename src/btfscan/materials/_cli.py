"""`btfscan materials` and `btfscan reference`."""

from __future__ import annotations

import argparse

from btfscan.cli import add_output_options, print_output
from btfscan.geometry import DEFAULT_PITCH_MM


def register(subparsers) -> None:
    p = subparsers.add_parser("materials", help="list the procedural reference materials",
                              description="List the procedural materials with a one-line description "
                                          "(* marks the seven look-alikes of the paper's samples).")
    add_output_options(p, writes=False)
    p.set_defaults(func=_cmd_materials)

    p = subparsers.add_parser("reference", help="write the dense 81x81 BTF of a material patch",
                              description="Write the dense 81x81 BTF (UTIA sampling, float16) of an NxN "
                                          "texel patch of a procedural material.")
    p.add_argument("name", help="material name (see `btfscan materials`)")
    p.add_argument("--size", type=int, required=True, help="patch size in texels (N x N)")
    p.add_argument("--out", required=True, help="output image set (name ending in .zarr)")
    p.add_argument("--pitch-mm", type=float, default=DEFAULT_PITCH_MM,
                   help="texel pitch in mm (default %(default)s, the rig's 340 DPI)")
    p.add_argument("--seed", type=int, default=0, help="texture seed (default 0)")
    add_output_options(p, what="image set")
    p.set_defaults(func=_cmd_reference)


def _cmd_materials(args: argparse.Namespace) -> int:
    from btfscan.materials import REFERENCE_MATERIALS, list_materials

    items = list_materials()
    width = max(len(n) for n, _ in items)
    for name, desc in items:
        mark = "*" if name in REFERENCE_MATERIALS else " "
        print(f"{mark} {name:<{width}}  {desc}")
    return 0


def _cmd_reference(args: argparse.Namespace) -> int:
    from btfscan import UsageError
    from btfscan.materials import get_material, write_reference

    if args.size < 1:
        raise UsageError(f"--size must be a positive number of texels, got {args.size}")
    if not args.pitch_mm > 0:
        raise UsageError(f"--pitch-mm must be > 0, got {args.pitch_mm}")
    mat = get_material(args.name, seed=args.seed)
    path = write_reference(mat, args.out, size=args.size, pitch_mm=args.pitch_mm, progress=not args.quiet,
                           overwrite=args.force)
    print_output(path)
    return 0
