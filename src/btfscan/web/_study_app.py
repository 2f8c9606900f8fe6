"""The study's web app (``btfscan study serve``, ``docs/study.md``): pages, stimuli and the answers API.

Routes (everything else is a 404; no listing):

- ``GET /``: the single page of the study (instructions, participant id, trials, end), its script and
  style under ``/static/``; ``GET /stimuli/NAME``: only the study's stimulus files.
- ``POST /api/participants`` ``{"participant": ID}``: register or resume; the trials still to answer, in
  the participant's order, with the image on each side.
- A POST whose ``Origin`` is another site is refused (403): no other page in the participant's browser
  can answer for them.
- ``POST /api/answers`` ``{"participant": ID, "trial": T, "choice": "left"|"right", "response_ms": X}``:
  stored and committed before the reply. 400 malformed JSON, 422 a wrong field or value (unknown trial,
  a choice other than left/right), 404 an unknown participant, 409 a trial already answered, 413 a body
  over the limit. Every refusal is logged (logger ``btfscan.web.study``).
- ``GET /results`` and ``GET /api/results``: :func:`study_results` as a page and as JSON.
"""

from __future__ import annotations

import contextlib
import html
import json
import logging
import math
import sqlite3
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import FileResponse, HTMLResponse, JSONResponse, PlainTextResponse, Response
from starlette.routing import Route
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from btfscan.web._server import BodySizeLimit
from btfscan.web._study import (
    CHOICES,
    PARTICIPANT_RE,
    STIMULI_DIR,
    AnswerStore,
    Study,
    load_study,
    study_results,
)

log = logging.getLogger("btfscan.web.study")

#: Largest request body the study accepts (bytes): an answer is well under 200 bytes.
STUDY_MAX_BODY = 4096
STATIC_DIR = Path(__file__).resolve().parent / "static"
#: The only files of the package served under ``/static/``.
STATIC_FILES = {"study.js": "text/javascript", "study.css": "text/css"}
_NO_STORE = {"cache-control": "no-store"}


class _Refused(Exception):
    def __init__(self, status: int, reason: str) -> None:
        super().__init__(reason)
        self.status, self.reason = status, reason


def _refuse(status: int, reason: str) -> JSONResponse:
    return JSONResponse({"error": reason}, status_code=status, headers=_NO_STORE)


