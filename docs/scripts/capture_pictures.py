"""The pictures of ``docs/capture-guide.md``: good and bad frames of the virtual gantry.

    .venv/bin/python docs/scripts/capture_pictures.py            # writes docs/img/capture-*.png
    .venv/bin/python docs/scripts/capture_pictures.py --out DIR  # elsewhere

Each variant is a short capture of ``btfscan simulate`` (one turn a second, so that it renders in
seconds; the shutter is scaled so that the motion blur in degrees of arm rotation is what the
named shutter gives at the paper's 30 s a turn, paper §IV-B), of which one frame of the first
slice (axial 30°/30°) is shown; clipped pixels are painted magenta in the half of the frame the
caption names.
Uses the public API only; takes a few minutes on two cores.
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from btfscan.io import load_rig, load_truth
from btfscan.simulate import GantrySettings, simulate

ROOT = Path(__file__).resolve().parents[2]
TURN_S = 30.0  # the paper's slice: 30 s a turn (paper §IV-B)
SECONDS = 1.0  # the short capture's turn
FPS = 12.0
WIDTH = 1280
FRAME = 2  # the frame shown: 60° into the turn


def _shutter(shutter_at_30s: float) -> float:
    """The shutter of the short capture that blurs by as many degrees as ``shutter_at_30s`` at 30 s a turn."""
    return shutter_at_30s * SECONDS / TURN_S


def _base(**kw) -> GantrySettings:
    kw.setdefault("shutter_s", _shutter(1 / 60))
    kw.setdefault("light_stills", 0)
    return GantrySettings(seconds_per_slice=SECONDS, fps=FPS, resolution=(WIDTH, WIDTH * 9 // 16), truth_size=0,
                          seed=4, workers=2, shade_step_deg=30.0, calibration_views=2, **kw)


#: name -> (material, settings, caption, the half of the frame whose clipped pixels are marked, or "")
VARIANTS = {
    "good": ("fabric38", _base(light_stills=1), "good: whole board in view, sharp, no clipping", ""),
    "overexposed": ("fabric38", _base(exposure_compensation_ev=2.0),
                    "overexposed (+2 EV): border, dot, sample clipped (right: magenta)", "right"),
    "border-cut": ("fabric38", _base(focal_px_1280=5600.0),
                   "zoomed in too far: the border's corners and the chart leave the frame", ""),
    "blurred": ("fabric38", _base(shutter_s=_shutter(1 / 4)),
                "blurred: 1/4 s shutter at 30 s a turn (3 deg of rotation in each frame)", ""),
    "chart-clipped": ("fabric78", _base(exposure_compensation_ev=1.0),
                      "+1 EV: the chart's light patches and the border clip (left: magenta)", "left"),
}


def _frame(cap: Path, k: int) -> np.ndarray:
    import av

    rig = load_rig(cap / "rig.toml")
    with av.open(str(cap / rig.slices[0].video)) as c:
        for i, f in enumerate(c.decode(c.streams.video[0])):
            if i == k:
                return f.to_ndarray(format="rgb24")
    raise RuntimeError(f"{cap}: no frame {k}")


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    h = max(24, img.shape[0] // 16)
    out[:h] = (out[:h].astype(np.float32) * 0.35).astype(np.uint8)
    cv2.putText(out, text, (10, int(h * 0.72)), cv2.FONT_HERSHEY_SIMPLEX, h / 40, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _mark_clipped(img: np.ndarray, side: str) -> np.ndarray:
    """Clipped pixels (a channel at 250 or more) painted magenta in one half of the frame (``side``)."""
    out = img.copy()
    clipped = (img >= 250).any(axis=-1)
    if side == "right":
        clipped[:, : img.shape[1] // 2] = False
    else:
        clipped[:, img.shape[1] // 2:] = False
    out[clipped] = (255, 0, 255)
    cv2.line(out, (img.shape[1] // 2, 0), (img.shape[1] // 2, img.shape[0]), (255, 255, 255), 1)
    return out


def _labels(img: np.ndarray, cap: Path, k: int) -> np.ndarray:
    """The good frame with the board's parts named, projected with the simulator's true camera."""
    meta, cols = load_truth(cap)
    rig = load_rig(cap / "rig.toml")
    b = rig.board
    name = rig.slices[0].name
    row = int(np.flatnonzero((np.asarray(cols["slice"]) == name) & (cols["frame"] == k))[0])
    rvec = np.array([cols[f"rvec_{a}"][row] for a in "xyz"])
    tvec = np.array([cols[f"tvec_{a}"][row] for a in "xyz"])
    K = np.asarray(meta["camera_matrix"], np.float64)
    dist = np.asarray(meta["dist_coeffs"], np.float64)
    h, bo, bl = b.sample_size_mm / 2, b.border_outer_mm, b.black_outer_mm
    parts = {
        "sample (opening of the white border)": (0.0, 0.0),
        "white border": (0.0, -(h + bo) / 2),
        "black reference": (-(bo + bl) / 2, 0.0),
        "orientation dot (+y)": tuple(b.dot_center_mm),
        "colour chart": tuple(rig.chart.center_mm),
    }
    pts = np.array([[x, y, 0.0] for x, y in parts.values()])
    px, _ = cv2.projectPoints(pts, rvec, tvec, K, dist)
    out = img.copy()
    s = img.shape[0] / 720
    for (label, _), (u, v) in zip(parts.items(), px.reshape(-1, 2)):
        u, v = int(round(u)), int(round(v))
        cv2.circle(out, (u, v), int(6 * s), (255, 60, 60), -1, cv2.LINE_AA)
        (tw, th), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.7 * s, 2)
        x0 = min(max(u + int(10 * s), 0), img.shape[1] - tw - 4)
        cv2.rectangle(out, (x0 - 3, v - th - 6), (x0 + tw + 3, v + 6), (0, 0, 0), -1)
        cv2.putText(out, label, (x0, v), cv2.FONT_HERSHEY_SIMPLEX, 0.7 * s, (255, 255, 255), 2, cv2.LINE_AA)
    # the four registration corners (inner corners of the border)
    c, _ = cv2.projectPoints(b.sample_corners_mm(), rvec, tvec, K, dist)
    for u, v in c.reshape(-1, 2):
        cv2.drawMarker(out, (int(round(u)), int(round(v))), (60, 255, 60), cv2.MARKER_CROSS, int(22 * s), 2)
    return out


def _save(img: np.ndarray, path: Path, width: int = 640) -> None:
    h = int(round(img.shape[0] * width / img.shape[1]))
    small = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(path), cv2.cvtColor(small, cv2.COLOR_RGB2BGR))
    print(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    ap.add_argument("--only", nargs="*", default=None, help="variants to make (default: all)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="capture-pictures-"))
    try:
        for name, (material, settings, caption, clipped) in VARIANTS.items():
            if args.only and name not in args.only:
                continue
            cap = simulate(material, work / name, settings=settings, progress=False)
            img = _frame(cap, FRAME)
            shown = _mark_clipped(img, clipped) if clipped else img
            _save(_caption(shown, caption), args.out / f"capture-{name}.png")
            if name == "good":
                _save(_caption(_labels(img, cap, FRAME), "the board: what each part is for"),
                      args.out / "capture-board.png")
                still = cv2.imread(str(sorted((cap / "calibration").glob("*.png"))[0]), cv2.IMREAD_COLOR)
                _save(_caption(cv2.cvtColor(still, cv2.COLOR_BGR2RGB), "a calibration still (9x6 inner corners)"),
                      args.out / "capture-calibration.png")
                balls = sorted((cap / load_rig(cap / "rig.toml").lights.path).glob("L*.png"))
                if balls:
                    ball = cv2.cvtColor(cv2.imread(str(balls[0]), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
                    _save(_caption(ball, "a light calibration still: the ball, one LED lit"),
                          args.out / "capture-ball.png")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
