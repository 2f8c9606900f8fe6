"""The end-to-end gap of ``docs/lights.md``: paired captures, nominal rig against LED errors.

    .venv/bin/python docs/scripts/light_gap.py run --work DIR            # the captures (resumable)
    .venv/bin/python docs/scripts/light_gap.py amplify --work DIR        # the same error, two labellings
    .venv/bin/python docs/scripts/light_gap.py table --work DIR --docs docs/lights.md
    .venv/bin/python docs/scripts/light_gap.py run --full-length --work DIR [--pairs wood01:90:0 ...]
    .venv/bin/python docs/scripts/light_gap.py swap --work DIR/full      # each pair's errors on the other rig
    .venv/bin/python docs/scripts/light_gap.py table --full-length --work DIR --docs docs/lights.md

``run``: for each material, arm offset α and seed, two small captures of ``btfscan simulate``
(480×270, 4 s a slice at 15 fps, a 16² truth reference, the light calibration recording) that
differ only in the LEDs: the nominal rig, and the LEDs 1° off in elevation (L1 +1°, L2 −1°), 0.5°
in azimuth (+0.5°, −0.5°) and α 0.3° off. Both are processed with their measured light
directions (``btfscan process``, the test fixtures' plane fit) and compared end to end
(:func:`btfscan.studies.end_to_end`, area texels) with ``additive`` and ``model``; one JSON file a
capture goes into ``DIR/results/``, and a capture already there is skipped. What ``amplify``
needs (the processed texels, this rig's ideal ones, the reference) is kept under ``DIR/keep/``;
the videos, slice sets and BTFs are deleted as soon as a capture is scored. The pairs share the
seed, hence the material's texture, the camera's path and the per-slice play of every LED.

``amplify``: whether the reconstruction amplifies the same image error more from this rig's
elevations than from the nominal ones (paper §IV-C, stage (b) of the slice methods extrapolates
from the two measured elevations). For each pair: the nominal capture's processing error field
(processed minus ideal texels) added to the ideal texels of both rigs, and 5 % RMS noise of a fixed
seed added to both; reconstructed and scored as ``end_to_end`` does. The loss difference
(LED errors − nominal) is what the amplification alone predicts for the gap difference.

``swap``: the same question with the whole processing error. Each capture's errors, its images' labels
minus their true directions and its texels minus the ideal ones, are put on the other rig of its pair
(the image of the same slice nearest in φv) and scored there: the difference from the gap on its own
rig is what the rigs' directions make of the same errors, and the gap difference minus it is what is
left for the processing, once with each capture's errors. Also each capture's gap with its global
colour and exposure error taken out (the processed texels times one gain a colour channel, the ratio
of the ideal texels' mean to theirs). ``--full-length`` pairs: ``swap --work DIR/full``.

``table``: the tables and the paired statistics, printed, and written into ``--docs`` between
``<!-- light-gap:start -->`` and ``<!-- light-gap:end -->``.

``--full-length``: the same pairs at the simulator's and the processing's defaults (8 × 900 frames
at 1280×720, ``ProcessSettings()``), a 16² truth reference; results under ``DIR/full/`` (the small
mode's are not touched), the pairs in the order of ``FULL_PAIRS`` unless ``--pairs
MATERIAL:α:SEED ...`` is given; ``table --full-length`` writes between
``<!-- light-gap-full:start -->`` and ``<!-- light-gap-full:end -->``. A full capture is ≈ 1 GB
and is deleted as soon as it is scored (≈ 3 minutes a capture on an idle 2-core machine, 5–13
minutes under a load average of 4–8).

Uses the public API only. Captures run one at a time (the machine is shared); a capture took
2–4 minutes on two cores shared under a load average of ≈ 12 (≈ 40 s idle; simulate ≈ 25 s, process 35–45 s,
the end-to-end comparison with both methods 60–75 s, the area reference written once a pair),
``amplify`` 30–70 s a pair.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
MATERIALS = ("wood01", "leather01", "fabric38")
SEEDS = (0, 1, 2)
METHODS = ("additive", "model")
LED_ERRORS = {"led_elevation_offset_deg": (1.0, -1.0), "led_azimuth_offset_deg": (0.5, -0.5),
              "arm_offset_error_deg": 0.3}
RIGS = ("nominal", "led-errors")
START, END = "<!-- light-gap:start -->", "<!-- light-gap:end -->"
FULL_START, FULL_END = "<!-- light-gap-full:start -->", "<!-- light-gap-full:end -->"
# the full-length pairs (material, α, seed) in the order they are run
FULL_PAIRS = (("leather01", 90.0, 0), ("fabric38", 90.0, 0), ("wood01", 45.0, 0), ("leather01", 45.0, 0),
              ("fabric38", 45.0, 0), ("leather01", 90.0, 1), ("fabric38", 90.0, 1), ("wood01", 45.0, 1),
              ("wood01", 90.0, 0), ("wood01", 90.0, 1), ("wood01", 90.0, 2))


def runs(materials, alphas, seeds, extra_alpha_materials):
    """(material, α, seed) in the order they are run: every material's first seed first."""
    out = []
    for seed in seeds:
        for alpha in alphas:
            for m in materials if alpha == alphas[0] else extra_alpha_materials:
                out.append((m, alpha, seed))
    return out


