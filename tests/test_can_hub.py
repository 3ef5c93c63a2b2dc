"""The CAN hub: real python-can socketcand clients (and a hand-written raw TCP client) exchanging frames."""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest
from can.interfaces.socketcand.socketcand import (
    convert_ascii_message_to_can_message,
    convert_can_message_to_ascii_message,
)

from cdpr_printer.bus.hub import CanHub, frame_line, parse_send

ROOT = Path(__file__).resolve().parent.parent
GRACE_S = 0.05


def all_ready(hub: CanHub) -> bool:
    s = hub.stats
    return s.clients_ready == s.clients


def wait_for(predicate: Callable[[], bool], timeout_s: float = 2.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.002)


@pytest.fixture
def hub() -> Iterator[CanHub]:
    h = CanHub(join_grace_s=GRACE_S)
    h.start()
    yield h
    h.close()


@pytest.fixture
def open_bus(hub: CanHub) -> Iterator[Callable[[str], can.BusABC]]:
    """Open python-can socketcand buses on the hub; returns once each is past its grace time."""
    buses: list[can.BusABC] = []

    def _open(channel: str) -> can.BusABC:
        bus = can.Bus(interface="socketcand", channel=channel, host="127.0.0.1", port=hub.port, tcp_tune=True)
        buses.append(bus)
        wait_for(lambda: all_ready(hub))  # the handshake is done, so the hub counts this client
        return bus

    yield _open
    for b in buses:
        b.shutdown()


class RawClient:
    """A socketcand client by hand: handshake, then raw bytes either way."""

    def __init__(self, port: int, channel: str = "can0", rcvbuf: int | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock.settimeout(2.0)
        self.sock.connect(("127.0.0.1", port))
        self.buf = b""
        assert self.read_token() == b"< hi >"
        self.sock.sendall(f"< open {channel} >".encode())
        assert self.read_token() == b"< ok >"
        self.sock.sendall(b"< rawmode >")
        assert self.read_token() == b"< ok >"

    def read_token(self) -> bytes:
        while b">" not in self.buf:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("closed by the hub")
            self.buf += chunk
        end = self.buf.index(b">") + 1
        token, self.buf = self.buf[:end].strip(), self.buf[end:]
        return token

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def raw_client(hub: CanHub) -> Iterator[Callable[..., RawClient]]:
    clients: list[RawClient] = []

    def _open(channel: str = "can0", rcvbuf: int | None = None) -> RawClient:
        c = RawClient(hub.port, channel, rcvbuf)
        clients.append(c)
        wait_for(lambda: all_ready(hub))
        return c

    yield _open
    for c in clients:
        c.close()


def msg(can_id: int, data: bytes, extended: bool = False) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=extended)


# --- the wire format against python-can's own converters ------------------------------------------------


@pytest.mark.parametrize(("can_id", "data", "extended"), [
    (0x080, b"", False), (0x201, b"\x0f", False), (0x7FF, bytes(range(0xF8, 0x100)), False),
    (0x1FFFFFFF, b"\x00\x01", True), (0x123, b"\xab\x00\xcd", True),
])
def test_send_and_frame_lines_round_trip_through_python_cans_converters(can_id, data, extended):
    line = convert_can_message_to_ascii_message(msg(can_id, data, extended))
    assert line.startswith("< send ") and line.endswith(" >")
    id_out, parsed = parse_send(line[1:-1].split()[1:])
    assert parsed == data
    assert len(id_out) == (8 if extended else 3)
    frame = frame_line(id_out, parsed, 1700000000.123456)
    back = convert_ascii_message_to_can_message(frame.decode("ascii"))
    assert (back.arbitration_id, bytes(back.data), back.is_extended_id, back.dlc) == (can_id, data, extended, len(data))
    assert back.timestamp == pytest.approx(1700000000.123456, abs=1e-6)


def test_a_zero_length_frame_line_has_two_spaces_and_parses_to_empty_data():
    frame = frame_line(b"080", b"", 1700000000.123456)
    assert frame == b"< frame 080 1700000000.123456  >"
    back = convert_ascii_message_to_can_message(frame.decode("ascii"))
    assert bytes(back.data) == b"" and back.dlc == 0 and back.arbitration_id == 0x80


@pytest.mark.parametrize("args", [
    [], ["123"], ["12G", "1", "1"], ["1234", "1", "1"], ["800", "0"], ["20000000", "0"], ["123", "9"] + ["1"] * 9,
    ["123", "2", "1"], ["123", "1", "1", "2"], ["123", "1", "100"], ["0x1", "0"], ["123", "1", "+1"],
])
def test_malformed_send_arguments_are_refused(args):
    with pytest.raises(ValueError):
        parse_send(args)


