"""``btfscan simulate``: the virtual gantry. Registered by ``btfscan.simulate._cli``."""

from __future__ import annotations

import argparse
import math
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
    container = args.container or ("avi" if args.codec == "mjpeg" else "mp4")
    if (args.codec, container) in (("mjpeg", "mts"), ("hevc", "avi")):
        raise UsageError(f"--container {container}: cannot hold --codec {args.codec} (M-JPEG: avi, mp4, mov; "
                         "HEVC: mp4, mov, mts; H.264: any)")
    kw.update(codec=args.codec, container=container, video_range=args.range)
    if args.display_rotation % 90:
        raise UsageError(f"--display-rotation must be 0, 90, 180 or 270 degrees, got {args.display_rotation}")
    if not (math.isfinite(args.dropped_frames) and 0 <= args.dropped_frames < 0.5):
        raise UsageError(f"--dropped-frames must be a share from 0 to below 0.5, got {args.dropped_frames}")
    if args.dropped_frames and container == "avi":
        raise UsageError("--dropped-frames: a variable frame rate needs timestamps, which --container avi does not "
                         "keep (use mp4, mov or mts)")
    kw.update(display_rotation_deg=int(args.display_rotation) % 360, dropped_frames=float(args.dropped_frames))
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
    if not (math.isfinite(args.chart_gain) and args.chart_gain >= 0):
        raise UsageError(f"--chart-gain must be a number >= 0, got {args.chart_gain}")
    kw["chart_gain"] = args.chart_gain
    if args.light_stills < 0:
        raise UsageError(f"--light-stills must be >= 0, got {args.light_stills}")
    kw.update(led_elevation_offset_deg=tuple(args.led_elevation_error), led_azimuth_offset_deg=tuple(args.led_azimuth_error),
              arm_offset_error_deg=args.arm_offset_error, light_stills=args.light_stills)
    path = simulate(args.material, args.out, settings=GantrySettings(**kw), progress=not args.quiet,
                    overwrite=args.force)
    print_output(path)
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate",
        help="record the eight slice videos of a material on the virtual gantry (a capture folder)",
        description="Simulate the portable gantry (paper §IV-A): eight videos (M-JPEG, H.264 or HEVC), a "
        "calibration recording, rig.toml, targets/ and (unless --no-truth) truth/. Format: docs/capture-format.md.",
    )
    p.add_argument("material", help="material name (see `btfscan materials`)")
    p.add_argument("--out", required=True, help="capture folder to create")
    p.add_argument("--seconds-per-slice", type=float, default=30.0, help="video length of one slice (default 30)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate (default 30)")
    p.add_argument("--resolution", type=_resolution, default=(1280, 720), help="WIDTHxHEIGHT (default 1280x720)")
    p.add_argument("--codec", choices=("mjpeg", "h264", "hevc"), default="mjpeg",
                   help="video codec of the camera (default mjpeg, as the paper's camera; h264/hevc as most "
                   "cameras and phones; docs/capture-format.md)")
    p.add_argument("--container", choices=("avi", "mp4", "mov", "mts"), default=None,
                   help="video container (default avi for mjpeg, mp4 otherwise; mjpeg is not written in mts, "
                   "hevc not in avi)")
    p.add_argument("--range", choices=("auto", "limited", "full"), default="auto",
                   help="YCbCr range of the videos, tagged in the stream (default auto: full for mjpeg, "
                   "limited for h264/hevc)")
    p.add_argument("--display-rotation", type=int, default=0, metavar="DEG",
                   help="store the frames turned by -DEG with a display matrix turning them back, as a phone "
                   "held on its side writes them (default 0; docs/capture-format.md)")
    p.add_argument("--dropped-frames", type=float, default=0.0, metavar="SHARE",
                   help="share of frames the camera drops at random; the others keep their capture times, a "
                   "variable frame rate (default 0; not in avi)")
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
    p.add_argument("--led-elevation-error", type=float, nargs=2, default=(0.0, 0.0), metavar=("L1", "L2"),
                   help="true elevation of each LED minus the rig file's, degrees, on every slice it lights "
                   "(default 0 0; docs/lights.md)")
    p.add_argument("--led-azimuth-error", type=float, nargs=2, default=(0.0, 0.0), metavar=("L1", "L2"),
                   help="each LED's azimuth error on its arm, degrees (default 0 0)")
    p.add_argument("--arm-offset-error", type=float, default=0.0, metavar="DEG",
                   help="true arm offset α minus the rig file's, degrees (default 0)")
    p.add_argument("--light-stills", type=int, default=12, metavar="N",
                   help="stills of the light calibration recording per LED, a glossy ball on the board "
                   "(default 12; 0: none, processing then uses the nominal LEDs; docs/lights.md)")
    p.add_argument("--chart-gain", type=float, default=1.0, metavar="G",
                   help="the colour chart's patches as the camera sees them, relative to the chart file's "
                   "values (default 1; 0: a chart covered by a matte black card; about 6: its light patches "
                   "clip), to see what processing reports on a bad chart (docs/errors.md)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    add_output_options(p, what="capture folder (one with rig.toml)")
    p.set_defaults(func=_simulate)
