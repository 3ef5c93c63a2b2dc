"""The Klippy API socket's wire: JSON objects ended by 0x03 (Klipper's webhooks.py), and one client connection.

    encode(message) -> bytes      JSON (numpy values as Python ones, NaN and infinity as null) + ETX
    Framer().feed(data) -> [frame]  the complete frames in a byte stream, keeping the unfinished tail
    Connection(sock, server, number)  one client: its reader loop (frames to server.handle), replies,
                                    notifications, its subscription and templates
    RequestError                  a request that fails: sent back as Klipper's WebRequestError
"""

from __future__ import annotations

import json
import math
import socket
import threading
from typing import Protocol

import numpy as np

ETX = b"\x03"


class RequestHandler(Protocol):
    """What a Connection hands its frames to (frontends/api_socket.ApiServer)."""

    def handle(self, conn: Connection, frame: bytes) -> None: ...

    def forget(self, conn: Connection) -> None: ...


class RequestError(Exception):
    """A request that fails: its message goes back to the client as Klipper's WebRequestError."""


def jsonable(value):
    """value with numpy types as Python ones and NaN/inf as None (JSON that a browser can parse)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return [jsonable(v) for v in value.tolist()]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    return value


def encode(message: dict) -> bytes:
    return json.dumps(jsonable(message), allow_nan=False, separators=(",", ":")).encode() + ETX


class Framer:
    """Split a byte stream on ETX, keeping the unfinished tail."""

    def __init__(self):
        self._tail = b""

    def feed(self, data: bytes) -> list[bytes]:
        *frames, self._tail = (self._tail + data).split(ETX)
        return [f for f in frames if f.strip()]


class Connection:
    """One client: its socket, subscription and templates (Klipper keeps them per connection)."""

    def __init__(self, sock: socket.socket, server: RequestHandler, number: int):
        self.sock = sock
        self.server = server
        self.number = number
        self._send_lock = threading.Lock()
        self.closed = threading.Event()
        self.subscription: dict | None = None  # name -> fields (None: all)
        self.status_template: dict | None = None
        self.last_sent: dict = {}
        self.gcode_template: dict | None = None
        self.remote_methods: dict[str, dict] = {}

    def send(self, message: dict) -> None:
        if self.closed.is_set():
            return
        data = encode(message)
        try:
            with self._send_lock:
                self.sock.sendall(data)
        except OSError:
            self.close()

    def reply(self, req_id, result=None, error: str | None = None) -> None:
        if req_id is None:
            return  # a notification to the host gets no answer
        if error is not None:
            self.send({"id": req_id, "error": {"error": "WebRequestError", "message": error}})
        else:
            self.send({"id": req_id, "result": result if result is not None else {}})

    def notify(self, template: dict, params) -> None:
        message = dict(template)
        message["params"] = params
        self.send(message)

    def close(self) -> None:
        if self.closed.is_set():
            return
        self.closed.set()
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()

    def read_loop(self) -> None:
        framer = Framer()
        try:
            while not self.closed.is_set():
                try:
                    data = self.sock.recv(65536)
                except OSError:
                    break
                if not data:
                    break
                for frame in framer.feed(data):
                    self.server.handle(self, frame)
        finally:
            self.close()
            self.server.forget(self)