class _RefusalLog:
    """ASGI middleware: log every 4xx answer with the request and the reason (the response's text)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 0
        body = b""

        async def watch(message: Message) -> None:
            nonlocal status, body
            if message["type"] == "http.response.start":
                status = int(message["status"])
            elif message["type"] == "http.response.body" and 400 <= status < 500 and len(body) < 300:
                body += message.get("body", b"")
            await send(message)

        try:
            await self.app(scope, receive, watch)
        finally:
            if 400 <= status < 500:
                client = scope.get("client") or ("?", 0)
                reason = body[:300].decode("utf-8", "replace").strip()
                with contextlib.suppress(ValueError):
                    reason = json.loads(reason).get("error", reason)
                path = scope.get("raw_path", scope.get("path", "").encode()).decode("latin-1")
                log.warning("refused %s %s from %s: %d %s", scope.get("method"), path[:200], client[0], status,
                            reason)


async def _json_body(request: Request, keys: dict[str, bool]) -> dict[str, Any]:
    origin = request.headers.get("origin")
    if origin is not None and urlsplit(origin).netloc != request.headers.get("host"):
        raise _Refused(403, f"cross-origin request from {origin[:80]!r}")  # another site posting through a browser
    raw = await request.body()
    try:
        data = json.loads(raw)
    except (ValueError, UnicodeDecodeError):
        raise _Refused(400, "malformed JSON") from None
    if not isinstance(data, dict):
        raise _Refused(400, "expected a JSON object")
    unknown = sorted(set(data) - set(keys))
    if unknown:
        raise _Refused(422, f"unknown field {unknown[0]!r}")
    for key, required in keys.items():
        if required and key not in data:
            raise _Refused(422, f"missing field {key!r}")
    return data


def _participant(data: dict[str, Any]) -> str:
    p = data.get("participant")
    if not isinstance(p, str) or not PARTICIPANT_RE.fullmatch(p):
        raise _Refused(422, "field 'participant': expected 1 to 64 letters, digits or _ . - "
                            "(starting with a letter or digit)")
    return p


def study_app(study: Study | str | Path, *, max_body: int = STUDY_MAX_BODY) -> ASGIApp:
    """The ASGI app that runs ``study`` (a :class:`Study` or its folder): serve it with
    :func:`btfscan.web.serve` (or :func:`btfscan.web.running` in a script). The answers database is
    opened when the server starts and checkpointed and closed when it stops (paper §V, ``docs/study.md``).
    """
    st = study if isinstance(study, Study) else load_study(study)
    AnswerStore(st).close()  # a database that cannot be used is an error now, not when the server starts
    stimuli = st.stimuli
    state: dict[str, AnswerStore] = {}

    def store() -> AnswerStore:
        return state["db"]

    def trial_view(tid: str, side: str) -> dict[str, str]:
        t = st.trial(tid)
        assert t is not None
        test, ref = f"/stimuli/{t.test}", f"/stimuli/{t.ref}"
        left, right = (test, ref) if side == "left" else (ref, test)
        return {"trial": tid, "left": left, "right": right}

    async def page(request: Request) -> Response:
        return FileResponse(STATIC_DIR / "study.html", headers=_NO_STORE)

    async def static(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in STATIC_FILES:
            return PlainTextResponse("not found", status_code=404)
        return FileResponse(STATIC_DIR / name, media_type=STATIC_FILES[name], headers=_NO_STORE)

    async def stimulus(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in stimuli:  # only the study's own stimuli: no other name can reach the disk
            return PlainTextResponse("not found", status_code=404)
        return FileResponse(st.path / STIMULI_DIR / name, media_type="image/png",
                            headers={"cache-control": "private, max-age=3600"})

    async def favicon(request: Request) -> Response:
        return Response(status_code=204)  # none: browsers ask for one, and that is not a refusal to log

    async def info(request: Request) -> Response:
        return JSONResponse({"question": st.question, "trials": len(st.trials), "size": st.size},
                            headers=_NO_STORE)

    async def participants(request: Request) -> Response:
        try:
            data = await _json_body(request, {"participant": True})
            p = _participant(data)
        except _Refused as r:
            return _refuse(r.status, r.reason)
        order, sides, done = store().plan(p, user_agent=request.headers.get("user-agent"))
        todo = [trial_view(t, s) for t, s in zip(order, sides) if t not in done]
        return JSONResponse({"participant": p, "question": st.question, "total": len(order),
                             "answered": len(done), "trials": todo}, headers=_NO_STORE)

    async def answers(request: Request) -> Response:
        try:
            data = await _json_body(request, {"participant": True, "trial": True, "choice": True,
                                              "response_ms": False})
            p = _participant(data)
            tid = data["trial"]
            trial = st.trial(tid) if isinstance(tid, str) else None
            if trial is None:
                raise _Refused(422, f"field 'trial': {str(tid)[:40]!r} is not a trial of this study")
            choice = data["choice"]
            if not isinstance(choice, str) or choice not in CHOICES:
                raise _Refused(422, f"field 'choice': {str(choice)[:20]!r}; expected 'left' or 'right'")
            ms = data.get("response_ms")
            if ms is not None and (isinstance(ms, bool) or not isinstance(ms, (int, float))
                                   or not math.isfinite(ms) or not 0 <= ms <= 8.64e7):
                raise _Refused(422, "field 'response_ms': expected a number of milliseconds (0 to 1 day)")
            try:
                chose_test, n = store().record(p, trial, choice, None if ms is None else float(ms))
            except KeyError:
                raise _Refused(404, f"participant {p!r} has not started the study") from None
            except sqlite3.IntegrityError:
                raise _Refused(409, f"participant {p!r} has answered trial {tid!r} already") from None
        except _Refused as r:
            return _refuse(r.status, r.reason)
        return JSONResponse({"ok": True, "trial": tid, "answered": n, "total": len(st.trials)},
                            headers=_NO_STORE)

    async def results_json(request: Request) -> Response:
        return JSONResponse({"question": st.question, "results": study_results(st)}, headers=_NO_STORE)

    async def results_page(request: Request) -> Response:
        return HTMLResponse(results_html(st, study_results(st)), headers=_NO_STORE)

    @contextlib.asynccontextmanager
    async def lifespan(app: Starlette):
        state["db"] = AnswerStore(st)
        try:
            yield
        finally:
            state.pop("db").close()

    routes = [
        Route("/", page, methods=["GET", "HEAD"]),
        Route("/static/{name}", static, methods=["GET", "HEAD"]),
        Route("/stimuli/{name}", stimulus, methods=["GET", "HEAD"]),
        Route("/favicon.ico", favicon, methods=["GET", "HEAD"]),
        Route("/api/study", info, methods=["GET"]),
        Route("/api/participants", participants, methods=["POST"]),
        Route("/api/answers", answers, methods=["POST"]),
        Route("/api/results", results_json, methods=["GET"]),
        Route("/results", results_page, methods=["GET", "HEAD"]),
    ]
    app = Starlette(routes=routes, lifespan=lifespan)
    return _RefusalLog(BodySizeLimit(app, max_body=max_body))


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def results_html(study: Study, rows: list[dict[str, Any]]) -> str:
    """The results page: per material and condition the share preferring the test rendering, its 95 %
    interval drawn as a bar with whiskers around the 50 % line, and the binomial test."""
    body = []
    for r in rows:
        if r["share"] is None:
            bar = '<div class="bar empty"></div>'
        else:
            lo, hi, sh = (100 * r[k] for k in ("ci_low", "ci_high", "share"))
            bar = (f'<div class="bar"><div class="half"></div><div class="ci" style="left:{lo:.2f}%;'
                   f'width:{hi - lo:.2f}%"></div><div class="share" style="left:{sh:.2f}%"></div></div>')
        verdict = "" if r["share"] is None else ("differs from 50 %" if r["differs"] else "not different from 50 %")
        p = "–" if r["p_value"] is None else f"{r['p_value']:.3g}"
        ci = "–" if r["share"] is None else f"{_pct(r['ci_low'])} – {_pct(r['ci_high'])}"
        body.append(
            f"<tr data-material=\"{html.escape(r['material'])}\" data-condition=\"{html.escape(r['condition'])}\">"
            f"<td>{html.escape(r['material'])}</td><td>{html.escape(r['condition'])}</td>"
            f"<td class=num>{r['n']}</td><td class=num>{r['participants']}</td>"
            f"<td class=num>{_pct(r['share'])}</td><td class=num>{ci}</td><td>{bar}</td>"
            f"<td class=num>{p}</td><td>{verdict}</td></tr>")
    return f"""<!doctype html>
<html lang="en" class="results"><head><meta charset="utf-8"><title>Study results</title>
<link rel="stylesheet" href="/static/study.css"></head>
<body><main>
<h1>Study results</h1>
<p>The question: <q>{html.escape(study.question)}</q>. Per material and condition, the share of answers that
chose the test rendering over the reference, its 95 % Wilson interval and the exact two-sided binomial test
against 50 % (paper §V).</p>
<table id="results"><thead><tr><th>material</th><th>condition</th><th>answers</th><th>participants</th>
<th>prefer test</th><th>95 % interval</th><th>0 % &nbsp;·&nbsp; 50 % &nbsp;·&nbsp; 100 %</th><th>p</th><th></th></tr></thead>
<tbody>{''.join(body)}</tbody></table>
</main></body></html>
"""
