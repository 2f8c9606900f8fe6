"""`btfscan render`: a BTF (or the model method's SVBRDF maps) on a shape, to PNG or EXR."""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace

from btfscan._errors import BtfscanError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "render",
        help="render a BTF on a shape (plane, sphere, cylinder, cloth, OBJ/PLY) to PNG or EXR",
        description="Render a BTF store on a shape under a directional, point or environment light "
        "(docs/rendering.md). The BTF is mapped at its pixel pitch (scene units are mm) and wrapped as a "
        "tile. .exr output is linear half float, .png 8-bit sRGB of value × exposure.",
    )
    p.add_argument("btf", help="BTF image set (.zarr)")
    p.add_argument("--out", required=True, help="output image (.png or .exr)")
    p.add_argument("--scene", default="sphere-point",
                   help="a preset (sphere-point, sphere-directional, sphere-studio, sphere-sky, plane-point, "
                   "cylinder-point, cloth-studio, cloth-point) or a TOML/JSON scene file (default sphere-point)")
    p.add_argument("--shape", help="override the scene's shape: plane, sphere, cylinder, cloth or a mesh file")
    p.add_argument("--light", help="override the light: directional, point, sky, studio or an EXR/HDR lat-long map")
    p.add_argument("--size", type=int, metavar="N", help="image width and height in pixels")
    p.add_argument("--azimuth", type=float, help="camera azimuth (degrees)")
    p.add_argument("--elevation", type=float, help="camera elevation (degrees)")
    p.add_argument("--distance", type=float, help="camera distance (mm)")
    p.add_argument("--fov", type=float, help="camera vertical field of view (degrees)")
    p.add_argument("--uv-rotation", type=float, help="turn the material on the surface (degrees)")
    p.add_argument("--supersample", type=int, help="render N×N samples per pixel")
    p.add_argument("--pixel-pitch-mm", type=float, help="texel size when the store has none")
    p.add_argument("--exposure", type=float, default=1.0, help="multiply values before writing (default 1)")
    p.add_argument("--svbrdf", action="store_true",
                   help="render the model method's SVBRDF maps instead of the BTF images")
    p.add_argument("--side-by-side", action="store_true",
                   help="write the BTF and its SVBRDF maps next to each other (a model-method store)")
    p.add_argument("--force", action="store_true", help="replace an existing output file")
    p.add_argument("--quiet", action="store_true", help="no messages")
    p.set_defaults(func=_render, _parser=p)


def _scene_from_args(args: argparse.Namespace):
    from btfscan.render import DirectionalLight, EnvironmentLight, PointLight, load_scene

    sc = load_scene(args.scene)
    kw = {}
    if args.shape:
        kw["shape"] = args.shape
        kw["shape_options"] = {}
    if args.light:
        lt = args.light
        if lt == "directional":
            kw["light"] = DirectionalLight.orbit(-45.0, 50.0)
        elif lt == "point":
            kw["light"] = PointLight.orbit(-45.0, 50.0, 200.0)
        else:
            kw["light"] = EnvironmentLight(lt)
    if args.size:
        kw["width"] = kw["height"] = args.size
    if args.uv_rotation is not None:
        kw["uv_rotation_deg"] = args.uv_rotation
    if args.supersample:
        kw["supersample"] = args.supersample
    cam = {k: v for k, v in (("azimuth_deg", args.azimuth), ("elevation_deg", args.elevation),
                             ("distance_mm", args.distance), ("fov_deg", args.fov)) if v is not None}
    if cam:
        kw["camera"] = replace(sc.camera, **cam)
    return replace(sc, **kw)


def _render(args: argparse.Namespace) -> int:
    parser = args._parser
    if not args.out.lower().endswith((".png", ".exr")):
        parser.error(f"--out must end in .png or .exr, got {args.out!r}")
    if args.size is not None and not 1 <= args.size <= 8192:
        parser.error(f"--size must lie in 1..8192, got {args.size}")
    if args.supersample is not None and not 1 <= args.supersample <= 8:
        parser.error(f"--supersample must lie in 1..8, got {args.supersample}")
    if not args.exposure > 0:
        parser.error(f"--exposure must be positive, got {args.exposure}")
    if os.path.exists(args.out) and not args.force:
        parser.error(f"{args.out} exists; pass --force to replace it")
    try:
        scene = _scene_from_args(args)
    except BtfscanError as exc:
        parser.error(str(exc))
    from btfscan.render import render, render_svbrdf, save_image, side_by_side

    # bad input data raises BtfscanError: exit status 1
    if args.side_by_side:
        img = side_by_side(args.btf, scene, pixel_pitch_mm=args.pixel_pitch_mm)
    elif args.svbrdf:
        img = render_svbrdf(args.btf, scene, pixel_pitch_mm=args.pixel_pitch_mm)
    else:
        img = render(args.btf, scene, pixel_pitch_mm=args.pixel_pitch_mm, progress=not args.quiet)
    out = save_image(args.out, img, exposure=args.exposure)
    if not args.quiet:
        print(f"rendered {img.shape[1]}×{img.shape[0]} px", file=sys.stderr)
    print(out)
    return 0
