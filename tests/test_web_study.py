"""The 2AFC realism study (paper §V, docs/study.md): stimuli, a participant's session in chromium, the
answers in SQLite against a direct computation, a killed server, refused requests and a burst of them."""

from __future__ import annotations

import http.client
import json
import logging
import math
import os
import signal
import sqlite3
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from btfscan import BtfscanError
from btfscan.colour import srgb_encode
from btfscan.geometry import btf_directions
from btfscan.render import SCENE_PRESETS, render
from btfscan.web import (
    STUDY_QUESTION,
    Study,
    Trial,
    binomial_summary,
    create_study,
    load_study,
    participant_plan,
    running,
    study_app,
    study_results,
)

SIZE = 64
SCENES = ("sphere-point", "plane-point")
ROOT = Path(__file__).resolve().parents[1]


def _lambertian(albedo: np.ndarray) -> np.ndarray:
    """A Lambertian BTF on the UTIA 81×81 directions: albedo (H, W, 3) × cos θi."""
    cos = np.cos(np.radians(btf_directions()[:, 0])).astype(np.float32)
    return cos[:, None, None, None] * albedo[None].astype(np.float32)


@pytest.fixture(scope="module")
def btfs(tmp_path_factory, write_btf):
    """(reference, test): an 8×8-texel checker of albedo 0.3 / 0.7, and its flat mean 0.5."""
    d = tmp_path_factory.mktemp("btfs")
    checker = np.where((np.indices((8, 8)).sum(0) // 2) % 2 == 0, 0.3, 0.7)[..., None].repeat(3, -1)
    ref = write_btf(d / "checker.zarr", _lambertian(checker), pixel_pitch_mm=2.0,
                    provenance={"material": "checker"})
    test = write_btf(d / "flat.zarr", _lambertian(np.full((8, 8, 3), 0.5)), pixel_pitch_mm=2.0)
    return ref, test


@pytest.fixture(scope="module")
def study_dir(btfs, tmp_path_factory) -> Path:
    """Two pairs (the flat test, and the reference against itself) × two scenes: four trials."""
    ref, test = btfs
    return create_study([(ref, test), (ref, ref, "same")], tmp_path_factory.mktemp("study") / "st",
                        scenes=SCENES, size=SIZE)


def _fresh(study_dir: Path, tmp_path: Path) -> Path:
    """A copy of the study without answers."""
    import shutil

    return Path(shutil.copytree(study_dir, tmp_path / "st", ignore=shutil.ignore_patterns("answers.sqlite*")))


def _png(path: Path) -> np.ndarray:
    im = Image.open(path)
    assert im.mode == "RGB"
    return np.asarray(im)


# --- creating a study ------------------------------------------------------------------------------

def test_create_study_renders_both_btfs_in_the_same_scene(study_dir, btfs):
    st = load_study(study_dir)
    doc = json.loads((study_dir / "study.json").read_text())
    assert doc["question"] == STUDY_QUESTION == st.question
    assert [(t.material, t.condition, t.scene) for t in st.trials] == [
        ("checker", "flat", "sphere-point"), ("checker", "flat", "plane-point"),
        ("checker", "same", "sphere-point"), ("checker", "same", "plane-point")]
    assert len({t.id for t in st.trials}) == 4 and len(st.stimuli) == 8
    ref, test = btfs
    for t in st.trials:
        a, b = _png(study_dir / "stimuli" / t.ref), _png(study_dir / "stimuli" / t.test)
        assert a.shape == b.shape == (SIZE, SIZE, 3)
        # the reference image is the renderer's picture of the reference in that scene, in sRGB
        from dataclasses import replace

        scene = replace(SCENE_PRESETS[t.scene](), width=SIZE, height=SIZE)
        for img, btf in ((a, ref), (b, ref if t.condition == "same" else test)):
            want = np.round(srgb_encode(render(btf, scene)) * 255).astype(int)
            assert np.abs(img.astype(int) - want).max() <= 1
        # the same scene: the object covers the same pixels in both images
        assert np.array_equal(a.sum(-1) > 0, b.sum(-1) > 0) and (a.sum(-1) > 0).mean() > 0.2
        if t.condition == "same":
            assert np.array_equal(a, b)
        else:  # a checker against its flat mean
            assert np.abs(a.astype(int) - b.astype(int)).max() > 20
        # stimulus names do not tell the reference from the test
        assert "ref" not in t.ref + t.test and "test" not in t.ref + t.test


def test_create_study_refuses_existing_output_and_bad_options(study_dir, btfs, tmp_path):
    ref, test = btfs
    with pytest.raises(BtfscanError, match="st: exists"):
        create_study([(ref, test)], study_dir, scenes=SCENES[:1], size=16)
    with pytest.raises(BtfscanError, match="--size"):
        create_study([(ref, test)], tmp_path / "x", size=4)
    with pytest.raises(BtfscanError, match="none.zarr"):
        create_study([(ref, tmp_path / "none.zarr")], tmp_path / "x", size=16)
    assert not (tmp_path / "x").exists() and not (tmp_path / "x.partial").exists()


def test_participant_plan_is_a_seeded_permutation():
    st = Study(Path("."), "abc", "q?", 16, tuple(Trial(f"t{i:02d}", "m", "c", "s", "a.png", "b.png") for i in range(40)))
    seed, order, sides = participant_plan(st, "p1")
    assert sorted(order) == [t.id for t in st.trials] and order != sorted(order)
    assert participant_plan(st, "p1") == (seed, order, sides)  # a returning participant: the same plan
    assert participant_plan(st, "p2")[1] != order
    assert 10 <= sides.count("left") <= 30  # both placements (a fair coin: 40 draws within ±10)


def test_binomial_summary_against_formulas():
    """Wilson's interval by its formula, the exact two-sided p-value by summing the binomial pmf."""
    z = 1.959963984540054
    for k, n in ((37, 100), (3, 8), (0, 5), (12, 12), (50, 100)):
        s = binomial_summary(k, n)
        p = k / n
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
        assert s["ci_low"] == pytest.approx(max(0.0, centre - half), abs=1e-9)
        assert s["ci_high"] == pytest.approx(min(1.0, centre + half), abs=1e-9)
        pmf = [math.comb(n, i) / 2**n for i in range(n + 1)]
        pval = min(1.0, sum(q for q in pmf if q <= pmf[k] * (1 + 1e-7)))
        assert s["p_value"] == pytest.approx(pval, rel=1e-9)
        assert s["differs"] == (pval < 0.05)
    assert binomial_summary(0, 0)["share"] is None


# --- a session in the browser ----------------------------------------------------------------------

def _post(url: str, body: object, *, raw: bytes | None = None, headers: dict | None = None) -> tuple[int, dict]:
    data = raw if raw is not None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, headers={"content-type": "application/json", **(headers or {})},
                                 method="POST")
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        text = e.read()
        try:
            return e.code, json.loads(text)
        except ValueError:
            return e.code, {"error": text.decode(errors="replace")}


def _direct_results(db: Path) -> dict[tuple[str, str], tuple[int, int, float, float, float]]:
    """(material, condition) -> (k, n, Wilson low, high, p): straight from the database with scipy."""
    from scipy.stats import binomtest

    con = sqlite3.connect(db)
    rows = con.execute("SELECT material, condition, sum(chose_test), count(*) FROM answers "
                       "GROUP BY material, condition").fetchall()
    con.close()
    out = {}
    for m, c, k, n in rows:
        r = binomtest(k, n)
        ci = r.proportion_ci(method="wilson")
        out[(m, c)] = (k, n, ci.low, ci.high, r.pvalue)
    return out


def _answer_in_page(page, how: str, side: str) -> tuple[str, str, str]:
    """Answer the trial on screen by 'click' or 'key'; (trial, left image, right image) it showed."""
    page.wait_for_function("document.body.dataset.ready !== undefined")
    trial = page.get_attribute("#trial", "data-trial")
    left, right = page.get_attribute("#left-img", "src"), page.get_attribute("#right-img", "src")
    acks = page.evaluate("window.studyAcks.length")
    if how == "click":
        page.click(f"#{side}")
    else:
        page.keyboard.press("ArrowLeft" if side == "left" else "ArrowRight")
    page.wait_for_function(f"window.studyAcks.length > {acks}")
    return trial, left, right


def test_a_session_in_the_browser_records_every_answer(study_dir, tmp_path, page):
    sd = _fresh(study_dir, tmp_path)
    st = load_study(sd)
    with running(study_app(st)) as url:
        page.goto(url)
        page.wait_for_selector("#intro:not([hidden])")
        assert page.inner_text("#n-trials") == "4"
        page.fill("#participant", "p01")
        page.click("#start")
        shown = []
        for how, side in (("click", "left"), ("key", "right"), ("click", "right"), ("key", "left")):
            shown.append((*_answer_in_page(page, how, side), side))
        page.wait_for_selector("#done:not([hidden])")
        assert page.evaluate("window.studyAcks") == [s[0] for s in shown]
        # a second participant through the API, always choosing the test image
        status, plan = _post(url + "api/participants", {"participant": "p02"})
        assert status == 200 and plan["total"] == plan["answered"] + len(plan["trials"]) == 4
        for t in plan["trials"]:
            trial = st.trial(t["trial"])
            side = "left" if t["left"].endswith(trial.test) else "right"
            assert _post(url + "api/answers", {"participant": "p02", "trial": t["trial"], "choice": side})[0] == 200
        page.goto(url + "results")
        table = page.inner_text("#results")
        api = json.loads(urllib.request.urlopen(url + "api/results").read())["results"]
    con = sqlite3.connect(sd / "answers.sqlite")
    rows = {r[0]: r[1:] for r in con.execute(
        "SELECT trial, choice, test_side, chose_test, response_ms FROM answers WHERE participant='p01'")}
    order = json.loads(con.execute("SELECT trial_order FROM participants WHERE participant='p01'").fetchone()[0])
    con.close()
    assert order == participant_plan(st, "p01")[1] == [s[0] for s in shown]  # in the participant's order
    assert len(rows) == 4
    for trial, left, right, side in shown:
        choice, test_side, chose_test, ms = rows[trial]
        t = st.trial(trial)
        assert choice == side and ms is not None and ms >= 0
        assert test_side == ("left" if left.endswith(t.test) else "right")  # what the page showed
        assert {left.rsplit("/", 1)[1], right.rsplit("/", 1)[1]} == {t.ref, t.test}
        assert chose_test == ((left if side == "left" else right).endswith(t.test))
    # the results: the library, the JSON API, the page and a direct computation agree
    direct = _direct_results(sd / "answers.sqlite")
    lib = study_results(sd)
    assert lib == api and len(lib) == 2
    for r in lib:
        k, n, lo, hi, p = direct[(r["material"], r["condition"])]
        assert (r["k"], r["n"], r["participants"]) == (k, n, 2) and n == 4
        assert r["ci_low"] == pytest.approx(lo) and r["ci_high"] == pytest.approx(hi)
        assert r["p_value"] == pytest.approx(p)
        assert f"{100 * k / n:.1f} %" in table and f"{100 * lo:.1f} %" in table


# --- a killed server -------------------------------------------------------------------------------

def _serve(sd: Path, port: int) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-m", "btfscan", "study", "serve", str(sd), "--port", str(port),
                             "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=ROOT)
    url = proc.stdout.readline().strip()
    assert url.startswith("http://127.0.0.1:"), (url, proc.stderr.read() if proc.poll() is not None else "")
    return proc, url


def test_killed_server_loses_no_acknowledged_answer(study_dir, tmp_path, page):
    sd = _fresh(study_dir, tmp_path)
    db = sd / "answers.sqlite"
    proc, url = _serve(sd, 0)
    port = int(url.rstrip("/").rsplit(":", 1)[1])
    page.context.set_default_timeout(120_000)  # a server starting on a loaded machine takes its time
    try:
        page.goto(url)
        page.fill("#participant", "p07")
        page.click("#start")
        _answer_in_page(page, "click", "left")
        _answer_in_page(page, "key", "right")
        acked = page.evaluate("window.studyAcks")
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        con = sqlite3.connect(db)
        stored = [r[0] for r in con.execute("SELECT trial FROM answers WHERE participant='p07' ORDER BY position")]
        con.close()
        assert stored == acked and len(acked) == 2
        # an answer given while the server is down waits in the page and goes in once it is back
        page.wait_for_function("document.body.dataset.ready !== undefined")
        pending = page.get_attribute("#trial", "data-trial")
        page.keyboard.press("ArrowLeft")
        page.wait_for_selector("#status:has-text('Saving')")
        proc, url2 = _serve(sd, port)
        assert url2 == url
        page.wait_for_function("window.studyAcks.length === 3")
        assert page.evaluate("window.studyAcks")[2] == pending
        # a closed browser resumes where the participant was: a new page, the same id
        other = page.context.new_page()
        other.goto(url)
        other.wait_for_selector("#intro:not([hidden])")
        assert other.input_value("#participant") == "p07"  # remembered by the browser
        other.click("#start")
        other.wait_for_selector("#trial:not([hidden])")
        assert other.inner_text("#progress") == "Trial 4 of 4"
        last = other.get_attribute("#trial", "data-trial")
        assert last not in acked + [pending]
        other.close()
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C: the server stops and closes the database
        code = proc.wait(120)
    assert code == 0, proc.stderr.read()
    assert not Path(str(db) + "-wal").exists() or os.path.getsize(str(db) + "-wal") == 0
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert con.execute("SELECT count(*) FROM answers").fetchone()[0] == 3
    con.close()


# --- refused requests and a burst ------------------------------------------------------------------

def _get_raw(url: str, path: str) -> tuple[int, bytes]:
    host, port = url.split("//")[1].rstrip("/").split(":")
    c = http.client.HTTPConnection(host, int(port), timeout=30)
    c.putrequest("GET", path, skip_accept_encoding=True)  # the path exactly as written, no normalising
    c.endheaders()
    r = c.getresponse()
    body = r.read()
    c.close()
    return r.status, body


TRAVERSALS = [
    "/static/../study.json", "/static/..%2Fstudy.json", "/static/%2e%2e/study.json", "/static/%2E%2E%2Fstudy.json",
    "/static/..%5Cstudy.json", "/stimuli/../study.json", "/stimuli/..%2F..%2Fstudy.json",
    "/stimuli/%2e%2e%2fanswers.sqlite", "/stimuli/", "/static/", "/stimuli", "/study.json", "/answers.sqlite",
    "/static/study.html", "/static/../../etc/passwd", "//etc/passwd", "/static/%00study.js",
    "/stimuli/0000000000000000.png",
]


def test_server_refuses_traversal_malformed_oversized_and_replayed(study_dir, tmp_path, caplog):
    sd = _fresh(study_dir, tmp_path)
    st = load_study(sd)
    secret = (sd / "study.json").read_bytes()[:60]
    caplog.set_level(logging.WARNING, logger="btfscan.web.study")
    with running(study_app(st)) as url:
        assert _get_raw(url, "/static/study.js")[0] == 200
        assert _get_raw(url, "/stimuli/" + st.trials[0].ref)[0] == 200
        for path in TRAVERSALS:
            status, body = _get_raw(url, path)
            assert 400 <= status < 500, path
            assert secret not in body and b"SQLite" not in body, path
        ans = url + "api/answers"
        assert _post(url + "api/participants", {"participant": "p1"})[0] == 200
        ok = {"participant": "p1", "trial": st.trials[0].id, "choice": "left"}
        refused = [
            (_post(ans, None, raw=b'{"participant": "p1", "trial": '), 400),  # malformed JSON
            (_post(ans, None, raw=b"\xff\xfe"), 400),
            (_post(ans, [1, 2]), 400),
            (_post(ans, {**ok, "choice": "middle"}), 422),
            (_post(ans, {**ok, "choice": 1}), 422),
            (_post(ans, {**ok, "trial": "t999"}), 422),  # unknown trial
            (_post(ans, {**ok, "extra": 1}), 422),
            (_post(ans, {**ok, "response_ms": -5}), 422),
            (_post(ans, {**ok, "participant": "../x"}), 422),
            (_post(ans, {**ok, "participant": "nobody"}), 404),  # never started
            (_post(ans, None, raw=json.dumps({**ok, "pad": "x" * 10_000}).encode()), 413),  # oversized
            (_post(url + "api/participants", {"participant": "x" * 65}), 422),
            (_post(ans, ok, headers={"origin": "http://evil.example"}), 403),  # another site, through a browser
        ]
        for (status, body), want in refused:
            assert status == want, body
        assert _post(ans, ok)[0] == 200
        status, body = _post(ans, {**ok, "choice": "right"})  # replayed: the first answer stands
        assert status == 409 and "already" in body["error"]
    con = sqlite3.connect(sd / "answers.sqlite")
    assert con.execute("SELECT participant, trial, choice FROM answers").fetchall() == [("p1", ok["trial"], "left")]
    con.close()
    logged = [r.getMessage() for r in caplog.records if r.name == "btfscan.web.study"]
    assert len(logged) == len(TRAVERSALS) + len(refused) + 1  # every refusal, none of the answers taken
    assert any("413" in m for m in logged) and any("409" in m and "already" in m for m in logged)
    assert any("/static/../study.json" in m for m in logged)


def test_a_burst_of_concurrent_requests_is_served(study_dir, tmp_path):
    sd = _fresh(study_dir, tmp_path)
    st = load_study(sd)
    n = 60
    with running(study_app(st)) as url:
        barrier = threading.Barrier(n)
        results: list[object] = [None] * n

        def participant(i: int) -> None:
            try:
                barrier.wait(120)
                s1, plan = _post(url + "api/participants", {"participant": f"b{i:02d}"})
                t = plan["trials"][0]
                with urllib.request.urlopen(url + t["left"].lstrip("/"), timeout=30) as r:
                    png = r.status == 200 and r.read()[:4] == b"\x89PNG"
                s2, _ = _post(url + "api/answers", {"participant": f"b{i:02d}", "trial": t["trial"],
                                                   "choice": "right"})
                results[i] = (s1, png, s2)
            except Exception as exc:  # noqa: BLE001 - reported below
                results[i] = exc

        threads = [threading.Thread(target=participant, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    assert results == [(200, True, 200)] * n, [r for r in results if r != (200, True, 200)][:3]
    con = sqlite3.connect(sd / "answers.sqlite")
    assert con.execute("SELECT count(DISTINCT participant) FROM answers").fetchone()[0] == n
    con.close()


# --- the command line and its errors ---------------------------------------------------------------

def test_cli_create_results_and_errors(btfs, tmp_path, run_cli, capsys):
    ref, test = btfs
    out = tmp_path / "cli-st"
    argv = ["study", "create", "--pair", str(ref), str(test), "flat", "--out", str(out), "--scenes", "plane-point",
            "--size", "16", "--quiet"]
    assert run_cli(argv) == 0
    io = capsys.readouterr()
    assert io.out.strip() == str(out) and io.err == ""
    assert [t.condition for t in load_study(out).trials] == ["flat"]
    assert run_cli(argv) == 1 and "exists" in capsys.readouterr().err
    assert run_cli(argv + ["--force"]) == 0
    capsys.readouterr()
    assert run_cli(["study", "create", "--pair", str(ref), "--out", str(tmp_path / "y")]) == 2
    capsys.readouterr()
    js = tmp_path / "r.json"
    assert run_cli(["study", "results", str(out), "--json", str(js)]) == 0
    io = capsys.readouterr()
    assert "prefer test" in io.out and io.out.strip().endswith(str(js))
    doc = json.loads(js.read_text())
    assert doc["results"][0]["n"] == 0 and doc["results"][0]["condition"] == "flat"
    assert run_cli(["study", "results", str(out), "--json", str(js)]) == 1  # exists, no --force
    capsys.readouterr()


def _break_json(sd: Path) -> str:
    (sd / "study.json").write_text('{"format": "btfscan-study", ')
    return "study.json"


def _missing_stimulus(sd: Path) -> str:
    name = load_study(sd).trials[1].test
    (sd / "stimuli" / name).unlink()
    return name


def _wrong_format(sd: Path) -> str:
    doc = json.loads((sd / "study.json").read_text())
    doc["format"] = "something-else"
    (sd / "study.json").write_text(json.dumps(doc))
    return "'format'"


def _no_study_json(sd: Path) -> str:
    (sd / "study.json").unlink()
    return "study.json"


def _foreign_answers(sd: Path) -> str:
    doc = json.loads((sd / "study.json").read_text())
    doc["id"] = "0" * 32
    other = sd.parent / "other"
    other.mkdir()
    (other / "stimuli").mkdir()
    for t in doc["trials"]:
        for role in ("ref", "test"):
            (other / "stimuli" / t[role]).write_bytes((sd / "stimuli" / t[role]).read_bytes())
    (other / "study.json").write_text(json.dumps(doc))
    study_app(load_study(other))  # creates its answers database
    (sd / "answers.sqlite").write_bytes((other / "answers.sqlite").read_bytes())
    return "answers.sqlite"


@pytest.mark.parametrize("code, breaker", [
    ("study-missing", _no_study_json), ("study-json", _break_json), ("study-format", _wrong_format),
    ("study-stimulus-missing", _missing_stimulus), ("study-answers-foreign", _foreign_answers),
])
def test_study_errors_name_the_culprit(code, breaker, study_dir, tmp_path, run_cli, capsys):
    sd = _fresh(study_dir, tmp_path)
    culprit = breaker(sd)
    for argv in (["study", "results", str(sd)], ["study", "serve", str(sd), "--port", "0"]):
        assert run_cli(argv) == 1
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and culprit in err and "Traceback" not in err, err
    headings = (ROOT / "docs" / "errors.md").read_text(encoding="utf-8")
    assert f"### `{code}`" in headings


def test_create_refuses_to_replace_a_study_with_answers(study_dir, btfs, tmp_path, run_cli, capsys):
    sd = _fresh(study_dir, tmp_path)
    with running(study_app(sd)) as url:
        _post(url + "api/participants", {"participant": "p1"})
        assert _post(url + "api/answers", {"participant": "p1", "trial": "t001", "choice": "left"})[0] == 200
    ref, test = btfs
    assert run_cli(["study", "create", "--pair", str(ref), str(test), "--out", str(sd), "--force",
                    "--size", "16"]) == 1
    err = capsys.readouterr().err
    assert "answers.sqlite" in err and "holds 1 answer;" in err
    assert (sd / "answers.sqlite").exists()
    assert "### `study-has-answers`" in (ROOT / "docs" / "errors.md").read_text(encoding="utf-8")


# --- fuzzing: the study file and the answers API -------------------------------------------------

def test_load_study_raises_only_btfscan_errors(study_dir, tmp_path_factory):
    """Mutated study.json files (fields set, deleted, added; bytes damaged): read or refused, never a crash."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as hst

    from tests import fuzz

    sd = _fresh(study_dir, tmp_path_factory.mktemp("fuzz-study"))
    text = (study_dir / "study.json").read_bytes()
    tree = json.loads(text)
    outcomes = {"read": 0, "refused": 0}

    @settings(max_examples=60, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(hst.data())
    def case(data):
        if data.draw(hst.booleans(), label="bytes"):
            (sd / "study.json").write_bytes(fuzz.mutate_bytes(data, text))
        else:
            (sd / "study.json").write_text(json.dumps(fuzz.mutate_tree(data, tree)))
        try:
            st = load_study(sd)
            study_results(st)
            outcomes["read"] += 1
        except BtfscanError:
            outcomes["refused"] += 1

    case()
    assert outcomes["refused"] > 10 and sum(outcomes.values()) == 60


def test_answers_api_refuses_any_malformed_body_with_a_4xx(study_dir, tmp_path):
    """Random JSON values and mutated answers: 200 only for a valid new answer, else 4xx; never a 5xx."""
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as hst

    from tests import fuzz

    sd = _fresh(study_dir, tmp_path)
    st = load_study(sd)
    json_values = hst.recursive(hst.none() | hst.booleans() | hst.integers() | hst.floats() | hst.text(max_size=8),
                                lambda c: hst.lists(c, max_size=3) | hst.dictionaries(hst.text(max_size=10), c,
                                                                                      max_size=4), max_leaves=8)
    statuses: list[int] = []
    with running(study_app(st)) as url:
        assert _post(url + "api/participants", {"participant": "p1"})[0] == 200
        good = {"participant": "p1", "trial": st.trials[0].id, "choice": "left", "response_ms": 900}

        @settings(max_examples=60, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(hst.data())
        def case(data):
            how = data.draw(hst.sampled_from(["value", "tree", "bytes"]), label="how")
            if how == "value":
                raw = json.dumps(data.draw(json_values, label="body")).encode()
            elif how == "tree":
                raw = json.dumps(fuzz.mutate_tree(data, good)).encode()
            else:
                raw = fuzz.mutate_bytes(data, json.dumps(good).encode())
            status, _ = _post(url + "api/answers", None, raw=raw)
            assert status == 200 or 400 <= status < 500, (status, raw)
            statuses.append(status)

        case()
    con = sqlite3.connect(sd / "answers.sqlite")
    n = con.execute("SELECT count(*) FROM answers").fetchone()[0]
    con.close()
    assert statuses.count(200) == n <= len(st.trials) and len(set(statuses)) >= 3