# --- python-can clients through the hub ----------------------------------------------------------------


def test_a_frame_reaches_the_others_on_its_bus_only(hub, open_bus):
    a, b, other = open_bus("can0"), open_bus("can0"), open_bus("can1")
    a.send(msg(0x181, b"\x01\x02\x03"))
    got = b.recv(timeout=1.0)
    assert got is not None
    assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (0x181, b"\x01\x02\x03", False)
    assert abs(got.timestamp - time.time()) < 1.0
    assert a.recv(timeout=0.05) is None
    assert other.recv(timeout=0.05) is None
    other.send(msg(0x701, b"\x05"))
    assert a.recv(timeout=0.05) is None and b.recv(timeout=0.05) is None
    s = hub.stats
    assert (s.frames_received, s.frames_delivered, s.clients) == (2, 1, 3)


def test_extended_zero_length_and_eight_byte_frames(open_bus):
    a, b = open_bus("can0"), open_bus("can0")
    sent = [msg(0x1ABCDEF0, b"\xde\xad", extended=True), msg(0x080, b""), msg(0x7FF, bytes(range(8))),
            msg(0x5, b"\x00", extended=True)]
    for m in sent:
        a.send(m)
    for m in sent:
        got = b.recv(timeout=1.0)
        assert got is not None
        assert (got.arbitration_id, bytes(got.data), got.is_extended_id, got.dlc) == (
            m.arbitration_id, bytes(m.data), m.is_extended_id, m.dlc)


def test_frames_both_ways_keep_their_order(open_bus):
    a, b = open_bus("can0"), open_bus("can0")
    n = 500
    for i in range(n):
        a.send(msg(0x200 + i % 4, i.to_bytes(2, "little")))
        b.send(msg(0x180 + i % 4, i.to_bytes(2, "little"), extended=True))
    for rx, extended in ((b, False), (a, True)):
        got = [rx.recv(timeout=1.0) for _ in range(n)]
        assert all(g is not None and g.is_extended_id == extended for g in got)
        assert [int.from_bytes(g.data, "little") for g in got] == list(range(n))


def test_a_client_joining_while_frames_flow_gets_through_its_handshake(hub, open_bus):
    a = open_bus("can0")
    stop = threading.Event()

    def chatter() -> None:
        while not stop.is_set():
            a.send(msg(0x080, b""))
            time.sleep(0.0002)

    t = threading.Thread(target=chatter, daemon=True)
    t.start()
    try:
        late = [open_bus("can0") for _ in range(4)]  # would raise CanError if a frame came with the '< ok >'
        for bus in late:
            assert bus.recv(timeout=1.0) is not None
    finally:
        stop.set()
        t.join()
    assert hub.stats.frames_dropped > 0


def test_a_client_that_disconnects_does_not_break_the_others(hub, open_bus, raw_client):
    a, b, c = open_bus("can0"), open_bus("can0"), open_bus("can0")
    c.shutdown()
    half = raw_client("can0")
    half.sock.sendall(b"< send 12")  # a command cut by the disconnect
    half.close()
    wait_for(lambda: hub.stats.clients == 2)
    a.send(msg(0x301, b"\x11"))
    got = b.recv(timeout=1.0)
    assert got is not None and bytes(got.data) == b"\x11"
    b.send(msg(0x302, b"\x22"))
    got = a.recv(timeout=1.0)
    assert got is not None and bytes(got.data) == b"\x22"


# --- stream parsing, with a raw client ----------------------------------------------------------------


def test_a_command_split_byte_by_byte_still_delivers_one_frame(raw_client, open_bus):
    b = open_bus("can0")
    raw = raw_client("can0")
    for ch in b"< send 1A2 3 f 0 aa >":
        raw.sock.send(bytes([ch]))
        time.sleep(0.001)
    got = b.recv(timeout=1.0)
    assert got is not None
    assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (0x1A2, b"\x0f\x00\xaa", False)
    assert b.recv(timeout=0.05) is None


