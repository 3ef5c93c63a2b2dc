"""Simulated drives in a process of their own (`bus.sim_process: true`), reached over socketcand.

    SimulatedDrivesProcess(bus_cfg: Bus, motor: Motor, servo: Servo, *, faults=(), start_timeout_s=60.0)
        .bus_factory(channel: BusChannel) -> can.BusABC   the master's end of a channel (for DriveBus.open)
        .port                                              the hub's TCP port on 127.0.0.1
        .initial_position_rad                              settable before the master starts; reads the true angles
        .position_rad -> (n,) rad                          the true winch angles now
        .set_cable_load(torque_nm, delay_s=None)           the load torque of the cable axes (as SimulatedDrives)
        .stats() -> dict                                   sync_count, saturated_periods, emcy, states
        .close()                                           stop the process (idempotent)

As real drives would be, the simulated drives live in another process and meet the master only on the CAN
bus. The child process runs a `CanHub` (socketcand's raw mode on 127.0.0.1, an ephemeral port), opens one
python-can `socketcand` Bus per channel for the drives, with a `can.Notifier` each feeding one queue, and
runs `SimulatedDrives` on the wall clock: each frame is handled as it arrives, a SYNC steps the motors one
period, heartbeats go out on time. The master opens its own `socketcand` Buses to the hub, so the run takes
the hardware path: receive threads, the cycle thread, the real clock. `--sim-fault` times count from the
child's start.

The parent talks to the child over a socket pair wrapped in multiprocessing `Connection`s, for what a test
bench would set by hand: where the winches stand, the load on them, and where they are (the simulated world's
memory, `sim_world.json`). The child is a fresh interpreter, `python -m cdpr_printer.sim.process --fd N`
(no fork of a process that has threads, and no re-import of the caller's main script as multiprocessing's
"spawn" would do); its first message is the configuration, and it stops when the connection closes.
"""

from __future__ import annotations

import argparse
import logging
import queue
import socket
import subprocess
import sys
import threading
import time
from multiprocessing.connection import Connection

import can
import numpy as np

from cdpr_printer.bus.clock import RealClock
from cdpr_printer.bus.hub import JOIN_GRACE_S, CanHub
from cdpr_printer.config.machine import Bus, BusChannel, Motor, Servo
from cdpr_printer.errors import DriveFault

LOG = logging.getLogger(__name__)
HUB_HOST = "127.0.0.1"
IDLE_WAIT_S = 0.002  # the child wakes at least this often, for heartbeats and consumer checks
REPLY_TIMEOUT_S = 10.0


def _quiet_socketcand_client() -> None:
    # python-can's socketcand client warns on every TCP read that ends inside a frame: ordinary traffic
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)


def _socketcand_bus(channel: str, port: int) -> can.BusABC:
    return can.Bus(interface="socketcand", channel=channel, host=HUB_HOST, port=port, tcp_tune=True)


class _SinceStart(RealClock):
    """Wall time from the child's start (so `--sim-fault KIND:NODE@SECONDS` counts from there)."""

    def __init__(self):
        super().__init__()
        self._t0 = time.perf_counter()

    def now(self) -> float:
        return time.perf_counter() - self._t0

    def sleep_until(self, t_s: float) -> None:
        super().sleep_until(t_s + self._t0)


class _Enqueue(can.Listener):
    def __init__(self, name: str, q: queue.SimpleQueue):
        self.name, self.q = name, q

    def on_message_received(self, msg: can.Message) -> None:
        self.q.put((self.name, msg))


def main(argv=None) -> None:
    """The child process: `python -m cdpr_printer.sim.process --fd N` (N: its end of the socket pair)."""
    p = argparse.ArgumentParser(prog="python -m cdpr_printer.sim.process", description=__doc__.splitlines()[0])
    p.add_argument("--fd", type=int, required=True, help="the connected socket to the parent")
    args = p.parse_args(argv)
    conn = Connection(args.fd)
    try:
        bus_cfg, motor, servo, faults = conn.recv()
    except EOFError:
        return
    _child_main(conn, bus_cfg, motor, servo, faults)


