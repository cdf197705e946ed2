"""Policy clients for the robot side: openpi's websocket protocol (and its metadata frame)."""

from __future__ import annotations

import logging
import time
from contextlib import ExitStack
from typing import Any

from websockets.exceptions import InvalidStatus
from websockets.sync.client import ClientConnection, connect

from univlat.serve.websocket_server import RESET
from univlat.serve.wire import packb, unpackb

log = logging.getLogger(__name__)


class ServerError(RuntimeError):
    """The server refused a request (its text reply is the message)."""


class WebsocketPolicyClient:
    def __init__(self, host: str = "127.0.0.1", port: int = 8000, api_key: str | None = None,
                 connect_timeout_s: float = 30.0) -> None:
        self.uri = f"ws://{host}:{port}"
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        deadline = time.monotonic() + connect_timeout_s
        waited = False
        while True:  # the server may still be loading its checkpoint
            try:
                self._stack = ExitStack()
                self._ws: ClientConnection = self._stack.enter_context(connect(
                    self.uri, compression=None, max_size=None, additional_headers=headers,
                    open_timeout=10))
                break
            except InvalidStatus:
                raise
            except OSError as err:
                if time.monotonic() > deadline:
                    raise ConnectionError(f"no policy server at {self.uri} after "
                                          f"{connect_timeout_s:.0f} s ({err})") from err
                if not waited:
                    log.info("waiting for the policy server at %s", self.uri)
                    waited = True
                time.sleep(0.2)
        self.metadata: dict[str, Any] = unpackb(self._ws.recv())

    def infer(self, observation: dict[str, Any], timeout_s: float | None = 30.0
              ) -> dict[str, Any]:
        self._ws.send(packb(observation))
        reply = self._ws.recv(timeout=timeout_s)
        if isinstance(reply, str):
            raise ServerError(reply)
        return unpackb(reply)

    def reset(self) -> None:
        self._ws.send(packb({RESET: True}))
        reply = self._ws.recv(timeout=30)
        if isinstance(reply, str):
            raise ServerError(reply)

    def close(self) -> None:
        self._stack.close()

    def __enter__(self) -> WebsocketPolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