def test_several_commands_in_one_write_and_frames_to_a_raw_client(raw_client, open_bus):
    a = open_bus("can0")
    raw = raw_client("can0")
    raw.sock.sendall(b"< echo >< send 001 0 >< send 00000002 1 7 >")
    assert raw.read_token() == b"< echo >"
    assert [a.recv(timeout=1.0).arbitration_id for _ in range(2)] == [0x001, 0x002]
    a.send(msg(0x080, b""))
    a.send(msg(0x1FFFFFFF, b"\x01\xab", extended=True))
    tokens = [raw.read_token() for _ in range(2)]
    assert tokens[0].startswith(b"< frame 080 ") and tokens[0].endswith(b"  >")
    assert tokens[1].startswith(b"< frame 1FFFFFFF ") and tokens[1].endswith(b" 01AB >")


def test_a_malformed_or_unknown_command_is_ignored_and_the_connection_stays_usable(hub, raw_client, open_bus,
                                                                                   caplog):
    b = open_bus("can0")
    raw = raw_client("can0")
    with caplog.at_level(logging.WARNING, logger="cdpr_printer.bus.hub"):
        raw.sock.sendall(b"< send 12G 1 1 >< bogus 1 2 >< send 123 2 1 >junk< >< open can1 >")
        raw.sock.sendall(b"< echo >")
        assert raw.read_token() == b"< echo >"
    texts = [r.getMessage() for r in caplog.records if r.name == "cdpr_printer.bus.hub"]
    port = raw.sock.getsockname()[1]
    for needle in ("send 12G 1 1", "bogus 1 2", "send 123 2 1", "junk", "open can1"):
        assert any(needle in t and f":{port}" in t for t in texts), needle
    assert b.recv(timeout=0.05) is None
    raw.sock.sendall(b"< send 123 1 ab >")
    got = b.recv(timeout=1.0)
    assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x123, b"\xab")
    assert hub.stats.frames_received == 1


def test_a_command_without_an_end_over_4096_bytes_closes_that_client(hub, raw_client, open_bus):
    b = open_bus("can0")
    raw = raw_client("can0")
    raw.sock.sendall(b"< send " + b"1" * 5000)
    with pytest.raises(ConnectionError):
        raw.read_token()
    wait_for(lambda: hub.stats.clients == 1)
    other = raw_client("can0")
    other.sock.sendall(b"< send 100 0 >")
    assert b.recv(timeout=1.0).arbitration_id == 0x100


def test_a_client_that_does_not_read_is_dropped():
    with CanHub(join_grace_s=GRACE_S, max_output_bytes=64 * 1024) as hub:
        sender = RawClient(hub.port)
        sleeper = RawClient(hub.port, rcvbuf=4096)
        wait_for(lambda: hub.stats.clients_ready == 2)
        block = b"< send 7FF 8 1 2 3 4 5 6 7 8 >" * 1000
        try:
            for _ in range(200):
                sender.sock.sendall(block)
                if hub.stats.clients == 1:
                    break
            wait_for(lambda: hub.stats.clients == 1)
        finally:
            sender.close()
            sleeper.close()


# --- lifecycle ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.10", "::1", "example.com", ""])
def test_a_non_loopback_host_is_refused(host):
    with pytest.raises(ValueError, match=repr(host).replace("[", r"\[").replace(".", r"\.")):
        CanHub(host=host)


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "127.0.0.2"])
def test_loopback_hosts_are_accepted(host):
    with CanHub(host=host) as hub:
        assert hub.port > 0
        with socket.create_connection((hub.host, hub.port), timeout=1.0) as s:
            assert s.recv(256) == b"< hi >"


def test_close_is_idempotent_and_then_nothing_listens():
    hub = CanHub()
    hub.start()
    port = hub.port
    c = RawClient(port)
    hub.close()
    hub.close()
    assert c.sock.recv(256) == b""
    c.close()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1.0)
    with pytest.raises(RuntimeError):
        hub.start()
    CanHub().close()  # never started


def test_main_runs_a_hub_in_the_foreground_until_ctrl_c():
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.Popen([sys.executable, "-m", "cdpr_printer.bus.hub", "--port", "0"], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert "CAN hub" in line, line + proc.stderr.read()
        port = int(line.split("127.0.0.1:")[1].split(";")[0])
        a = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port, tcp_tune=True)
        b = can.Bus(interface="socketcand", channel="can0", host="127.0.0.1", port=port, tcp_tune=True)
        try:
            time.sleep(2 * GRACE_S)
            a.send(msg(0x123, b"\x01"))
            got = b.recv(timeout=1.0)
            assert got is not None and bytes(got.data) == b"\x01"
        finally:
            a.shutdown()
            b.shutdown()
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=5.0)
        assert proc.returncode == 0
        assert "1 frames received, 1 delivered" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
