"""Shared server pieces of the web pages: run a Starlette app with uvicorn on localhost, a static-file
route confined to one folder, a request-size limit, and a background server for tests.

The pages are served on 127.0.0.1 by default; only the files under the folder a route names are
reachable (no path traversal, no directory listing: anything else is a 404), and a request body over
the limit gets a 413 before the application sees it.
"""

from __future__ import annotations

import contextlib
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import uvicorn
from starlette.requests import Request
from starlette.responses import FileResponse, PlainTextResponse, Response
from starlette.routing import Route
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from btfscan import BtfscanError

#: Default limit on a request body (bytes): the pages only ever post small JSON answers.
DEFAULT_MAX_BODY = 64 * 1024


def _bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on (host, port); port 0 picks a free port."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise BtfscanError(f"--port {port}: cannot listen on {host}:{port} ({exc.strerror}); "
                           "expected a free port (0 picks one)") from exc
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def _url(sock: socket.socket) -> str:
    host, port = sock.getsockname()[:2]
    return f"http://[{host}]:{port}/" if ":" in host else f"http://{host}:{port}/"


def _config(app: ASGIApp, *, log_level: str, access_log: bool) -> uvicorn.Config:
    return uvicorn.Config(app, log_level=log_level, access_log=access_log, lifespan="on",
                          loop="asyncio", http="h11", ws="none", timeout_graceful_shutdown=2)


def serve(app: ASGIApp, *, host: str = "127.0.0.1", port: int = 0,
          on_start: Callable[[str], None] | None = None,
          on_shutdown: Sequence[Callable[[], None]] = (),
          log_level: str = "warning", access_log: bool = False) -> str:
    """Serve ``app`` with uvicorn until Ctrl-C (SIGINT) or SIGTERM, then run ``on_shutdown``.

    ``port=0`` picks a free port. The base URL is known before the first request is accepted:
    ``on_start(url)`` is called with it (print it, open a browser); without ``on_start`` it is
    printed on stdout. The shutdown hooks run in order after the server has stopped accepting
    requests and finished the open ones, also when serving failed; an exception in one does not
    stop the others. Returns the URL that was served.
    """
    sock = _bind(host, port)
    url = _url(sock)
    server = uvicorn.Server(_config(app, log_level=log_level, access_log=access_log))
    try:
        if on_start is None:
            print(url, flush=True)
        else:
            on_start(url)
        server.run(sockets=[sock])
    finally:
        sock.close()
        errors = []
        for hook in on_shutdown:
            try:
                hook()
            except Exception as exc:  # noqa: BLE001 - every hook runs; the first failure is raised
                errors.append(exc)
        if errors:
            raise errors[0]
    return url


@contextlib.contextmanager
def running(app: ASGIApp, *, host: str = "127.0.0.1", port: int = 0, log_level: str = "warning",
            timeout: float = 20.0) -> Iterator[str]:
    """Run ``app`` in a background thread on a free port; yields its base URL (``http://host:port/``).

    The server stops (open requests finished, the app's shutdown run) when the block is left.

    >>> import urllib.request
    >>> from starlette.applications import Starlette
    >>> from starlette.responses import PlainTextResponse
    >>> from starlette.routing import Route
    >>> app = Starlette(routes=[Route("/", lambda request: PlainTextResponse("hello"))])
    >>> with running(app) as url:
    ...     urllib.request.urlopen(url).read()
    b'hello'
    """
    sock = _bind(host, port)
    url = _url(sock)
    server = uvicorn.Server(_config(app, log_level=log_level, access_log=False))
    failure: list[BaseException] = []

    def target() -> None:
        try:
            server.run(sockets=[sock])
        except BaseException as exc:  # noqa: BLE001 - reported in the caller's thread
            failure.append(exc)

    thread = threading.Thread(target=target, name=f"btfscan-web {url}", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout
    while not server.started and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.01)
    try:
        if not server.started:
            server.should_exit = True
            thread.join(timeout)
            if failure:
                raise failure[0]
            raise RuntimeError(f"the server at {url} did not start within {timeout} s")
        yield url
    finally:
        server.should_exit = True
        thread.join(timeout)
        sock.close()


def _safe_file(root: Path, relative: str) -> Path | None:
    """The regular file ``root/relative`` when it lies under ``root`` after resolving links and
    ``..``; None otherwise (outside, a folder, missing, a hidden name, a NUL or backslash)."""
    if not relative or "\x00" in relative or "\\" in relative:
        return None
    parts = relative.split("/")
    if any(p.startswith(".") for p in parts if p):  # '..', '.', hidden files
        return None
    try:
        candidate = (root / relative).resolve(strict=True)
    except (OSError, RuntimeError, ValueError):
        return None
    if not candidate.is_relative_to(root) or not candidate.is_file():
        return None
    return candidate


def static_route(path: str, root: str | Path, *, name: str | None = None,
                 headers: dict[str, str] | None = None) -> Route:
    """A GET route ``{path}/{file}`` serving the regular files under ``root`` and nothing else.

    The requested name is resolved (links and ``..`` included) and must stay under ``root``; folders
    (no listing), hidden names, missing files and anything outside give a 404.

    >>> route = static_route("/static", ".")
    >>> route.path
    '/static/{file:path}'
    """
    base = Path(root).resolve()
    prefix = path.rstrip("/")
    extra = dict(headers or {})

    async def endpoint(request: Request) -> Response:
        found = _safe_file(base, request.path_params["file"])
        if found is None:
            return PlainTextResponse("not found", status_code=404)
        return FileResponse(found, headers=extra)

    return Route(f"{prefix}/{{file:path}}", endpoint, methods=["GET", "HEAD"], name=name)


class BodySizeLimit:
    """ASGI middleware: a request whose body exceeds ``max_body`` bytes gets a 413.

    A declared ``Content-Length`` over the limit is refused at once; a streamed body is read (up to
    the limit) before the app runs and refused as soon as it passes the limit.
    """

    def __init__(self, app: ASGIApp, *, max_body: int = DEFAULT_MAX_BODY) -> None:
        self.app = app
        self.max_body = int(max_body)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for key, value in scope.get("headers", ()):
            if key == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    await _plain(send, 400, "bad Content-Length")
                    return
                if declared > self.max_body:
                    await _plain(send, 413, f"request body over {self.max_body} bytes")
                    return
        # read the body (at most max_body bytes) before the app runs, then replay it
        body = bytearray()
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            body += message.get("body", b"")
            if len(body) > self.max_body:
                await _plain(send, 413, f"request body over {self.max_body} bytes")
                return
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": bytes(body), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)


async def _plain(send: Send, status: int, text: str) -> None:
    body = text.encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"text/plain; charset=utf-8"),
                            (b"content-length", str(len(body)).encode()), (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": body})


def open_browser(url: str) -> bool:
    """Open ``url`` in the user's browser when one is available; False when none could be started."""
    import webbrowser

    try:
        return bool(webbrowser.open(url))
    except Exception:  # noqa: BLE001 - no browser is not an error of the command
        print(f"could not open a browser; open {url}", file=sys.stderr)
        return False

