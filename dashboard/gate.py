"""A token gate in front of the dashboard's web server, for a dashboard other machines reach.

viser serves the page and its websocket with no way to check a request, so a dashboard with a token
keeps viser on loopback (an internal port) and puts this gate on the public address. The gate reads
the head of each connection's first request (at most MAX_HEAD bytes, within HEAD_TIMEOUT s) and
looks for the token in `?token=` or in the TOKEN_COOKIE cookie:
- no token or a wrong one: 401 and the connection closed (counted in `refused`, logged);
- a page request (GET, no websocket upgrade) with the token in its query: 303 to the same address
  without it, setting the cookie, so that the page's further requests and its websocket carry it;
- otherwise the connection goes to viser: the head as received, then every byte both ways as is.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
import re
import secrets
import threading
from http.cookies import CookieError, SimpleCookie
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from uwbquad.common.errors import ConfigError

log = logging.getLogger(__name__)

TOKEN_COOKIE = "uwbquad_token"
TOKEN_ENV = "UWBQUAD_DASHBOARD_TOKEN"  # the environment variable that hands a dashboard process its token
MIN_TOKEN = 16        # characters: a token shorter than this is refused
# Only characters a URL query (served_url prints ?token= as is) and a cookie value carry unchanged:
# parse_qsl reads + as a space and splits on &, SimpleCookie drops a value with ; or ".
TOKEN_CHARS = "A-Za-z0-9._~-"
_TOKEN_RE = re.compile(f"[{TOKEN_CHARS}]{{{MIN_TOKEN},}}")
MAX_HEAD = 16384      # bytes of request head read before the decision
HEAD_TIMEOUT = 10.0   # s a client has to send its request head
CHUNK = 65536
CLOSE_TIMEOUT = 5.0   # s close() waits for the connections to end, then for the gate's thread


def new_token() -> str:
    """A random token (128 bits in [A-Za-z0-9_-], which check_token accepts)."""
    return secrets.token_urlsafe(16)


def check_token(token: str) -> str:
    """The token, or ConfigError when it is shorter than MIN_TOKEN or has a character outside
    TOKEN_CHARS (one that a URL or a cookie would change, so that the token could never log in)."""
    if _TOKEN_RE.fullmatch(token) is None:
        # the message leaves the token out: it is a secret
        raise ConfigError(f"--token must be at least {MIN_TOKEN} characters, each one of [{TOKEN_CHARS}] "
                          f"(got {len(token)} characters)")
    return token


def _response(status: str, headers: dict[str, str], body: bytes = b"") -> bytes:
    lines = [f"HTTP/1.1 {status}", *(f"{k}: {v}" for k, v in headers.items()),
             f"Content-Length: {len(body)}", "Connection: close", "", ""]
    return "\r\n".join(lines).encode() + body


class TokenGate:
    """Serves host:port (port 0: any free one, see `port`) and passes requests with `token` to the
    server at upstream (host, port). Runs its own asyncio loop in a daemon thread; close() stops it.

    Threads: the server and every connection live in the gate's loop and are touched only there
    (asyncio is not thread-safe: a Server closed from another thread races the loop's own
    bookkeeping of a connection that is ending); close() hands its work to the loop and waits."""

    def __init__(self, host: str, port: int, upstream: tuple[str, int], token: str) -> None:
        self.token = check_token(token)
        self.upstream = upstream
        self.refused = 0
        self._closed = False
        self._connections: set[asyncio.Task[None]] = set()  # the handlers running (loop thread only)
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="dashboard-gate", daemon=True)
        self._thread.start()
        try:
            self._server = asyncio.run_coroutine_threadsafe(
                asyncio.start_server(self._handle, host.strip("[]"), port, limit=MAX_HEAD), self._loop).result()
        except OSError as exc:
            self._stop_loop()
            raise ConfigError(f"dashboard cannot listen on {host}:{port}: {exc.strerror}; choose another with "
                              "--port") from None
        self.port = int(self._server.sockets[0].getsockname()[1])
        log.info("dashboard token gate on %s:%d in front of %s:%d", host, self.port, *upstream)

    def close(self) -> None:
        """Stop accepting, end every connection (the proxied ones to viser too, so that viser, stopped
        after the gate, has no client of the gate left), stop the loop, and close it once its thread
        has finished. Idempotent; each wait is bounded by CLOSE_TIMEOUT s."""
        if self._closed:
            return
        self._closed = True
        done = asyncio.run_coroutine_threadsafe(self._shutdown(), self._loop)
        try:
            done.result(timeout=CLOSE_TIMEOUT)
        except Exception as exc:  # a stuck connection: stop the loop all the same
            done.cancel()
            log.warning("dashboard token gate: connections not ended within %.0f s (%r)", CLOSE_TIMEOUT, exc)
        self._stop_loop()

    async def _shutdown(self) -> None:
        self._server.close()  # accept no more
        for task in self._connections:
            task.cancel()
        # Every other task (the pipes, a handler accepted just before the close: it sees _closed and
        # ends), so that the loop stops with nothing pending.
        me = asyncio.current_task()
        while others := asyncio.all_tasks() - {me}:
            await asyncio.gather(*others, return_exceptions=True)
        await self._server.wait_closed()
        await self._loop.shutdown_asyncgens()
        await self._loop.shutdown_default_executor()  # the resolver's threads, for a host name

    def _stop_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=CLOSE_TIMEOUT)
        if self._thread.is_alive():
            # Closing a loop that still runs raises; leave the daemon thread to the interpreter's exit.
            log.warning("dashboard token gate: its thread did not stop within %.0f s", CLOSE_TIMEOUT)
            return
        self._loop.close()

    def _valid(self, offered: str | None) -> bool:
        return offered is not None and hmac.compare_digest(offered.encode(), self.token.encode())

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None  # start_server runs each handler in a task
        self._connections.add(task)
        task.add_done_callback(self._connections.discard)
        try:
            if self._closed:
                return  # accepted as close() began
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), HEAD_TIMEOUT)
            except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError):
                return
            await self._decide(head, reader, writer)
        except (ConnectionError, OSError):
            pass  # a client or viser went away: nothing to tell
        finally:
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()

    async def _decide(self, head: bytes, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        request_line, *header_lines = head.decode("latin-1").split("\r\n")
        method, _, rest = request_line.partition(" ")
        target = rest.rpartition(" ")[0] or rest
        headers: dict[str, str] = {}
        for line in header_lines:
            name, sep, value = line.partition(":")
            if sep:
                headers[name.strip().lower()] = value.strip()
        url = urlsplit(target)
        query = parse_qsl(url.query, keep_blank_values=True)
        from_query = next((v for k, v in query if k == "token"), None)
        cookie: str | None = None
        with contextlib.suppress(CookieError):
            jar = SimpleCookie(headers.get("cookie", ""))
            cookie = jar[TOKEN_COOKIE].value if TOKEN_COOKIE in jar else None
        upgrade = headers.get("upgrade", "").lower() == "websocket"
        if self._valid(from_query) and method == "GET" and not upgrade:
            clean = urlunsplit(("", "", url.path or "/", urlencode([(k, v) for k, v in query if k != "token"]), ""))
            writer.write(_response("303 See Other", {
                "Location": clean,
                "Set-Cookie": f"{TOKEN_COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/",
                "Cache-Control": "no-store"}))
            await writer.drain()
            return
        if not (self._valid(from_query) or self._valid(cookie)):
            self.refused += 1
            peer = writer.get_extra_info("peername")
            log.warning("dashboard: refused %s %s from %s without the token (%d refused so far)", method,
                        url.path[:80], peer[0] if peer else "?", self.refused)
            writer.write(_response("401 Unauthorized", {"Content-Type": "text/plain; charset=utf-8",
                                                        "Cache-Control": "no-store"},
                                   b"the dashboard needs its token: open the address uwbquad printed "
                                   b"(it ends in ?token=...)\n"))
            await writer.drain()
            return
        up_reader, up_writer = await asyncio.open_connection(*self.upstream)
        try:
            up_writer.write(head)
            await asyncio.gather(self._pipe(reader, up_writer), self._pipe(up_reader, writer))
        finally:
            up_writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await up_writer.wait_closed()

    @staticmethod
    async def _pipe(src: asyncio.StreamReader, dst: asyncio.StreamWriter) -> None:
        try:
            while chunk := await src.read(CHUNK):
                dst.write(chunk)
                await dst.drain()
        except (ConnectionError, OSError):
            pass
        finally:
            with contextlib.suppress(ConnectionError, OSError, RuntimeError):
                if dst.can_write_eof():
                    dst.write_eof()
