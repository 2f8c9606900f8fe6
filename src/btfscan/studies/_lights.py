"""How well the light calibration recording measures the LEDs (``docs/lights.md``).

``btfscan light-study`` draws rigs whose LEDs are off their nominal directions, renders each rig's
light calibration recording on the virtual gantry (the ball stills only: the estimate does not
depend on the sample), estimates the LEDs from it and compares the light direction that
processing gives every grid image of the eight slices (the LED's estimated position seen from
the sample centre in the tilted sample frame, at the image's view azimuth) with the truth, and
with what the nominal rig would give. The camera is the simulator's true one (processing
calibrates it from the checkerboard stills, to a reprojection error of a few hundredths of a pixel).
"""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np

from btfscan.geometry import circular_difference
from btfscan.io import black_reference_brdf, write_markdown_block
from btfscan.process import CameraModel, SamplePlane, arm_azimuth, estimate_lights, light_angles, light_position
from btfscan.simulate import GantrySettings, build_scene, camera_pose, make_rig, render_light_stills
from btfscan.simulate import light_position as true_light_position

#: Markers of the generated table in docs/lights.md.
START, END = "<!-- lights:start -->", "<!-- lights:end -->"
TARGET_DEG = 0.3


def _plane(scene) -> SamplePlane:
    n = scene.R_tilt[:, 2]
    return SamplePlane(height_mm=float(scene.depth_mm), tilt_x=float(-n[0] / n[2]), tilt_y=float(-n[1] / n[2]))


def _angle(t1, p1, t2, p2) -> np.ndarray:
    def vec(t, p):
        t, p = np.radians(t), np.radians(p)
        return np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1)

    c = np.clip(np.sum(vec(t1, p1) * vec(t2, p2), axis=-1), -1, 1)
    return np.degrees(np.arccos(c))


def light_errors(scene, lights) -> dict:
    """θi, φi and angle errors (degrees, per grid image of every slice: 24 azimuths 15° apart) of
    the light directions processing gives with ``lights`` (None: the nominal rig) against the truth."""
    rig = scene.rig
    specs = {e.name: e.spec(rig.gantry.arm_offset_deg) for e in rig.slices}
    plane = _plane(scene)
    D = rig.gantry.light_distance_mm
    rows = []
    for sl in scene.slices:
        T = 360.0 / abs(sl.speed_deg_s)
        for t in np.arange(24) * T / 24:
            _, _, C = camera_pose(scene, sl, float(t), None)
            L = true_light_position(scene, sl, float(t))
            wi = (L - scene.origin_s) @ scene.R_tilt
            wo = (C - scene.origin_s) @ scene.R_tilt
            ti = float(np.degrees(np.arccos(wi[2] / np.linalg.norm(wi))))
            pi = float(np.degrees(np.arctan2(wi[1], wi[0])) % 360)
            pv = float(np.degrees(np.arctan2(wo[1], wo[0])) % 360)
            tv = float(np.degrees(np.arccos(wo[2] / np.linalg.norm(wo))))
            e_ti, e_pi = light_angles(light_position(specs[sl.entry.name], arm_azimuth(tv, pv, plane), distance_mm=D,
                                                     lights=lights), plane)
            rows.append((e_ti, e_pi, ti, pi))
    a = np.array(rows)
    d_t = a[:, 0] - a[:, 2]
    d_p = circular_difference(a[:, 1], a[:, 3])
    ang = _angle(a[:, 0], a[:, 1], a[:, 2], a[:, 3])
    return {"theta_i_rms_deg": float(np.sqrt(np.mean(d_t ** 2))), "phi_i_rms_deg": float(np.sqrt(np.mean(d_p ** 2))),
            "angle_rms_deg": float(np.sqrt(np.mean(ang ** 2))), "angle_max_deg": float(ang.max())}