def _child_main(conn, bus_cfg: Bus, motor: Motor, servo: Servo, faults: tuple) -> None:
    """Hub, drives, and the loop that feeds them frames and control requests."""
    from cdpr_printer.sim.drives import SimulatedDrives

    _quiet_socketcand_client()
    hub = CanHub(HUB_HOST, 0)
    sim = None
    notifiers = []
    try:
        hub.start()
        sim = SimulatedDrives(bus_cfg, motor, servo, _SinceStart(), faults=faults,
                              bus_factory=lambda ch: _socketcand_bus(ch.channel, hub.port))
        q: queue.SimpleQueue = queue.SimpleQueue()
        notifiers = [can.Notifier(bus, [_Enqueue(name, q)], 0.1) for name, bus in sim.buses()]
    except Exception as e:
        conn.send(("error", f"{type(e).__name__}: {e}"))
        hub.close()
        return
    conn.send(("ready", hub.port))

    def control() -> None:
        while True:
            try:
                request = conn.recv()
            except (EOFError, OSError):
                request = ("close", ())
            q.put((None, request))
            if request[0] == "close":
                return

    threading.Thread(target=control, name="sim-control", daemon=True).start()
    try:
        while True:
            frames, requests = [], []
            try:
                item = q.get(timeout=IDLE_WAIT_S)
                while True:
                    if item[0] is None:
                        requests.append(item[1])
                    else:
                        frames.append(item)
                    item = q.get_nowait()
            except queue.Empty:
                pass
            sim.process(frames)
            for op, args in requests:
                if op == "close":
                    return
                try:
                    conn.send(("ok", _control(sim, op, args)))
                except Exception as e:  # a bad request: the parent raises it
                    conn.send(("error", f"{op}: {type(e).__name__}: {e}"))
    finally:
        for n in notifiers:
            n.stop(0.5)
        sim.close()
        hub.close()


def _control(sim, op: str, args: tuple):
    if op == "place":
        sim.initial_position_rad = np.asarray(args[0], dtype=float)
        return None
    if op == "load":
        torque, at = args
        sim.set_cable_load(np.asarray(torque, dtype=float), None if at is None else at - time.monotonic())
        return None
    if op == "position":
        return sim.position_rad.tolist()
    if op == "stats":
        return {"sync_count": sim.sync_count, "saturated_periods": sim.model.saturated_periods,
                "emcy": sim.emcy_sent, "states": [st.value for st in sim.cia_state]}
    raise ValueError(f"unknown request {op!r}")


class SimulatedDrivesProcess:
    """The parent's handle on the simulated drives' process; see the module docstring."""

    def __init__(self, bus_cfg: Bus, motor: Motor, servo: Servo, *, faults=(), start_timeout_s: float = 60.0):
        _quiet_socketcand_client()
        self.bus_cfg = bus_cfg
        self.n = len(bus_cfg.axes)
        self._lock = threading.Lock()
        mine, theirs = socket.socketpair()
        self._proc = subprocess.Popen([sys.executable, "-m", "cdpr_printer.sim.process", "--fd", str(theirs.fileno())],
                                      pass_fds=(theirs.fileno(),))
        theirs.close()
        self._conn = Connection(mine.detach())
        self._closed = False
        self._conn.send((bus_cfg, motor, servo, tuple(faults)))
        if not self._conn.poll(start_timeout_s):
            self.close()
            raise DriveFault(f"the simulated drives' process did not start within {start_timeout_s:g} s")
        kind, value = self._conn.recv()
        if kind != "ready":
            self.close()
            raise DriveFault(f"the simulated drives' process failed to start: {value}")
        self.port = int(value)
        LOG.info("simulated drives in process %d, CAN hub on %s:%d", self._proc.pid, HUB_HOST, self.port)

    def bus_factory(self, channel: BusChannel) -> can.BusABC:
        bus = _socketcand_bus(channel.channel, self.port)
        time.sleep(2 * JOIN_GRACE_S)  # the hub holds back frames for a new client this long
        return bus

    def _call(self, op: str, *args):
        with self._lock:
            if self._closed:
                raise DriveFault("the simulated drives' process is closed")
            if self._proc.poll() is not None:
                raise DriveFault(f"the simulated drives' process has died (exit code {self._proc.returncode})")
            self._conn.send((op, args))
            if not self._conn.poll(REPLY_TIMEOUT_S):
                raise DriveFault(f"the simulated drives' process did not answer {op!r} within {REPLY_TIMEOUT_S:g} s")
            kind, value = self._conn.recv()
        if kind != "ok":
            raise DriveFault(f"simulated drives' process: {value}")
        return value

    @property
    def initial_position_rad(self) -> np.ndarray:
        return self.position_rad

    @initial_position_rad.setter
    def initial_position_rad(self, value) -> None:
        self._call("place", np.broadcast_to(np.asarray(value, dtype=float), (self.n,)).tolist())

    @property
    def position_rad(self) -> np.ndarray:
        return np.array(self._call("position"))

    def stats(self) -> dict:
        """SYNCs seen, periods with the current limit active, EMCYs sent and the CiA-402 states."""
        return self._call("stats")

    def set_cable_load(self, torque_nm, delay_s: float | None = None) -> None:
        """As `SimulatedDrives.set_cable_load`; delay_s is carried as a time on the system-wide monotonic
        clock, so the time the request spends in the pipe does not shift it."""
        at = None if delay_s is None else time.monotonic() + delay_s
        self._call("load", np.asarray(torque_nm, dtype=float).tolist(), at)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._conn.send(("close", ()))
            except (OSError, BrokenPipeError):
                pass
            self._conn.close()
        try:
            self._proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(2.0)


if __name__ == "__main__":
    main()
