"""openpi's websocket policy protocol, served from a univlat checkpoint.

Handshake: the first frame to a new connection is the msgpack metadata map. Then per request:
a binary msgpack observation in, a binary msgpack reply out ({"actions": (H, A), "policy_timing",
"server_timing": {"infer_ms", "prev_total_ms"}}). A request that cannot be served gets a *text*
frame naming the problem (openpi's client raises it as RuntimeError) and the connection stays
open for the next one. `GET /healthz` answers OK. With an API key configured, the handshake
must carry `Authorization: Api-Key <key>` (what openpi's client sends) or it is refused (401).

Inference runs in a worker thread, so a slow or vanished client never stalls the others.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import threading
import time
import traceback
from http import HTTPStatus
from typing import Any

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from univlat.serve.schema import SchemaError
from univlat.serve.service import PolicyService
from univlat.serve.wire import WireError, packb, unpackb

log = logging.getLogger(__name__)
DEFAULT_PORT = 8000
MAX_REQUEST_BYTES = 32 * 2**20  # four 640 x 480 stereo frames fit comfortably
RESET = "__reset__"


def api_key_from_header(value: str | None) -> str | None:
    if not value:
        return None
    scheme, _, key = value.partition(" ")
    return key.strip() if scheme.lower() in ("api-key", "bearer") else value.strip()


class WebsocketPolicyServer:
    def __init__(self, service: PolicyService, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT, api_key: str | None = None,
                 max_request_bytes: int = MAX_REQUEST_BYTES) -> None:
        self.service, self.host, self.port = service, host, port
        self.api_key = api_key
        self.max_request_bytes = max_request_bytes
        self.errors = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()

    # ------------------------------------------------------------------ http side
    def _process_request(self, connection: ServerConnection, request: Any):
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            given = api_key_from_header(request.headers.get("Authorization"))
            if given is None or not hmac.compare_digest(given, self.api_key):
                log.warning("refused a connection from %s: wrong or missing API key",
                            connection.remote_address)
                return connection.respond(HTTPStatus.UNAUTHORIZED,
                                          "invalid or missing API key (Authorization: "
                                          "Api-Key <key>)\n")
        return None

    # ------------------------------------------------------------------ websocket side
    async def _reply_error(self, ws: ServerConnection, message: str) -> None:
        self.errors += 1
        log.warning("request from %s refused: %s", ws.remote_address, message)
        await ws.send(f"univlat server error: {message}")

    async def _handle(self, ws: ServerConnection) -> None:
        log.info("client connected: %s", ws.remote_address)
        prev_total_ms: float | None = None
        try:
            await ws.send(packb(self.service.metadata()))
            async for message in ws:
                t0 = time.perf_counter()
                if isinstance(message, str):
                    await self._reply_error(ws, "expected a binary msgpack frame, got text")
                    continue
                if len(message) > self.max_request_bytes:
                    await self._reply_error(ws, f"request of {len(message)} bytes exceeds the "
                                                f"limit of {self.max_request_bytes}")
                    continue
                try:
                    request = unpackb(message)
                    if isinstance(request, dict) and request.get(RESET) is True:
                        self.service.reset()
                        await ws.send(packb({"reset": True}))
                        continue
                    result = await asyncio.to_thread(self.service.infer, request)
                except (WireError, SchemaError) as err:
                    await self._reply_error(ws, str(err))
                    continue
                except Exception:  # a bug must not take the server down; the client sees it
                    log.exception("inference failed")
                    await self._reply_error(ws, traceback.format_exc())
                    continue
                infer_ms = (time.perf_counter() - t0) * 1e3
                result["server_timing"] = {"infer_ms": infer_ms}
                if prev_total_ms is not None:
                    result["server_timing"]["prev_total_ms"] = prev_total_ms
                await ws.send(packb(result))
                prev_total_ms = (time.perf_counter() - t0) * 1e3
        except ConnectionClosed:
            pass
        log.info("client disconnected: %s", ws.remote_address)

    async def serve_async(self) -> None:
        self._stop = asyncio.Event()
        # the protocol-level limit sits above ours, so an oversized request gets our error
        # reply; only frames beyond 4x the limit are cut off by the protocol itself (1009)
        async with serve(self._handle, self.host, self.port, compression=None,
                         max_size=4 * self.max_request_bytes,
                         process_request=self._process_request) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            log.info("serving %s on ws://%s:%d (api key %s)", self.service.name or "policy",
                     self.host, self.port, "required" if self.api_key else "off")
            self._ready.set()
            await self._stop.wait()

    def serve_forever(self) -> None:
        asyncio.run(self.serve_async())

    # ------------------------------------------------------------------ background use
    def start(self, timeout: float = 10.0) -> WebsocketPolicyServer:
        """Serve from a daemon thread; returns once listening (self.port is then bound)."""
        def run() -> None:
            self._loop = asyncio.new_event_loop()
            self._loop.run_until_complete(self.serve_async())

        self._thread = threading.Thread(target=run, name="univlat-ws-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError(f"websocket server did not start within {timeout} s")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=10)

    def __enter__(self) -> WebsocketPolicyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