def light_study(*, seeds=(0, 1, 2), arm_offsets=(90.0, 45.0), resolution=(1280, 720), stills: int = 12,
                elevation_offset_deg=(1.0, -1.0), azimuth_offset_deg=(0.5, -0.5), arm_offset_error_deg: float = 0.3,
                work_dir: str | os.PathLike, progress=None) -> list[dict]:
    """One row per (seed, arm offset): the LEDs' estimate against the truth, and the light
    directions' RMS errors with the estimate and with the nominal rig (see the module docstring)."""
    work = Path(work_dir)
    black = black_reference_brdf()
    out = []
    for alpha in arm_offsets:
        for seed in seeds:
            s = GantrySettings(resolution=tuple(resolution), seed=int(seed), arm_offset_deg=float(alpha),
                               light_stills=int(stills), led_elevation_offset_deg=tuple(elevation_offset_deg),
                               led_azimuth_offset_deg=tuple(azimuth_offset_deg),
                               arm_offset_error_deg=float(arm_offset_error_deg))
            rig = make_rig(s)
            scene = build_scene(s, rig)
            root = work / f"alpha{alpha:g}-seed{seed}"
            shutil.rmtree(root, ignore_errors=True)
            t0 = time.perf_counter()
            truth = render_light_stills(scene, black, root / rig.lights.path)
            t1 = time.perf_counter()
            est = estimate_lights(root, rig, CameraModel(scene.K, scene.dist, *s.resolution))
            t2 = time.perf_counter()
            row = {"seed": int(seed), "arm_offset_deg": float(alpha), "resolution": list(s.resolution),
                   "stills": list(est.stills), "render_s": t1 - t0, "estimate_s": t2 - t1,
                   "ball_error_mm": float(np.linalg.norm(np.subtract(est.ball_centre_mm, truth["ball_centre_mm"])))}
            for k, led in enumerate(truth["leds"]):
                row[f"L{k + 1}_elevation_error_deg"] = est.elevations_deg[k] - led["elevation_deg"]
                row[f"L{k + 1}_elevation_se_deg"] = est.elevation_se_deg[k]
                row[f"L{k + 1}_azimuth_error_deg"] = float(circular_difference(est.azimuth_offsets_deg[k],
                                                                               led["azimuth_offset_deg"]))
                row[f"L{k + 1}_azimuth_se_deg"] = est.azimuth_se_deg[k]
            row["estimated"] = light_errors(scene, est)
            row["nominal"] = light_errors(scene, None)
            out.append(row)
            if progress:
                progress(f"α {alpha:g}° seed {seed}: light RMS {row['estimated']['angle_rms_deg']:.3f}° "
                         f"(nominal {row['nominal']['angle_rms_deg']:.3f}°)")
    return out


def light_markdown(rows: list[dict], *, command: str) -> str:
    """The study's table (docs/lights.md)."""
    r0 = rows[0]
    lines = [f"Rows written by `{command}`, one per drawn rig ({r0['resolution'][0]}×{r0['resolution'][1]}, "
             f"{r0['stills'][0]} stills a LED): the LEDs' estimate against the truth (± its standard error), and the "
             "light directions of the 8 × 24 grid images against the truth, with the estimate and with the nominal "
             "rig.", "",
             "| α ° | seed | L1 elev. err ° (se) | L1 az. err ° (se) | L2 elev. err ° (se) | L2 az. err ° (se) | "
             "ball err mm | θi RMS ° | φi RMS ° | angle RMS ° (max) | nominal: θi / φi / angle RMS ° |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        e, n = r["estimated"], r["nominal"]
        lines.append(
            f"| {r['arm_offset_deg']:g} | {r['seed']} | {r['L1_elevation_error_deg']:+.3f} ({r['L1_elevation_se_deg']:.3f}) | "
            f"{r['L1_azimuth_error_deg']:+.3f} ({r['L1_azimuth_se_deg']:.3f}) | "
            f"{r['L2_elevation_error_deg']:+.3f} ({r['L2_elevation_se_deg']:.3f}) | "
            f"{r['L2_azimuth_error_deg']:+.3f} ({r['L2_azimuth_se_deg']:.3f}) | {r['ball_error_mm']:.3f} | "
            f"{e['theta_i_rms_deg']:.3f} | {e['phi_i_rms_deg']:.3f} | {e['angle_rms_deg']:.3f} ({e['angle_max_deg']:.2f}) | "
            f"{n['theta_i_rms_deg']:.2f} / {n['phi_i_rms_deg']:.2f} / {n['angle_rms_deg']:.2f} |")
    lines.append(f"| target | | | | | | | | | ≤ {TARGET_DEG:g} | |")
    return "\n".join(lines)


def write_light_docs(docs: str | os.PathLike, rows: list[dict], *, command: str) -> Path:
    """Write the table between the markers of ``docs`` (docs/lights.md)."""
    return write_markdown_block(docs, light_markdown(rows, command=command), start=START, end=END,
                                heading="## Accuracy")
