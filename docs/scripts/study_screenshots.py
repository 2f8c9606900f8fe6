"""The screenshots of ``docs/study.md``: the study's instruction, trial and results pages in headless chromium.

    .venv/bin/python docs/scripts/study_screenshots.py            # writes docs/img/study-*.png
    .venv/bin/python docs/scripts/study_screenshots.py --out DIR  # elsewhere

Makes the worked example's study (fabric38 at 32×32 texels: the reference against the sparse
slices reconstructed with ``additive`` and with ``model``, two scenes, 256-pixel stimuli), serves it,
photographs the instruction page and the first trial, lets twenty simulated participants answer
through the answers API (preferring the test rendering with the paper's shares as probabilities, 0.37
for ``additive`` and 0.38 for ``model``, seeded per participant and trial) and photographs the results page. Needs Debian's chromium
(``make browser``) and Playwright; uses the public API only; a few minutes on two cores.
"""

from __future__ import annotations

import argparse
import json
import random
import tempfile
import urllib.request
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--no-first-run", "--disable-background-networking", "--disable-sync",
                 "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _post(url: str, body: dict) -> dict:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers={"content-type": "application/json"})
    with urllib.request.urlopen(req) as r:
        return json.loads(r.read())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "img")
    args = ap.parse_args()

    from playwright.sync_api import sync_playwright

    from btfscan.materials import write_reference
    from btfscan.reconstruct import reconstruct
    from btfscan.simulate import sparse_slices
    from btfscan.web import create_study, load_study, running, study_app

    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        write_reference("fabric38", t / "ref.zarr", size=32)
        sparse_slices("fabric38", t / "slices.zarr", size=32)
        for method in ("additive", "model"):
            reconstruct(t / "slices.zarr", t / f"sparse-{method}.zarr", method=method)
        study = load_study(create_study([(t / "ref.zarr", t / "sparse-additive.zarr"),
                                         (t / "ref.zarr", t / "sparse-model.zarr")], t / "study", size=256))
        with running(study_app(study)) as url, sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1100, "height": 640})
            page.goto(url)
            page.wait_for_selector("#intro:not([hidden])")
            page.fill("#participant", "p01")
            page.screenshot(path=str(args.out / "study-instructions.png"))
            page.click("#start")
            page.wait_for_function("document.body.dataset.ready !== undefined")
            page.mouse.move(2, 2)
            page.screenshot(path=str(args.out / "study-trial.png"))
            for i in range(2, 22):
                plan = _post(url + "api/participants", {"participant": f"p{i:02d}"})
                for shown in plan["trials"]:
                    trial = study.trial(shown["trial"])
                    rng = random.Random(f"p{i:02d}/{trial.id}")  # the same answers whatever the order
                    wants_test = rng.random() < (0.37 if trial.condition == "sparse-additive" else 0.38)
                    test_side = "left" if shown["left"].endswith(trial.test) else "right"
                    other = "right" if test_side == "left" else "left"
                    _post(url + "api/answers", {"participant": f"p{i:02d}", "trial": shown["trial"],
                                                "choice": test_side if wants_test else other,
                                                "response_ms": rng.uniform(800, 4000)})
            results = browser.new_page(viewport={"width": 1280, "height": 300})
            results.goto(url + "results")
            results.screenshot(path=str(args.out / "study-results.png"))
            browser.close()
    for name in ("instructions", "trial", "results"):
        print(args.out / f"study-{name}.png")


if __name__ == "__main__":
    main()
