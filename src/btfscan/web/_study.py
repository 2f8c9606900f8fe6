"""The paper's two-alternative forced-choice realism study (paper §V): its stimuli, its answers, its results.

A study folder (``btfscan study create``, ``docs/study.md``) holds ``study.json`` (the question, the
pairs of BTFs and one trial per pair and scene), ``stimuli/`` (two sRGB PNG renderings per trial, of
the same scene: the reference BTF and the test BTF, under names that do not tell which is which) and,
once served, ``answers.sqlite`` (SQLite in WAL mode, one row per answer, committed as it is given).

Each participant sees every trial once, in an order and with a left/right placement drawn from a seed
derived from the study's id and the participant's id (so a participant who comes back gets the same
order, and both are recorded). The results are, per material and condition, the share of answers that
prefer the test rendering over the reference with a 95 % Wilson interval and an exact two-sided
binomial test against 50 % (the paper reports 37 % and 38 %).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import re
import sqlite3
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from btfscan._errors import BtfscanError, UsageError

#: The question of the paper's study (paper §V).
STUDY_QUESTION = "Which of the two renderings looks more realistic?"
#: The scenes a study renders by default: one shape and lighting per trial (``docs/rendering.md``).
DEFAULT_SCENES = ("sphere-point", "cloth-studio")
STUDY_FILE = "study.json"
STUDY_FORMAT = "btfscan-study"
STUDY_FORMAT_VERSION = 1
#: The sidecar that marks a study folder as btfscan's (``docs/conventions.md``, "Outputs").
STUDY_SIDECAR = "btfscan-study.json"
ANSWERS_FILE = "answers.sqlite"
STIMULI_DIR = "stimuli"
CHOICES = ("left", "right")
#: A participant id: letters, digits, ``_ . -``, 1 to 64 characters, starting with a letter or digit.
PARTICIPANT_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")
_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+\-]{0,63}")
_STIMULUS_RE = re.compile(r"[0-9a-f]{16}\.png")


@dataclass(frozen=True)
class StudyPair:
    """Two BTFs compared in a study: the reference and the test, named by material and condition."""

    ref: str
    test: str
    material: str
    condition: str


@dataclass(frozen=True)
class Trial:
    """One trial: the two stimuli (file names under ``stimuli/``) of one pair in one scene."""

    id: str
    material: str
    condition: str
    scene: str
    ref: str
    test: str


@dataclass(frozen=True)
class Study:
    """A study folder read by :func:`load_study`."""

    path: Path
    id: str
    question: str
    size: int
    trials: tuple[Trial, ...]

    @property
    def answers_path(self) -> Path:
        return self.path / ANSWERS_FILE

    def trial(self, trial_id: str) -> Trial | None:
        return self._by_id.get(trial_id)

    @property
    def _by_id(self) -> dict[str, Trial]:
        cached = self.__dict__.get("_index")
        if cached is None:
            cached = {t.id: t for t in self.trials}
            object.__setattr__(self, "_index", cached)
        return cached

    @property
    def stimuli(self) -> frozenset[str]:
        """The file names under ``stimuli/`` the study shows (the only ones the server sends)."""
        return frozenset(n for t in self.trials for n in (t.ref, t.test))


# --- naming ----------------------------------------------------------------------------------------

def _stem(path: str | os.PathLike) -> str:
    name = Path(os.fspath(path).rstrip("/")).name
    for ext in (".zarr", ".btf"):
        if name.lower().endswith(ext):
            name = name[: -len(ext)]
    return name or "btf"


def _provenance_material(path: str | os.PathLike) -> str | None:
    from btfscan.io import open_imageset

    prov = open_imageset(path, kind="btf").attrs.get("provenance") or {}
    m = prov.get("material") if isinstance(prov, dict) else None
    return m if isinstance(m, str) and m else None


def _check_name(value: str, what: str) -> str:
    if not _NAME_RE.fullmatch(value):
        raise UsageError(f"{what}: {value!r} is not a usable name; expected 1 to 64 letters, digits or _ . + - "
                         "(starting with a letter or digit)")
    return value


def study_pair(ref: str | os.PathLike, test: str | os.PathLike, *, condition: str | None = None,
               material: str | None = None) -> StudyPair:
    """A :class:`StudyPair`; the material defaults to the reference store's provenance material (else its
    file name), the condition to the test store's file name (``sparse-additive.zarr`` → ``sparse-additive``).

    Opens both stores (a missing or foreign one is a :class:`btfscan.BtfscanError` naming it).
    """
    mat = material or _provenance_material(ref) or _stem(ref)
    from btfscan.io import open_imageset

    open_imageset(test, kind="btf")
    cond = condition or _stem(test)
    return StudyPair(os.fspath(ref), os.fspath(test), _check_name(mat, "--pair material"),
                     _check_name(cond, "--pair condition"))


def _scene_name(scene: str | os.PathLike) -> str:
    from btfscan.render import SCENE_PRESETS

    s = os.fspath(scene)
    return s if s in SCENE_PRESETS else _stem(Path(s).with_suffix(""))


def _stimulus_name(study_id: str, trial_id: str, role: str) -> str:
    # opaque names: a participant looking at the page's source cannot tell the reference from the test
    return hashlib.sha256(f"{study_id}/{trial_id}/{role}".encode()).hexdigest()[:16] + ".png"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


# --- creating a study ------------------------------------------------------------------------------

def _answer_count(db: Path) -> int:
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
        try:
            return int(con.execute("SELECT count(*) FROM answers").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:
        return 0


def create_study(pairs: Sequence[StudyPair | Sequence[str]], out: str | os.PathLike, *,
                 scenes: Sequence[str | os.PathLike] = DEFAULT_SCENES, size: int = 256,
                 exposure: float = 1.0, question: str = STUDY_QUESTION, overwrite: bool = False,
                 progress: bool = False, provenance: dict | None = None) -> Path:
    """Render the stimuli of a 2AFC realism study (paper §V) into the folder ``out``; returns its path.

    ``pairs``: :class:`StudyPair` objects or ``(ref, test[, condition[, material]])`` sequences of BTF
    stores. Every pair is rendered in every scene (a preset of :data:`btfscan.render.SCENE_PRESETS` or a
    scene file, ``docs/rendering.md``) at ``size`` × ``size`` pixels, both BTFs of a trial in the same
    scene and written as 8-bit sRGB PNG of value × ``exposure``. The folder is written under
    ``out.partial`` and renamed at the end (``docs/conventions.md``, "Outputs"); ``overwrite`` replaces
    an earlier study, never one that holds answers.
    """
    from dataclasses import replace

    from tqdm import tqdm

    from btfscan.io import check_output, commit_output, prepare_output
    from btfscan.render import load_scene, render, save_image

    if not pairs:
        raise UsageError("--pair: a study needs at least one pair of BTFs (REF TEST)")
    if not scenes:
        raise UsageError("--scenes: a study needs at least one scene")
    if not 8 <= int(size) <= 4096:
        raise UsageError(f"--size must lie in 8..4096, got {size}")
    if not (math.isfinite(exposure) and exposure > 0):
        raise UsageError(f"--exposure must be a positive number, got {exposure}")
    out = Path(out)
    check_output(out, force=overwrite, kind="export")
    held = _answer_count(out / ANSWERS_FILE) if (out / ANSWERS_FILE).exists() else 0
    if held:
        raise BtfscanError(f"{out / ANSWERS_FILE}: holds {held} answer{'s' * (held != 1)}; refusing to replace the "
                           "study (move the folder away or choose another --out)")
    plist = [p if isinstance(p, StudyPair) else _pair_from_values(p) for p in pairs]
    loaded = [(_scene_name(s), load_scene(s)) for s in scenes]
    names = [n for n, _ in loaded]
    if len(set(names)) != len(names):
        raise UsageError(f"--scenes: a scene is named twice ({', '.join(names)})")
    loaded = [(n, replace(sc, width=int(size), height=int(size))) for n, sc in loaded]

    study_id = uuid.uuid4().hex
    part = prepare_output(out, force=overwrite, kind="export")
    (part / STIMULI_DIR).mkdir()
    trials: list[dict[str, Any]] = []
    jobs = [(p, n, sc) for p in plist for n, sc in loaded]
    for k, (pair, name, scene) in enumerate(tqdm(jobs, desc="stimuli", unit="trial",
                                                 disable=None if progress else True)):
        tid = f"t{k + 1:03d}"
        files = {}
        for role in ("ref", "test"):
            img = render(getattr(pair, role), scene)
            files[role] = _stimulus_name(study_id, tid, role)
            save_image(part / STIMULI_DIR / files[role], img, exposure=exposure)
        trials.append({"id": tid, "material": pair.material, "condition": pair.condition, "scene": name,
                       "ref": files["ref"], "test": files["test"]})
    doc = {
        "format": STUDY_FORMAT, "format_version": STUDY_FORMAT_VERSION, "id": study_id,
        "question": str(question), "created": _now(), "size": int(size), "exposure": float(exposure),
        "scenes": names,
        "pairs": [{"material": p.material, "condition": p.condition, "ref": p.ref, "test": p.test} for p in plist],
        "trials": trials,
        "provenance": dict(provenance or {}),
    }
    (part / STUDY_FILE).write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    (part / STUDY_SIDECAR).write_text(json.dumps({"format": STUDY_FORMAT, "format_version": STUDY_FORMAT_VERSION})
                                      + "\n", encoding="utf-8")
    return commit_output(part, out, force=overwrite, kind="export")


def _pair_from_values(values: Sequence[str]) -> StudyPair:
    v = [os.fspath(x) for x in values]
    if not 2 <= len(v) <= 4:
        raise UsageError(f"--pair: expected REF TEST [CONDITION [MATERIAL]], got {len(v)} values")
    return study_pair(v[0], v[1], condition=v[2] if len(v) > 2 else None, material=v[3] if len(v) > 3 else None)


# --- reading a study -------------------------------------------------------------------------------

def load_study(path: str | os.PathLike) -> Study:
    """Read and check the study folder ``path`` (``study.json`` and its stimuli).

    Raises :class:`btfscan.BtfscanError` naming the file and field at fault.
    """
    root = Path(path)
    f = root / STUDY_FILE
    if not root.is_dir():
        raise BtfscanError(f"{root}: no such study folder (make one with btfscan study create)")
    try:
        doc = json.loads(f.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BtfscanError(f"{f}: missing; {root} is not a study folder (make one with btfscan study create)") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise BtfscanError(f"{f}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != STUDY_FORMAT:
        got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise BtfscanError(f"{f}: field 'format' is {got!r}, expected {STUDY_FORMAT!r}")
    if doc.get("format_version") != STUDY_FORMAT_VERSION:
        raise BtfscanError(f"{f}: field 'format_version' is {doc.get('format_version')!r}, "
                           f"expected {STUDY_FORMAT_VERSION}")
    for key, kind in (("id", str), ("question", str), ("size", int), ("trials", list)):
        if not isinstance(doc.get(key), kind) or isinstance(doc.get(key), bool):
            raise BtfscanError(f"{f}: field {key!r} is missing or not a {kind.__name__}")
    if not doc["trials"]:
        raise BtfscanError(f"{f}: field 'trials' is empty; expected at least one trial")
    trials = []
    seen: set[str] = set()
    for i, t in enumerate(doc["trials"]):
        if not isinstance(t, dict):
            raise BtfscanError(f"{f}: trials[{i}] is not an object")
        for key in ("id", "material", "condition", "scene", "ref", "test"):
            if not isinstance(t.get(key), str) or not t[key]:
                raise BtfscanError(f"{f}: trials[{i}] field {key!r} is missing or not a string")
        if not _NAME_RE.fullmatch(t["id"]) or t["id"] in seen:
            raise BtfscanError(f"{f}: trials[{i}] field 'id' is {t['id']!r}; expected a unique name")
        seen.add(t["id"])
        for role in ("ref", "test"):
            if not _STIMULUS_RE.fullmatch(t[role]):
                raise BtfscanError(f"{f}: trials[{i}] field {role!r} is {t[role]!r}; expected a stimulus file name "
                                   "(16 hex digits .png)")
            if not (root / STIMULI_DIR / t[role]).is_file():
                raise BtfscanError(f"{root / STIMULI_DIR / t[role]}: missing (the {role} image of trial {t['id']})")
        trials.append(Trial(t["id"], t["material"], t["condition"], t["scene"], t["ref"], t["test"]))
    return Study(root, doc["id"], doc["question"], doc["size"], tuple(trials))


def _as_study(study: Study | str | os.PathLike) -> Study:
    return study if isinstance(study, Study) else load_study(study)


# --- the answers database --------------------------------------------------------------------------

_SCHEMA = """
CREATE TABLE IF NOT EXISTS study (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS participants (
    participant TEXT PRIMARY KEY,
    seed INTEGER NOT NULL,
    trial_order TEXT NOT NULL,
    test_sides TEXT NOT NULL,
    started TEXT NOT NULL,
    user_agent TEXT
);
CREATE TABLE IF NOT EXISTS answers (
    participant TEXT NOT NULL REFERENCES participants(participant),
    trial TEXT NOT NULL,
    position INTEGER NOT NULL,
    material TEXT NOT NULL,
    condition TEXT NOT NULL,
    scene TEXT NOT NULL,
    test_side TEXT NOT NULL CHECK (test_side IN ('left', 'right')),
    choice TEXT NOT NULL CHECK (choice IN ('left', 'right')),
    chose_test INTEGER NOT NULL CHECK (chose_test IN (0, 1)),
    response_ms REAL,
    answered TEXT NOT NULL,
    PRIMARY KEY (participant, trial)
);
"""


def participant_seed(study_id: str, participant: str) -> int:
    """The seed of a participant's trial order and placement: from the study's and the participant's id.

    >>> participant_seed("abc", "p1") == participant_seed("abc", "p1") != participant_seed("abc", "p2")
    True
    """
    return int.from_bytes(hashlib.sha256(f"{study_id}/{participant}".encode()).digest()[:8], "big") >> 1


def participant_plan(study: Study, participant: str) -> tuple[int, list[str], list[str]]:
    """``(seed, trial ids in the participant's order, the side of the test image in each)``.

    >>> s = Study(Path("."), "id", "q?", 64, tuple(Trial(f"t{i}", "m", "c", "s", "a.png", "b.png") for i in range(4)))
    >>> seed, order, sides = participant_plan(s, "p1")
    >>> sorted(order), set(sides) <= {"left", "right"}, participant_plan(s, "p1") == (seed, order, sides)
    (['t0', 't1', 't2', 't3'], True, True)
    """
    import numpy as np

    seed = participant_seed(study.id, participant)
    rng = np.random.default_rng(seed)
    order = [study.trials[int(i)].id for i in rng.permutation(len(study.trials))]
    sides = [CHOICES[int(b)] for b in rng.integers(0, 2, len(order))]
    return seed, order, sides


class AnswerStore:
    """The study's answers in SQLite (WAL mode, ``synchronous=FULL``): every answer committed as it is given.

    One connection, used from one thread (the server's event loop). :meth:`close` checkpoints the
    write-ahead log into the database and closes it.
    """

    def __init__(self, study: Study) -> None:
        self.study = study
        self.path = study.answers_path
        try:
            con = sqlite3.connect(self.path, isolation_level=None, timeout=10.0)
            con.execute("PRAGMA journal_mode=WAL")
            con.execute("PRAGMA synchronous=FULL")
            con.execute("PRAGMA foreign_keys=ON")
            con.executescript(_SCHEMA)
            row = con.execute("SELECT value FROM study WHERE key='id'").fetchone()
        except sqlite3.DatabaseError as exc:
            raise BtfscanError(f"{self.path}: not a usable answers database ({exc})") from None
        if row is None:
            con.execute("INSERT INTO study (key, value) VALUES ('id', ?)", (study.id,))
        elif row[0] != study.id:
            con.close()
            raise BtfscanError(f"{self.path}: holds the answers of another study (id {row[0]}, this study is "
                               f"{study.id}); move it away")
        self.con = con

    def plan(self, participant: str, *, user_agent: str | None = None) -> tuple[list[str], list[str], set[str]]:
        """Register ``participant`` (or find them): ``(order, test sides, trials answered)``."""
        row = self.con.execute("SELECT trial_order, test_sides FROM participants WHERE participant=?",
                               (participant,)).fetchone()
        if row is None:
            seed, order, sides = participant_plan(self.study, participant)
            with self.con:
                self.con.execute("BEGIN IMMEDIATE")
                self.con.execute("INSERT INTO participants VALUES (?, ?, ?, ?, ?, ?)",
                                 (participant, seed, json.dumps(order), json.dumps(sides), _now(),
                                  (user_agent or "")[:300]))
        else:
            order, sides = json.loads(row[0]), json.loads(row[1])
        done = {r[0] for r in self.con.execute("SELECT trial FROM answers WHERE participant=?", (participant,))}
        return order, sides, done

    def known(self, participant: str) -> bool:
        return self.con.execute("SELECT 1 FROM participants WHERE participant=?", (participant,)).fetchone() is not None

    def record(self, participant: str, trial: Trial, choice: str, response_ms: float | None) -> tuple[bool, int]:
        """Store one answer and commit; ``(chose_test, answers of the participant so far)``.

        Raises :class:`KeyError` for an unregistered participant and :class:`sqlite3.IntegrityError`
        for a trial the participant has answered already.
        """
        row = self.con.execute("SELECT trial_order, test_sides FROM participants WHERE participant=?",
                               (participant,)).fetchone()
        if row is None:
            raise KeyError(participant)
        order, sides = json.loads(row[0]), json.loads(row[1])
        pos = order.index(trial.id)
        test_side = sides[pos]
        chose_test = choice == test_side
        with self.con:  # BEGIN ... COMMIT: the answer is on disk before it is acknowledged
            self.con.execute("BEGIN IMMEDIATE")
            self.con.execute("INSERT INTO answers VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                             (participant, trial.id, pos, trial.material, trial.condition, trial.scene, test_side,
                              choice, int(chose_test), response_ms, _now()))
        n = self.con.execute("SELECT count(*) FROM answers WHERE participant=?", (participant,)).fetchone()[0]
        return chose_test, int(n)

    def close(self) -> None:
        """Checkpoint the write-ahead log into the database file and close it."""
        con, self.con = self.con, None
        if con is not None:
            try:
                con.execute("PRAGMA wal_checkpoint(TRUNCATE)")
            finally:
                con.close()


# --- results ---------------------------------------------------------------------------------------

def binomial_summary(k: int, n: int, *, confidence: float = 0.95) -> dict[str, float | int | bool | None]:
    """Share ``k / n`` with its Wilson interval and the exact two-sided binomial test against 1/2.

    >>> s = binomial_summary(37, 100)
    >>> round(s["share"], 2), round(s["ci_low"], 3), round(s["ci_high"], 3), s["differs"]
    (0.37, 0.282, 0.468, True)
    >>> binomial_summary(0, 0)["share"] is None
    True
    """
    if n <= 0:
        return {"n": 0, "k": 0, "share": None, "ci_low": None, "ci_high": None, "p_value": None, "differs": False}
    from scipy.stats import binomtest

    res = binomtest(int(k), int(n), 0.5, alternative="two-sided")
    ci = res.proportion_ci(confidence_level=confidence, method="wilson")
    p = float(res.pvalue)
    return {"n": int(n), "k": int(k), "share": k / n, "ci_low": float(ci.low), "ci_high": float(ci.high),
            "p_value": p, "differs": bool(p < 1.0 - confidence)}


def _answer_rows(study: Study) -> list[tuple]:
    db = study.answers_path
    if not db.exists():
        return []
    try:
        con = sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=10.0)
        try:
            row = con.execute("SELECT value FROM study WHERE key='id'").fetchone()
            rows = con.execute("SELECT material, condition, chose_test, participant FROM answers").fetchall()
        finally:
            con.close()
    except sqlite3.DatabaseError as exc:
        raise BtfscanError(f"{db}: not a usable answers database ({exc})") from None
    if row is None or row[0] != study.id:
        raise BtfscanError(f"{db}: holds the answers of another study (id {row and row[0]}, this study is "
                           f"{study.id}); move it away")
    return rows


def study_results(study: Study | str | os.PathLike, *, confidence: float = 0.95) -> list[dict[str, Any]]:
    """Per material and condition: answers, the share preferring the test rendering over the reference,
    its Wilson interval at ``confidence`` and the exact binomial test against 50 % (paper §V).

    One row per (material, condition) of the study, in the study's order, also with no answers yet
    (``share`` None). Keys: ``material, condition, participants`` and those of :func:`binomial_summary`.
    """
    st = _as_study(study)
    keys: list[tuple[str, str]] = []
    for t in st.trials:
        if (t.material, t.condition) not in keys:
            keys.append((t.material, t.condition))
    counts: dict[tuple[str, str], list] = {k: [0, 0, set()] for k in keys}
    for material, condition, chose_test, participant in _answer_rows(st):
        c = counts.setdefault((material, condition), [0, 0, set()])
        c[0] += int(chose_test)
        c[1] += 1
        c[2].add(participant)
    return [{"material": m, "condition": c, "participants": len(v[2]),
             **binomial_summary(v[0], v[1], confidence=confidence)} for (m, c), v in counts.items()]


def format_results(rows: Iterable[dict[str, Any]]) -> str:
    """The results as a plain-text table (``btfscan study results``)."""
    head = ("material", "condition", "answers", "participants", "prefer test", "95 % CI", "p (vs 50 %)", "")
    lines = [head]
    for r in rows:
        if r["share"] is None:
            lines.append((r["material"], r["condition"], "0", "0", "-", "-", "-", ""))
            continue
        lines.append((r["material"], r["condition"], str(r["n"]), str(r["participants"]),
                      f"{100 * r['share']:.1f} %", f"{100 * r['ci_low']:.1f}–{100 * r['ci_high']:.1f} %",
                      f"{r['p_value']:.3g}", "differs from 50 %" if r["differs"] else ""))
    widths = [max(len(ln[i]) for ln in lines) for i in range(len(head))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(ln, widths)).rstrip() for ln in lines)
