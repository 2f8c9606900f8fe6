"""The simulator's truth in a capture folder: ``truth/truth.toml`` and ``truth/frames.csv``.

Only simulated captures have it (``btfscan simulate``); ``btfscan process-accuracy`` compares
the processing with it (``docs/processing.md``).
"""

from __future__ import annotations

import csv
import os
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from btfscan._errors import BtfscanError
from btfscan.io._capture import Capture

TRUTH_FRAME_COLUMNS = (
    "slice", "frame", "time_s", "exposure", "shutter_s",
    "rvec_x", "rvec_y", "rvec_z", "tvec_x", "tvec_y", "tvec_z",
    "camera_x", "camera_y", "camera_z", "light_x", "light_y", "light_z",
    "theta_i", "phi_i", "theta_v", "phi_v", "nominal_phi_v", "nominal_phi_i", "irradiance",
)


def write_truth_frames(path: str | os.PathLike, rows: dict[str, np.ndarray], slice_names: list[str]) -> Path:
    """Write ``truth/frames.csv``; ``rows`` maps each TRUTH_FRAME_COLUMNS name to a column."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    n = len(rows["frame"])
    with open(tmp, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRUTH_FRAME_COLUMNS)
        for k in range(n):
            out = []
            for c in TRUTH_FRAME_COLUMNS:
                v = rows[c][k]
                if c == "slice":
                    out.append(slice_names[int(v)])
                elif c == "frame":
                    out.append(int(v))
                else:
                    out.append(repr(float(v)))
            w.writerow(out)
    os.replace(tmp, path)
    return path


def load_truth(capture_or_path: Capture | str | os.PathLike) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read a simulated capture's truth: (``truth.toml`` as a dict, ``frames.csv`` as columns).

    Column ``slice`` holds slice names; every other column is a float64 (``frame`` int64) array.
    Camera pose: OpenCV convention X_cam = R(rvec)·X_board + tvec, board frame in mm. Directions
    (θi, φi, θv, φv) are the exact ones at the sample centre in the sample's own (tilted) frame.
    """
    if isinstance(capture_or_path, Capture):
        if capture_or_path.truth is None:
            raise BtfscanError(f"{capture_or_path.root}: capture has no truth/ folder")
        tdir = capture_or_path.truth
    else:
        p = Path(capture_or_path)
        tdir = p / "truth" if (p / "truth").is_dir() else p
    try:
        with open(tdir / "truth.toml", "rb") as fh:
            meta = tomllib.load(fh)
        with open(tdir / "frames.csv", newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader)
            data = list(reader)
    except FileNotFoundError as exc:
        raise BtfscanError(f"{tdir}: truth incomplete: {exc}") from None
    cols: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        vals = [r[j] for r in data]
        if name == "slice":
            cols[name] = np.array(vals)
        elif name == "frame":
            cols[name] = np.array(vals, dtype=np.int64)
        else:
            cols[name] = np.array(vals, dtype=np.float64)
    return meta, cols