def key(material, alpha, seed, rig):
    return f"{material}-a{alpha:g}-s{seed}-{rig}"


def run_one(work: Path, material: str, alpha: float, seed: int, rig: str, *, full: bool = False) -> dict:
    from btfscan.process import ProcessSettings, process_capture
    from btfscan.simulate import GantrySettings, simulate
    from btfscan.studies import end_to_end, process_accuracy

    k = key(material, alpha, seed, rig)
    tmp = work / "tmp" / k
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    keep = work / "keep" / k
    ref = work / "ref" / f"{material}-s{seed}"  # the area reference: the material's and seed's only
    ref.mkdir(parents=True, exist_ok=True)
    e2e = tmp / "e2e"
    e2e.mkdir()
    if (ref / "reference-area.zarr").exists():
        (e2e / "reference-area.zarr").symlink_to((ref / "reference-area.zarr").resolve())
    t = {}
    t0 = time.perf_counter()
    leds = LED_ERRORS if rig == "led-errors" else {}
    if full:  # the simulator's and the processing's defaults: 8 × 900 frames at 1280×720
        settings = GantrySettings(truth_size=16, seed=seed, arm_offset_deg=alpha, workers=2, **leds)
        process_settings = ProcessSettings()
    else:
        settings = GantrySettings(seconds_per_slice=4, fps=15, resolution=(480, 270), truth_size=16, seed=seed,
                                  arm_offset_deg=alpha, workers=2, **leds)
        process_settings = ProcessSettings(plane_frames_per_slice=4, plane_fit_size=48)
    cap = simulate(material, tmp / "cap", settings=settings, progress=False)
    t["simulate_s"] = time.perf_counter() - t0
    s = process_capture(cap, tmp / "s.zarr", settings=process_settings, progress=False)
    t["process_s"] = time.perf_counter() - t0 - t["simulate_s"]
    acc = process_accuracy(cap, s)
    from btfscan.io import open_imageset

    prov = open_imageset(s).provenance  # the colour fit, kept: the gap's largest share on some materials
    colour = {x: prov.get(x) for x in ("colour_matrix", "delta_e2000_mean", "delta_e2000_before_mean")}
    r = end_to_end(cap, s, e2e, method=METHODS[0], methods=METHODS[1:])
    t["end_to_end_s"] = time.perf_counter() - t0 - t["simulate_s"] - t["process_s"]
    if not (ref / "reference-area.zarr").exists():
        shutil.move(str(e2e / "reference-area.zarr"), str(ref / "reference-area.zarr"))
    shutil.rmtree(keep, ignore_errors=True)
    keep.mkdir(parents=True)
    for name in ("processed-small.zarr", "sparse-rig.zarr"):
        shutil.move(str(e2e / name), str(keep / name))
    out = {"material": material, "alpha": alpha, "seed": seed, "rig": rig, "times": t,
           "full_length": full, "resolution": list(settings.resolution),
           **{x: acc[x] for x in ("theta_i_rms_deg", "phi_i_rms_deg", "light_angle_rms_deg")},
           "exposure_residual_pct": acc.get("exposure_residual_pct"), **colour,
           "chart_min_readable": _chart_rule(),
           "led_elevation_errors_deg": acc.get("led_elevation_errors_deg"),
           "led_azimuth_errors_deg": acc.get("led_azimuth_errors_deg"),
           "image_rel_rms_rig": r["image_rel_rms_rig"], "by_method": r["by_method"]}
    shutil.rmtree(tmp, ignore_errors=True)
    return out


def _chart_rule() -> float | None:
    """The processing's rule for chart patches (the least share of grid frames a patch must be readable in
    to enter the colour fit); None for a processing that took every patch read at least once."""
    import btfscan.process

    return getattr(btfscan.process, "CHART_MIN_READABLE", None)


