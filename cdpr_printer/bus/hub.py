"""A CAN hub on loopback TCP that speaks socketcand's raw mode, so python-can clients in separate processes share buses.

    hub = CanHub(host="127.0.0.1", port=0, join_grace_s=0.05, max_output_bytes=1 << 20)
                               refuses a non-loopback host (ValueError)
    hub.start() -> None        bind, listen, serve in one daemon thread (selectors, non-blocking sockets)
    hub.port -> int            the bound port (ephemeral when port=0)
    hub.stats -> HubStats      frames_received, frames_delivered, frames_dropped, clients, clients_ready
    hub.close() -> None        stop the thread, close every socket (idempotent); `with CanHub() as hub:` too
    python -m cdpr_printer.bus.hub [--host 127.0.0.1] [--port N]      a hub in the foreground until Ctrl-C

A client is python-can's `can.Bus(interface="socketcand", channel=NAME, host="127.0.0.1", port=hub.port,
tcp_tune=True)`. Every frame a client sends on bus NAME is delivered, in order, to every other client in raw
mode on the same NAME, never back to the sender: a CAN bus between the master and simulated drives running in
another process, as real drives would be.

The subset of the socketcand protocol implemented (ASCII, every command in `<` ... `>`):
    hub -> client on accept      `< hi >`
    `< open NAME >`              -> `< ok >`   attach bus NAME (any name; a bus exists while someone uses it)
    `< rawmode >`                -> `< ok >`   receive the bus's frames from now on (after the grace time)
    `< send ID LEN B0 B1 ... >`  a frame: ID hex, 1-3 digits standard (11-bit), 8 digits extended (29-bit);
                                 LEN hex 0..8; bytes hex without zero padding (`f`), as python-can writes them
    `< echo >`                   -> `< echo >` (a ping)
    hub -> others                `< frame ID SECS.USECS DATAHEX >`: ID upper-case hex, 3 or 8 digits as
                                 received; SECS.USECS the hub's time.time() with 6 decimals; DATAHEX two digits a
                                 byte, contiguous, empty for a zero-length frame (`< frame 080 1700000000.123456  >`
                                 for a SYNC, the two spaces are what python-can's parser needs)
Commands may arrive split over TCP reads or several in one read; a malformed or unknown command is logged
(warning, logger `cdpr_printer.bus.hub`) and ignored; more than 4096 bytes without a closing `>` closes that
client, as does more than 1 MiB of output it does not read. Remote, error and CAN FD frames are not carried.

The grace-time trap: python-can's client reads each handshake reply with a single `recv(256)` and compares it
to `< ok >` exactly, so a frame arriving in the same TCP segment as the rawmode `< ok >` fails its constructor
(CanError "Expected '< ok >' got ..."). The hub therefore sends a client no frame until `join_grace_s` after its
rawmode `< ok >`; frames for it in that time are dropped (counted in `stats.frames_dropped`), as a CAN node
that has just joined misses what went before. Wait for `stats.clients_ready` (or the grace time) before
relying on a new client hearing everything.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import selectors
import socket
import string
import threading
import time
from dataclasses import dataclass, field

log = logging.getLogger("cdpr_printer.bus.hub")

JOIN_GRACE_S = 0.05
MAX_COMMAND_BYTES = 4096
MAX_OUTPUT_BYTES = 1 << 20
_RECV_BYTES = 65536
_HEX = frozenset(string.hexdigits)
_HI = b"< hi >"
_OK = b"< ok >"
_ECHO = b"< echo >"


@dataclass(frozen=True)
class HubStats:
    """A snapshot: frames received from clients, frame copies delivered and dropped (grace time), clients."""

    frames_received: int
    frames_delivered: int
    frames_dropped: int
    clients: int
    clients_ready: int


@dataclass(eq=False)
class _Client:
    sock: socket.socket
    addr: str
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    bus: str | None = None
    raw: bool = False
    ready_at: float = float("inf")  # time.monotonic() from which frames are delivered
    writing: bool = False  # registered for EVENT_WRITE
    closed: bool = False


def _loopback(host: str) -> str:
    """The IPv4 loopback address to bind for `host`, or ValueError."""
    if host == "localhost":
        return "127.0.0.1"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"CanHub host {host!r} is not a loopback address (127.0.0.0/8 or 'localhost')") from None
    if ip.version != 4 or not ip.is_loopback:
        raise ValueError(f"CanHub host {host!r} is not a loopback address (127.0.0.0/8 or 'localhost')")
    return str(ip)


def _hex(token: str, max_digits: int) -> int:
    if not token or len(token) > max_digits or not _HEX.issuperset(token):
        raise ValueError(token)
    return int(token, 16)


def parse_send(args: list[str]) -> tuple[bytes, bytes]:
    """`ID LEN B0 ...` of a `< send >` -> (ID as forwarded, upper-case ASCII; data). ValueError if malformed."""
    if len(args) < 2:
        raise ValueError("missing ID or LEN")
    id_token = args[0]
    if len(id_token) == 8:
        can_id = _hex(id_token, 8)
        if can_id > 0x1FFFFFFF:
            raise ValueError(f"extended id {id_token} above 1FFFFFFF")
        id_out = b"%08X" % can_id
    else:
        can_id = _hex(id_token, 3)
        if can_id > 0x7FF:
            raise ValueError(f"standard id {id_token} above 7FF")
        id_out = b"%03X" % can_id
    length = _hex(args[1], 2)
    if length > 8:
        raise ValueError(f"LEN {args[1]} above 8")
    if len(args) - 2 != length:
        raise ValueError(f"LEN {length} but {len(args) - 2} data bytes")
    return id_out, bytes(_hex(b, 2) for b in args[2:])


def frame_line(id_out: bytes, data: bytes, t_s: float) -> bytes:
    """`< frame ID SECS.USECS DATAHEX >` as socketcand sends it in raw mode."""
    return b"< frame %s %.6f %s >" % (id_out, t_s, data.hex().upper().encode("ascii"))


class CanHub:
    """Serve socketcand raw mode on a loopback port; see the module docstring."""

    def __init__(self, host: str = "127.0.0.1", port: int = 0, join_grace_s: float = JOIN_GRACE_S,
                 max_output_bytes: int = MAX_OUTPUT_BYTES):
        self._host = _loopback(host)
        self._requested_port = int(port)
        self.join_grace_s = float(join_grace_s)
        self.max_output_bytes = int(max_output_bytes)
        self._sel: selectors.DefaultSelector | None = None
        self._listener: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._port: int | None = None
        self._stop = False
        self._closed = False
        self._close_lock = threading.Lock()
        self._clients_lock = threading.Lock()  # guards _clients and _buses against stats() in another thread
        self._clients: dict[socket.socket, _Client] = {}
        self._buses: dict[str, list[_Client]] = {}  # raw-mode clients per bus name
        self._dirty: dict[_Client, None] = {}  # clients with fresh output, flushed once a select round
        self._frames_received = 0
        self._frames_delivered = 0
        self._frames_dropped = 0

    # --- lifecycle ------------------------------------------------------------------------------------

    def start(self) -> None:
        if self._closed:
            raise RuntimeError("CanHub is closed")
        if self._thread is not None:
            raise RuntimeError("CanHub already started")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            listener.bind((self._host, self._requested_port))
            listener.listen(64)
            listener.setblocking(False)
        except OSError:
            listener.close()
            raise
        self._listener = listener
        self._port = listener.getsockname()[1]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(listener, selectors.EVENT_READ, None)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._thread = threading.Thread(target=self._serve, name=f"can-hub:{self._port}", daemon=True)
        self._thread.start()
        log.info("CAN hub listening on %s:%d", self._host, self._port)

    @property
    def port(self) -> int:
        if self._port is None:
            raise RuntimeError("CanHub not started")
        return self._port

    @property
    def host(self) -> str:
        return self._host

    @property
    def stats(self) -> HubStats:
        now = time.monotonic()
        with self._clients_lock:
            clients = len(self._clients)
            ready = sum(1 for c in self._clients.values() if c.raw and now >= c.ready_at)
        return HubStats(self._frames_received, self._frames_delivered, self._frames_dropped, clients, ready)

    def close(self) -> None:
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._stop = True
        if self._thread is not None:
            try:
                self._wake_w.send(b"x")  # type: ignore[union-attr]
            except OSError:
                pass
            self._thread.join(timeout=5.0)
        for c in list(self._clients.values()):
            self._drop(c)
        for s in (self._listener, self._wake_r, self._wake_w):
            if s is not None:
                s.close()
        if self._sel is not None:
            self._sel.close()

    def __enter__(self) -> CanHub:
        if self._thread is None:
            self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- the server thread ----------------------------------------------------------------------------

    def _serve(self) -> None:
        sel = self._sel
        assert sel is not None
        while not self._stop:
            try:
                events = sel.select(timeout=1.0)
            except OSError:
                if self._stop:
                    return
                raise
            for key, mask in events:
                if self._stop:
                    return
                obj = key.fileobj
                if obj is self._listener:
                    self._accept()
                    continue
                if obj is self._wake_r:
                    try:
                        self._wake_r.recv(64)  # type: ignore[union-attr]
                    except OSError:
                        pass
                    continue
                c: _Client = key.data
                if c.closed:
                    continue
                try:
                    if mask & selectors.EVENT_WRITE:
                        self._flush(c)
                    if mask & selectors.EVENT_READ and not c.closed:
                        self._read(c)
                except Exception:  # one misbehaving client must not stop the hub
                    log.exception("CAN hub: client %s failed; dropped", c.addr)
                    self._drop(c)
            if self._dirty:
                dirty = list(self._dirty)
                self._dirty.clear()
                for c in dirty:
                    if not c.closed:
                        self._flush(c)

    def _accept(self) -> None:
        assert self._listener is not None and self._sel is not None
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                log.warning("CAN hub: accept failed: %s", e)
                return
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(sock, f"{addr[0]}:{addr[1]}")
            with self._clients_lock:
                self._clients[sock] = c
            self._sel.register(sock, selectors.EVENT_READ, c)
            log.debug("CAN hub: client %s connected", c.addr)
            self._queue(c, _HI)

    def _read(self, c: _Client) -> None:
        try:
            chunk = c.sock.recv(_RECV_BYTES)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)
            return
        if not chunk:
            self._drop(c)
            return
        buf = c.inbuf
        buf += chunk
        pos = 0
        n = len(buf)
        while pos < n:
            start = buf.find(b"<", pos)
            if start < 0:
                junk = bytes(buf[pos:])
                pos = n
                if junk.strip():
                    log.warning("CAN hub: client %s: text outside < >, ignored: %r", c.addr, junk)
                break
            if start > pos and buf[pos:start].strip():
                log.warning("CAN hub: client %s: text outside < >, ignored: %r", c.addr, bytes(buf[pos:start]))
            end = buf.find(b">", start)
            if end < 0:
                pos = start
                break
            self._command(c, bytes(buf[start + 1 : end]))
            pos = end + 1
            if c.closed:
                return
        del buf[:pos]
        if len(buf) > MAX_COMMAND_BYTES:
            log.warning("CAN hub: client %s sent %d bytes without a closing '>'; closed", c.addr, len(buf))
            self._drop(c)

    def _command(self, c: _Client, body: bytes) -> None:
        text = body.decode("ascii", errors="replace")
        words = text.split()
        if not words:
            log.warning("CAN hub: client %s: empty command '<%s>', ignored", c.addr, text)
            return
        cmd = words[0]
        if cmd == "send":
            if c.bus is None:
                log.warning("CAN hub: client %s: '<%s>' before '< open NAME >', ignored", c.addr, text)
                return
            try:
                id_out, data = parse_send(words[1:])
            except ValueError as e:
                log.warning("CAN hub: client %s: malformed '<%s>' (%s), ignored", c.addr, text, e)
                return
            self._forward(c, frame_line(id_out, data, time.time()))
        elif cmd == "open":
            if len(words) != 2:
                log.warning("CAN hub: client %s: malformed '<%s>', ignored", c.addr, text)
            elif c.bus is not None:
                log.warning("CAN hub: client %s: '<%s>' but bus %s is open, ignored", c.addr, text, c.bus)
            else:
                c.bus = words[1]
                self._queue(c, _OK)
        elif cmd == "rawmode":
            if len(words) != 1 or c.bus is None or c.raw:
                log.warning("CAN hub: client %s: '<%s>' unexpected (bus %s, raw %s), ignored", c.addr, text,
                            c.bus, c.raw)
                return
            self._queue(c, _OK)
            self._flush(c)  # out before any frame, and the grace time counts from here
            if c.closed:
                return
            with self._clients_lock:
                c.raw = True
                c.ready_at = time.monotonic() + self.join_grace_s
                self._buses.setdefault(c.bus, []).append(c)
        elif cmd == "echo":
            self._queue(c, _ECHO)
        else:
            log.warning("CAN hub: client %s: unknown command '<%s>', ignored", c.addr, text)

    def _forward(self, sender: _Client, line: bytes) -> None:
        self._frames_received += 1
        peers = self._buses.get(sender.bus)  # type: ignore[arg-type]
        if not peers:
            return
        now = time.monotonic()
        slow: list[_Client] = []
        for p in peers:
            if p is sender:
                continue
            if now < p.ready_at:
                self._frames_dropped += 1
                continue
            p.outbuf += line
            self._frames_delivered += 1
            self._dirty[p] = None
            if len(p.outbuf) > self.max_output_bytes:
                slow.append(p)
        for p in slow:
            log.warning("CAN hub: client %s has %d bytes unread (over %d): not reading; dropped", p.addr,
                        len(p.outbuf), self.max_output_bytes)
            self._drop(p)

    def _queue(self, c: _Client, data: bytes) -> None:
        c.outbuf += data
        self._dirty[c] = None

    def _flush(self, c: _Client) -> None:
        if c.closed:
            return
        if c.outbuf:
            try:
                sent = c.sock.send(c.outbuf)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                self._drop(c)
                return
            del c.outbuf[:sent]
        want_write = bool(c.outbuf)
        if want_write != c.writing:
            c.writing = want_write
            mask = selectors.EVENT_READ | (selectors.EVENT_WRITE if want_write else 0)
            self._sel.modify(c.sock, mask, c)  # type: ignore[union-attr]

    def _drop(self, c: _Client) -> None:
        if c.closed:
            return
        c.closed = True
        with self._clients_lock:
            self._clients.pop(c.sock, None)
            if c.raw and c.bus is not None:
                peers = self._buses.get(c.bus)
                if peers is not None:
                    if c in peers:
                        peers.remove(c)
                    if not peers:
                        del self._buses[c.bus]
        self._dirty.pop(c, None)
        try:
            if self._sel is not None:
                self._sel.unregister(c.sock)
        except (KeyError, ValueError, RuntimeError):
            pass
        c.sock.close()
        log.debug("CAN hub: client %s disconnected", c.addr)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m cdpr_printer.bus.hub",
                                description="A CAN hub speaking socketcand raw mode on loopback TCP.")
    p.add_argument("--host", default="127.0.0.1", help="loopback address to bind (default: 127.0.0.1)")
    p.add_argument("--port", type=int, default=0, help="TCP port (default: 0, an ephemeral port)")
    p.add_argument("--join-grace-s", type=float, default=JOIN_GRACE_S,
                   help=f"seconds after rawmode before a client gets frames (default: {JOIN_GRACE_S})")
    p.add_argument("-v", "--verbose", action="store_true", help="log client connects and disconnects")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        hub = CanHub(args.host, args.port, join_grace_s=args.join_grace_s)
    except ValueError as e:
        p.error(str(e))
    with hub:
        print(f"CAN hub (socketcand raw mode) on {hub.host}:{hub.port}; Ctrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            s = hub.stats
            print(f"\nstopped: {s.frames_received} frames received, {s.frames_delivered} delivered, "
                  f"{s.frames_dropped} dropped", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