def _pair_arg(text: str) -> tuple[str, float, int]:
    try:
        m, alpha, seed = text.split(":")
        return m, float(alpha), int(seed)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected MATERIAL:ALPHA:SEED, e.g. wood01:90:0")


def cmd_run(a) -> None:
    from btfscan import BtfscanError

    work = Path(a.work) / "full" if a.full_length else Path(a.work)
    (work / "results").mkdir(parents=True, exist_ok=True)
    if a.pairs:
        order = a.pairs
    elif a.full_length:
        order = FULL_PAIRS
    else:
        order = runs(a.materials, a.alphas, a.seeds, a.extra_alpha_materials)
    for material, alpha, seed in order:
        for rig in RIGS:
            f = work / "results" / f"{key(material, alpha, seed, rig)}.json"
            if f.exists():
                continue
            t0 = time.perf_counter()
            try:
                r = run_one(work, material, alpha, seed, rig, full=a.full_length)
            except BtfscanError as exc:  # reported, and tried again on the next call
                print(f"{f.stem}: failed: {exc}", file=sys.stderr, flush=True)
                if rig == RIGS[0]:
                    break  # the pair's other capture is of no use alone
                continue
            f.write_text(json.dumps(r, indent=1))
            g = {m: round(v["psnr_gap_rig_db"], 3) for m, v in r["by_method"].items()}
            print(f"{time.strftime('%H:%M:%S')} {f.stem}: gap vs this rig's sparse {g}, "
                  f"light RMS {r['light_angle_rms_deg']:.3f}°, "
                  f"{time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)


def _results(work: Path) -> dict:
    return {f.stem: json.loads(f.read_text()) for f in sorted((work / "results").glob("*.json"))}


def _pairs(res: dict):
    for k, r in res.items():
        if r["rig"] == "nominal":
            other = key(r["material"], r["alpha"], r["seed"], "led-errors")
            if other in res:
                yield r, res[other]


# ---------------------------------------------------------------------------------------------
# amplify


def _score(work: Path, images, directions, like, ref, method: str, name: str) -> float:
    from btfscan.evaluate import evaluate
    from btfscan.io import write_imageset
    from btfscan.reconstruct import reconstruct

    src = write_imageset(work / f"{name}.zarr", np.clip(images, 0, None).astype(np.float32), directions,
                         kind="slices", sampling="slices", slice_index=like.slice_index, slices=like.slices,
                         pixel_pitch_mm=like.pixel_pitch_mm, dtype="float32", overwrite=True)
    btf = reconstruct(src, work / f"btf-{name}.zarr", method=method, progress=False, overwrite=True)
    psnr = float(evaluate(ref, btf, progress=False)["psnr_db"])
    shutil.rmtree(work / f"{name}.zarr", ignore_errors=True)
    shutil.rmtree(work / f"btf-{name}.zarr", ignore_errors=True)
    return psnr


def _stack(ds) -> np.ndarray:
    return np.stack([np.asarray(ds.image(i), np.float64) for i in range(ds.n_images)])


def _match(a, b) -> np.ndarray:
    """For every image of slice set ``a`` the image of ``b`` of the same slice nearest in φv."""
    from btfscan.geometry import circular_difference

    idx = np.empty(a.n_images, int)
    for i in range(a.n_images):
        m = np.flatnonzero(b.slice_index == a.slice_index[i])
        idx[i] = m[np.argmin(np.abs(circular_difference(b.directions[m, 3], a.directions[i, 3])))]
    return idx


def cmd_amplify(a) -> None:
    from btfscan.io import open_imageset

    work = Path(a.work)
    res = _results(work)
    out = {}
    f = work / "amplify.json"
    if f.exists():
        out = json.loads(f.read_text())
    tmp = work / "tmp" / "amplify"
    tmp.mkdir(parents=True, exist_ok=True)
    for nom, led in _pairs(res):
        k = f"{nom['material']}-a{nom['alpha']:g}-s{nom['seed']}"
        if k in out and "error_by_led_pct" in out[k]:
            continue
        t0 = time.perf_counter()
        kn, kl = (work / "keep" / key(nom["material"], nom["alpha"], nom["seed"], r) for r in RIGS)
        ref = work / "ref" / f"{nom['material']}-s{nom['seed']}" / "reference-area.zarr"
        ideal_n, ideal_l = open_imageset(kn / "sparse-rig.zarr"), open_imageset(kl / "sparse-rig.zarr")
        In, Il = _stack(ideal_n), _stack(ideal_l)
        to_l, to_n = _match(ideal_l, ideal_n), _match(ideal_n, ideal_l)  # same slice, nearest φv
        # each capture's processing error (processed minus ideal texels), and 5 % RMS noise
        err_n = _stack(open_imageset(kn / "processed-small.zarr")) - In
        err_l = _stack(open_imageset(kl / "processed-small.zarr")) - Il
        noise = np.random.default_rng(0).normal(size=In.shape) * 0.05 * float(In.mean())
        fields = {"nominal_field": (err_n, err_n[to_l]), "led_field": (err_l[to_n], err_l),
                  "noise": (noise, noise[to_l])}
        row = {"mean_theta_i_deg": {r: [float(np.mean(d.directions[d.directions[:, 0] < 47, 0])),
                                        float(np.mean(d.directions[d.directions[:, 0] >= 47, 0]))]
                                    for r, d in zip(RIGS, (ideal_n, ideal_l))}}
        # the processing error per LED (its four slices): mean (bias) and RMS, % of the ideal's mean
        row["error_by_led_pct"] = {}
        for rig, I, e, d in (("nominal", In, err_n, ideal_n), ("led-errors", Il, err_l, ideal_l)):
            low = np.array([d.slices[i].theta_i < 47 for i in d.slice_index])
            row["error_by_led_pct"][rig] = {
                led: {"bias": float(100 * e[sel].mean() / I[sel].mean()),
                      "rms": float(100 * np.sqrt(np.mean(e[sel] ** 2)) / I[sel].mean())}
                for led, sel in (("L1", low), ("L2", ~low))}
        for m in METHODS:
            sc = {}
            for j, (rig, I, d) in enumerate((("nominal", In, ideal_n), ("led-errors", Il, ideal_l))):
                clean = _score(tmp, I, d.directions, d, ref, m, "clean")
                sc[rig] = {"clean_db": clean, **{f"{name}_loss_db": clean - _score(tmp, I + e[j], d.directions, d,
                                                                                   ref, m, name)
                                                 for name, e in fields.items()}}
            row[m] = sc
        row["seconds"] = time.perf_counter() - t0
        out[k] = row
        f.write_text(json.dumps(out, indent=1))
        print(f"{k}: " + ", ".join(f"{m} {n} {row[m]['led-errors'][n + '_loss_db'] - row[m]['nominal'][n + '_loss_db']:+.3f} dB"
                                   for m in METHODS for n in fields) + f" ({row['seconds']:.0f} s)",
              file=sys.stderr, flush=True)
    shutil.rmtree(tmp, ignore_errors=True)


def _label_errors(processed, ideal) -> np.ndarray:
    """Each image's label minus its true direction (θi, φi, θv, φv; azimuths wrapped to ±180°)."""
    from btfscan.geometry import circular_difference

    d = np.asarray(processed.directions, np.float64) - np.asarray(ideal.directions, np.float64)
    for c in (1, 3):
        d[:, c] = circular_difference(processed.directions[:, c], ideal.directions[:, c])
    return d


def cmd_swap(a) -> None:
    """Each capture's whole processing error, its labels' errors and its texels' error field, on the other
    rig of its pair: what the rigs' geometry alone makes of the same errors, and what is left."""
    from btfscan.io import open_imageset

    work = Path(a.work)
    res = _results(work)
    f = work / "swap.json"
    out = json.loads(f.read_text()) if f.exists() else {}
    tmp = work / "tmp" / "swap"
    tmp.mkdir(parents=True, exist_ok=True)
    for nom, led in _pairs(res):
        k = f"{nom['material']}-a{nom['alpha']:g}-s{nom['seed']}"
        matrices = {r: np.asarray(x["colour_matrix"]) for r, x in zip(RIGS, (nom, led)) if "colour_matrix" in x}
        done = out.get(k, {}).get("additive", {})
        if "led-errors_gap_gains_removed_db" in done and (len(matrices) < 2 or
                                                         "led-errors_gap_mean_colour_matrix_db" in done):
            continue
        t0 = time.perf_counter()
        ref = work / "ref" / f"{nom['material']}-s{nom['seed']}" / "reference-area.zarr"
        sets, cleans = {}, {}
        for r in RIGS:
            kd = work / "keep" / key(nom["material"], nom["alpha"], nom["seed"], r)
            ideal, proc = open_imageset(kd / "sparse-rig.zarr"), open_imageset(kd / "processed-small.zarr")
            I = _stack(ideal)
            sets[r] = (ideal, I, _stack(proc) - I, _label_errors(proc, ideal))
        row = {"additive": {}}
        for r, (ideal, I, _, _) in sets.items():
            cleans[r] = _score(tmp, I, ideal.directions, ideal, ref, "additive", "clean")
        for src, dst in (("nominal", "led-errors"), ("led-errors", "nominal")):
            ideal, I, _, _ = sets[dst]
            _, _, field, lab = sets[src]
            to = _match(ideal, sets[src][0])
            d = np.asarray(ideal.directions, np.float64) + lab[to]
            d[:, [1, 3]] %= 360.0
            row["additive"][f"{src}_errors_on_{dst}_rig_db"] = cleans[dst] - _score(tmp, I + field[to], d, ideal, ref,
                                                                                    "additive", "swapped")
        for r, (ideal, I, field, lab) in sets.items():
            # the capture's own gap with one gain a colour channel taken out (its global colour and exposure error)
            P = I + field
            d = np.asarray(ideal.directions, np.float64) + lab
            d[:, [1, 3]] %= 360.0
            gains = I.mean(axis=(0, 1, 2)) / P.mean(axis=(0, 1, 2))
            row["additive"][f"{r}_channel_gains"] = gains.tolist()
            row["additive"][f"{r}_gap_gains_removed_db"] = cleans[r] - _score(tmp, P * gains, d, ideal, ref,
                                                                              "additive", "gains")
            if len(matrices) == 2:  # both captures' images with the pair's mean colour matrix instead of their own
                T = (matrices["nominal"] + matrices["led-errors"]) / 2 @ np.linalg.inv(matrices[r])
                row["additive"][f"{r}_gap_mean_colour_matrix_db"] = cleans[r] - _score(tmp, P @ T.T, d, ideal, ref,
                                                                                       "additive", "matrix")
        row["seconds"] = time.perf_counter() - t0
        out[k] = row
        f.write_text(json.dumps(out, indent=1))
        print(f"{k}: " + ", ".join(f"{n} {v:.3f} dB" for n, v in row["additive"].items() if n.endswith("_db")) +
              f" ({row['seconds']:.0f} s)", file=sys.stderr, flush=True)
    shutil.rmtree(tmp, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# table


def _mean_se(x) -> tuple[float, float]:
    x = np.asarray(x, float)
    se = float(np.std(x, ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")
    return float(np.mean(x)), se


def table(work: Path) -> str:
    res = _results(work)
    amp_f = work / "amplify.json"
    amp = json.loads(amp_f.read_text()) if amp_f.exists() else {}
    lines = ["Rows written by `docs/scripts/light_gap.py` (small captures: 480×270, 4 s a slice at 15 fps, 16² "
             "area reference; measured light directions on both rigs; gap dB = this rig's ideal sparse path "
             "minus the processed one, `psnr_gap_rig_db`).", "",
             "| material | α ° | seed | light angle RMS °: nominal / LED errors | texels vs ideal, rel. RMS %: "
             "nominal / LED errors | `additive` gap dB: nominal / LED errors / difference | `model` gap dB: "
             "nominal / LED errors / difference |",
             "|---|---|---|---|---|---|---|"]
    diffs = {m: [] for m in METHODS}
    plain = {m: [] for m in METHODS}  # against the nominal rig's sparse path: the processed PSNR's difference
    by_alpha = {}
    for nom, led in _pairs(res):
        cells = []
        for m in METHODS:
            plain[m].append(led["by_method"][m]["psnr_gap_db"] - nom["by_method"][m]["psnr_gap_db"])
            g0, g1 = nom["by_method"][m]["psnr_gap_rig_db"], led["by_method"][m]["psnr_gap_rig_db"]
            diffs[m].append(g1 - g0)
            by_alpha.setdefault((nom["alpha"], m), []).append(g1 - g0)
            cells.append(f"{g0:.2f} / {g1:.2f} / {g1 - g0:+.2f}")
        lines.append(f"| {nom['material']} | {nom['alpha']:g} | {nom['seed']} | {nom['light_angle_rms_deg']:.3f} / "
                     f"{led['light_angle_rms_deg']:.3f} | {100 * nom['image_rel_rms_rig']:.2f} / "
                     f"{100 * led['image_rel_rms_rig']:.2f} | {cells[0]} | {cells[1]} |")
    lines += ["", "Paired difference of the gap (LED errors − nominal rig), mean ± standard error over the pairs:", ""]
    for m in METHODS:
        if diffs[m]:
            mu, se = _mean_se(diffs[m])
            parts = [f"all {len(diffs[m])} pairs {mu:+.3f} ± {se:.3f} dB"]
            for (alpha, mm), v in sorted(by_alpha.items()):
                if mm == m:
                    a_mu, a_se = _mean_se(v)
                    parts.append(f"α {alpha:g}°: {a_mu:+.3f} ± {a_se:.3f} dB ({len(v)})")
            p_mu, p_se = _mean_se(plain[m])
            pos = sum(d > 0 for d in diffs[m])
            lines.append(f"* `{m}`: " + "; ".join(parts) + f"; larger with LED errors in {pos} of {len(diffs[m])}; "
                         f"against the nominal rig's sparse path (`psnr_gap_db`) {p_mu:+.3f} ± {p_se:.3f} dB")
    if amp:
        lines += ["", "The same image errors added to both rigs' ideal texels (loss dB = clean − with the error, "
                  "reconstructed and scored as above; Δ = LED-error rig − nominal rig): the nominal capture's "
                  "processing error field, the LED-error capture's, and 5 % RMS noise; \"own field\" = the "
                  "LED-error capture's field minus the nominal capture's, both on the nominal rig's texels. "
                  "The observed difference is the sum of \"own field\" and Δ with the LED-error field.", "",
                  "| pair | LED-error rig: mean θi ° (L1 / L2) | method | Δ nominal field dB | Δ LED-error field dB "
                  "| Δ noise dB | own field dB | observed gap difference dB |", "|---|---|---|---|---|---|---|---|"]
        parts = {m: {"amp": [], "own": [], "noise": []} for m in METHODS}
        for k, row in amp.items():
            nk = [r for r in res.values() if f"{r['material']}-a{r['alpha']:g}-s{r['seed']}" == k]
            n0, n1 = sorted(nk, key=lambda r: r["rig"] != "nominal")
            th = row["mean_theta_i_deg"]["led-errors"]
            for m in METHODS:
                dn, dl = row[m]["nominal"], row[m]["led-errors"]
                d_nf = dl["nominal_field_loss_db"] - dn["nominal_field_loss_db"]
                d_lf = dl["led_field_loss_db"] - dn["led_field_loss_db"]
                d_no = dl["noise_loss_db"] - dn["noise_loss_db"]
                own = dn["led_field_loss_db"] - dn["nominal_field_loss_db"]
                obs = n1["by_method"][m]["psnr_gap_rig_db"] - n0["by_method"][m]["psnr_gap_rig_db"]
                parts[m]["amp"].append(d_lf)
                parts[m]["own"].append(own)
                parts[m]["noise"].append(d_no)
                lines.append(f"| {k} | {th[0]:.1f} / {th[1]:.1f} | `{m}` | {d_nf:+.3f} | {d_lf:+.3f} | {d_no:+.3f} | "
                             f"{own:+.3f} | {obs:+.3f} |")
        lines.append("")
        for m in METHODS:
            if parts[m]["amp"]:
                (am, ase), (om, ose), (nm, nse) = (_mean_se(parts[m][x]) for x in ("amp", "own", "noise"))
                lines.append(f"* `{m}` ({len(parts[m]['amp'])} pairs): the rig's elevations (Δ, LED-error field) "
                             f"{am:+.3f} ± {ase:.3f} dB, the capture's own field {om:+.3f} ± {ose:.3f} dB; "
                             f"Δ with 5 % noise {nm:+.3f} ± {nse:.3f} dB")
        lines += ["", "The processing error per LED (its four slices), % of the ideal texels' mean, nominal / "
                  "LED-error capture:", "", "| pair | L1 bias % | L1 RMS % | L2 bias % | L2 RMS % |",
                  "|---|---|---|---|---|"]
        for k, row in amp.items():
            e = row["error_by_led_pct"]
            lines.append(f"| {k} | " + " | ".join(f"{e['nominal'][led][x]:+.2f} / {e['led-errors'][led][x]:+.2f}"
                                                  if x == "bias" else
                                                  f"{e['nominal'][led][x]:.2f} / {e['led-errors'][led][x]:.2f}"
                                                  for led in ("L1", "L2") for x in ("bias", "rms")) + " |")
    return "\n".join(lines)


def _stat(v) -> str:
    mu, se = _mean_se(v)
    if len(v) < 2:
        return f"{mu:+.3f} dB (1 pair)"
    return f"{mu:+.3f} ± {se:.3f} dB ({len(v)} pairs, {mu / se:+.1f} SE)" if se > 0 else f"{mu:+.3f} dB"


def table_full(work: Path) -> str:
    """The full-length pairs: one row a pair, the paired differences overall, per material and per α."""
    res = _results(work / "full")
    lines = ["Rows written by `docs/scripts/light_gap.py --full-length` (8 × 900 frames at 1280×720, "
             "`ProcessSettings()`, 16² area reference; measured light directions on both rigs; gap dB = this "
             "rig's ideal sparse path minus the processed one, `psnr_gap_rig_db`; \"vs nominal sparse\" = the "
             "difference of `psnr_gap_db`, against the nominal rig's sparse path).", "",
             "| material | α ° | seed | light angle RMS °: nominal / LED errors | θi / φi RMS ° with LED errors "
             "| texels vs ideal, rel. RMS %: nominal / LED errors | `additive` gap dB: nominal / LED errors / "
             "difference | `model` gap dB: nominal / LED errors / difference | vs nominal sparse, difference dB: "
             "`additive` / `model` |",
             "|---|---|---|---|---|---|---|---|---|"]
    groups: dict = {}  # (kind, label, method) -> paired differences

    def add(kind, label, m, v):
        groups.setdefault((kind, label, m), []).append(v)

    pairs = sorted(_pairs(res), key=lambda p: (p[0]["material"], -p[0]["alpha"], p[0]["seed"]))
    rms = []
    dagger = 0
    for nom, led in pairs:
        cells, plain = [], []
        rms += [nom["light_angle_rms_deg"], led["light_angle_rms_deg"]]
        for m in METHODS:
            g0, g1 = nom["by_method"][m]["psnr_gap_rig_db"], led["by_method"][m]["psnr_gap_rig_db"]
            p = led["by_method"][m]["psnr_gap_db"] - nom["by_method"][m]["psnr_gap_db"]
            plain.append(f"{p:+.3f}")
            cells.append(f"{g0:.2f} / {g1:.2f} / {g1 - g0:+.3f}")
            for kind, label in (("all", "all"), ("material", nom["material"]), ("alpha", f"α {nom['alpha']:g}°")):
                add(kind, label, m, g1 - g0)
            add("plain", "all", m, p)
        old_chart = any(r.get("chart_min_readable") is None for r in (nom, led))
        dagger += old_chart
        lines.append(f"| {nom['material']}{' †' if old_chart else ''} | {nom['alpha']:g} | {nom['seed']} | "
                     f"{nom['light_angle_rms_deg']:.3f} / "
                     f"{led['light_angle_rms_deg']:.3f} | {led['theta_i_rms_deg']:.3f} / {led['phi_i_rms_deg']:.3f} | "
                     f"{100 * nom['image_rel_rms_rig']:.2f} / {100 * led['image_rel_rms_rig']:.2f} | {cells[0]} | "
                     f"{cells[1]} | {' / '.join(plain)} |")
    if not pairs:
        return "\n".join(lines)
    if dagger:
        lines += ["", "† processed before chart patches readable in fewer than a quarter of the grid frames were "
                  "left out of the colour fit (`btfscan.process.chart_medians`; `docs/processing.md`)."]
    lines += ["", f"Light angle RMS over the {len(rms)} captures: {min(rms):.3f}–{max(rms):.3f}° "
              f"(≤ 0.3° in {sum(r <= 0.3 for r in rms)} of {len(rms)}).", "",
              "Paired difference of the gap (LED errors − nominal rig), mean ± standard error over the pairs "
              "(and the mean in standard errors):", ""]
    for m in METHODS:
        d = groups[("all", "all", m)]
        parts = [f"all {_stat(d)}, larger with LED errors in {sum(x > 0 for x in d)} of {len(d)}"]
        for kind in ("material", "alpha"):
            parts += [f"{label} {_stat(v)}" for (k, label, mm), v in sorted(groups.items()) if k == kind and mm == m]
        parts.append(f"against the nominal rig's sparse path {_stat(groups[('plain', 'all', m)])}")
        lines.append(f"* `{m}`: " + "; ".join(parts))
    lines += _swap_table(work / "full", pairs)
    times = [r["times"][x] for r in res.values() for x in ("simulate_s", "process_s", "end_to_end_s")]
    n = len(res)
    lines += ["", f"Per capture, mean over {n}: simulate {np.mean(times[0::3]):.0f} s, process "
              f"{np.mean(times[1::3]):.0f} s, end to end (both methods) {np.mean(times[2::3]):.0f} s (a shared 2-core "
              "machine)."]
    return "\n".join(lines)


def _swap_table(work: Path, pairs) -> list[str]:
    """The ``swap`` step's table: the gap difference split into the rigs' geometry and what is left."""
    f = work / "swap.json"
    sw = json.loads(f.read_text()) if f.exists() else {}
    lines = ["", "Each capture's processing errors (its labels' errors and its texels' error field) on the other rig "
             "of its pair (`swap --work DIR/full`; `additive`, dB): \"geometry\" = what the other rig's directions "
             "make of the same errors, \"left\" = the gap difference minus it, once with each capture's errors, "
             "and their mean; \"gains out\" = each capture's gap with its global colour and exposure error taken "
             "out (one gain a colour channel); \"one matrix\" = both captures' images with the pair's mean colour "
             "matrix instead of their own (where the results record them).", "",
             "| pair | gap: nominal / LED errors | nominal errors on the LED rig | LED errors on the nominal rig | "
             "geometry | left | left, mean | gains out: gap nominal / LED errors / difference | colour gains R, G, B: "
             "nominal / LED errors | one matrix: gap nominal / LED errors / difference |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    left: dict = {}
    geo, gains_out, one_matrix = [], [], []
    for nom, led in pairs:
        k = f"{nom['material']}-a{nom['alpha']:g}-s{nom['seed']}"
        if k not in sw:
            continue
        g0, g1 = nom["by_method"]["additive"]["psnr_gap_rig_db"], led["by_method"]["additive"]["psnr_gap_rig_db"]
        n_on_l = sw[k]["additive"]["nominal_errors_on_led-errors_rig_db"]
        l_on_n = sw[k]["additive"]["led-errors_errors_on_nominal_rig_db"]
        geo1, geo2 = n_on_l - g0, g1 - l_on_n
        mean = (g1 - g0 - geo1 + g1 - g0 - geo2) / 2
        geo.append((geo1 + geo2) / 2)
        for label in ("all", nom["material"], f"α {nom['alpha']:g}°", f"{nom['material']} α {nom['alpha']:g}°"):
            left.setdefault(label, []).append(mean)
        h0, h1 = (sw[k]["additive"][f"{r}_gap_gains_removed_db"] for r in RIGS)
        gains_out.append(h1 - h0)
        cg = " / ".join(", ".join(f"{x:.3f}" for x in sw[k]["additive"][f"{r}_channel_gains"]) for r in RIGS)
        mm = "–"
        if "led-errors_gap_mean_colour_matrix_db" in sw[k]["additive"]:
            m0, m1 = (sw[k]["additive"][f"{r}_gap_mean_colour_matrix_db"] for r in RIGS)
            one_matrix.append(m1 - m0)
            mm = f"{m0:.3f} / {m1:.3f} / {m1 - m0:+.3f}"
        lines.append(f"| {k} | {g0:.3f} / {g1:.3f} | {n_on_l:.3f} | {l_on_n:.3f} | {geo1:+.3f} / {geo2:+.3f} | "
                     f"{g1 - g0 - geo1:+.3f} / {g1 - g0 - geo2:+.3f} | {mean:+.3f} | {h0:.3f} / {h1:.3f} / "
                     f"{h1 - h0:+.3f} | {cg} | {mm} |")
    if not geo:
        return []
    lines += ["", f"* geometry (mean of both ways) {_stat(geo)}; left: " +
              "; ".join(f"{label} {_stat(v)}" for label, v in left.items()),
              f"* the gap difference with each capture's colour gains taken out: {_stat(gains_out)}"]
    if one_matrix:
        lines.append(f"* the gap difference with one colour matrix for both captures: {_stat(one_matrix)}")
    return lines


def cmd_table(a) -> None:
    body = table_full(Path(a.work)) if a.full_length else table(Path(a.work))
    print(body)
    if a.docs:
        from btfscan.io import write_markdown_block

        start, end = (FULL_START, FULL_END) if a.full_length else (START, END)
        write_markdown_block(a.docs, body, start=start, end=end)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    for name in ("run", "amplify", "swap", "table"):
        q = sub.add_parser(name)
        q.add_argument("--work", required=True, help="folder of the captures' results (kept between calls)")
        if name == "run":
            q.add_argument("--materials", nargs="+", default=list(MATERIALS))
            q.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
            q.add_argument("--alphas", nargs="+", type=float, default=[90.0, 45.0],
                           help="arm offsets; the first for every material, the others for --extra-alpha-materials")
            q.add_argument("--extra-alpha-materials", nargs="+", default=["wood01"])
            q.add_argument("--pairs", nargs="+", type=_pair_arg, metavar="MATERIAL:ALPHA:SEED",
                           help="these pairs, in this order, instead of the ones above")
        if name in ("run", "table"):
            q.add_argument("--full-length", action="store_true",
                           help="8 × 900 frames at 1280×720 and the default processing; results under DIR/full/")
        if name == "table":
            q.add_argument("--docs", help="write the tables into this page (e.g. docs/lights.md)")
    a = p.parse_args(argv)
    {"run": cmd_run, "amplify": cmd_amplify, "swap": cmd_swap, "table": cmd_table}[a.cmd](a)


if __name__ == "__main__":
    main()
