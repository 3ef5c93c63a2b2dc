"""CANopen CiA-402 master: the drives of the cables and the extruder in cyclic synchronous position (mode 8).

    DriveBus.open(bus_cfg: Bus, clock: Clock, simulated: SimulatedDrives | None = None, *, motor=None,
                  effective_radius_fn=None, max_speed_rad_s=None, quick_stop_decel_rad_s2=None,
                  lateness_limit_s=None) -> DriveBus           checks the bus budget (ConfigError)
    DriveBus.start(fault_reset=True) -> None     NMT reset, SDO configuration, NMT start, enable all
    DriveBus.cycle(targets_rad (n,)) -> Feedback one control period: supervise, write RPDOs, SYNC
    DriveBus.feed(block_rad (K, n)); DriveBus.run() -> StreamResult   look-ahead buffer and its consumer
    DriveBus.stream(block_rad (K, n)) -> StreamResult                  feed + run
    DriveBus.submit(block_rad (K, n), tag); .take_completed() -> [(tag, StreamResult)]; .drain()
                                                 queue a block without waiting for it (the host's print path)
    DriveBus.feedback -> Feedback                position_rad (n,), torque_nm (n,), statusword (n,)
    DriveBus.quick_stop_all(reason) -> DriveFault
    DriveBus.close()
Axis order is `Bus.axes` (cable1..cable8, then the extruder); angles in rad of the winch (or extruder)
shaft after the configured encoder direction, torques in N·m. Every failure is a `DriveFault` naming the
node, what happened (object and SDO abort code, EMCY code, statusword, ...) and the cycle and time.

Built on canopen 2.4.1 objects: `RemoteNode` SDO clients for configuration, its `pdo` maps (written with
`PdoMap.save`, and read back as the truth for COB-IDs and layouts), NMT master commands and the EMCY
consumer. Not used, on purpose: `BaseNode402` (sends nothing with synchronous RPDOs, polls in 0.4 s steps)
and `network.sync.start()` (a thread not phase-locked to the RPDOs). The cycle path packs every RPDO
with struct into pre-built `can.Message`s, sends them and then the SYNC with `bus.send`, and decodes
TPDOs with struct; canopen's per-variable PDO callbacks stay off that path.

Frame delivery, a deliberate choice:
* simulated drives in this process: no threads. canopen's `Network.send_message` is overridden to call
  the simulated drives and then drain the master's receive queue, so every SDO is answered before the
  SDO client waits, and every cycle's TPDOs are in before `cycle()` returns. With a `VirtualClock` the
  run is deterministic and as fast as the CPU allows.
* real hardware (or drives in another process, `bus.sim_process`): a python-can `Notifier` thread per
  channel feeds the same frame handler, and the cycle loop runs in its own thread from the end of
  `start()` until `close()`, every period, without pause: it takes the next row of the look-ahead buffer
  or, when the buffer is empty, repeats the last targets (drives in CSP expect a SYNC every period).
  The host queues blocks with `submit()` up to `bus.buffer_time` ahead and collects their feedback with
  `take_completed()`, so planning and the model run while the drives move. A buffer that runs dry while
  an axis still moves is an underrun: a coordinated stop, as any other fault.
Master heartbeat: every `heartbeat_period` the master sends its own heartbeat (node `bus.master_node`,
state operational) from the cycle loop, and every drive is configured (0x1016) to consume it within
`heartbeat_timeout`: a host that hangs or dies is noticed by the drives themselves (EMCY 0x8130).
Supervision runs at the start of every cycle on what has arrived since the previous SYNC, so a fault
seen in cycle k is answered by quick-stop RPDOs to every axis followed by one SYNC per channel in cycle
k, and nothing is sent after that.
"""

from __future__ import annotations

import functools
import gc
import math
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import can
import canopen
import numpy as np
from canopen.objectdictionary import datatypes
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from cdpr_printer.bus import cia402
from cdpr_printer.bus.budget import ChannelLoad, channel_loads, check_budget
from cdpr_printer.bus.cia402 import Controlword, State
from cdpr_printer.bus.frames import Frame
from cdpr_printer.config.machine import Bus, Motor
from cdpr_printer.errors import DriveFault

if TYPE_CHECKING:
    from cdpr_printer.bus.clock import Clock
    from cdpr_printer.sim.drives import SimulatedDrives

EDS_PATH = Path(__file__).parent.parent / "data" / "cdpr_drive.eds"
CSP_MODE = 8
QUICK_STOP_OPTION_HOLD = 6  # 0x605A: quick-stop ramp, then stay in QUICK STOP ACTIVE, holding
TWO_PI = 2.0 * math.pi

# PDO layouts (index, subindex); the budget and both ends derive their frames from these
RPDO1_OBJECTS = ((0x6040, 0), (0x607A, 0))  # controlword, target position
RPDO2_FEEDFORWARD_OBJECTS = ((0x60B1, 0),)  # velocity offset, only with velocity_feedforward "pdo"
TPDO1_OBJECTS = ((0x6041, 0), (0x6064, 0), (0x6077, 0))  # statusword, position actual, torque actual
FEEDFORWARD_CHOICES = ("interpolator", "pdo", "none")

# EMCY codes (CiA 301 / 402) worth a precise word; others get canopen's class description
EMCY_TEXT = {
    0x2310: "continuous over-current", 0x3210: "DC-link over-voltage", 0x4310: "drive over-temperature",
    0x6320: "parameter error", 0x7305: "position encoder error", 0x8130: "heartbeat or life guard error",
    0x8611: "following error",
}

_STRUCT_CODES = {
    datatypes.INTEGER8: "b", datatypes.INTEGER16: "h", datatypes.INTEGER32: "i",
    datatypes.UNSIGNED8: "B", datatypes.UNSIGNED16: "H", datatypes.UNSIGNED32: "I",
}
_OBJECT_BITS = {0x6040: 16, 0x607A: 32, 0x60B1: 32, 0x6041: 16, 0x6064: 32, 0x6077: 16}


@functools.lru_cache(maxsize=256)
def object_dictionary(node_id: int, eds: str = str(EDS_PATH)) -> canopen.ObjectDictionary:
    """The parsed EDS for one node id (cached: parsing costs ~20 ms; canopen never writes to it)."""
    return canopen.import_od(eds, node_id)


def pdo_struct(pdo_map) -> tuple[struct.Struct, tuple[int, ...]]:
    """The little-endian struct of a canopen PdoMap and the object indices of its fields, in order."""
    codes, keys = "<", []
    for var in pdo_map.map:
        code = _STRUCT_CODES.get(var.od.data_type)
        if code is None or var.length != 8 * struct.calcsize(code):
            raise ValueError(f"PDO {pdo_map.name}: 0x{var.index:04X} of {var.length} bits is not a whole "
                             f"integer the cycle path can pack")
        codes += code
        keys.append(var.index)
    return struct.Struct(codes), tuple(keys)


def rpdo_layouts(bus_cfg: Bus) -> dict[int, tuple[tuple[int, int], ...]]:
    """RPDO number -> mapped objects, for this bus's feed-forward choice."""
    if bus_cfg.velocity_feedforward not in FEEDFORWARD_CHOICES:
        raise ValueError(f"bus.velocity_feedforward {bus_cfg.velocity_feedforward!r}: expected one of "
                         f"{', '.join(FEEDFORWARD_CHOICES)}")
    layouts = {1: RPDO1_OBJECTS}
    if bus_cfg.velocity_feedforward == "pdo":
        layouts[2] = RPDO2_FEEDFORWARD_OBJECTS
    return layouts


def cyclic_frames(bus_cfg: Bus) -> list[tuple[str, int]]:
    """(label, data bytes) of every cyclic frame one node exchanges per period."""
    frames = [(f"RPDO{k}", sum(_OBJECT_BITS[i] for i, _ in objs) // 8)
              for k, objs in rpdo_layouts(bus_cfg).items()]
    frames.append(("TPDO1", sum(_OBJECT_BITS[i] for i, _ in TPDO1_OBJECTS) // 8))
    return frames


def bus_loads(bus_cfg: Bus) -> list[ChannelLoad]:
    """The worst-case load of every channel of `bus_cfg` (see bus_budget)."""
    return channel_loads(bus_cfg, cyclic_frames(bus_cfg))


def interpolation_period(period_s: float) -> tuple[int, int]:
    """0x60C2 (value, index) with value · 10**index == period_s, value in 1..255."""
    for index in range(0, -7, -1):
        value = period_s / 10.0**index
        if 1 <= round(value) <= 255 and abs(round(value) - value) < 1e-6 * max(value, 1.0):
            return int(round(value)), index
    raise ValueError(f"control period {period_s} s cannot be written to 0x60C2 as value · 10^index")


def cable_tension_n(torque_nm: np.ndarray, effective_radius_m: np.ndarray) -> np.ndarray:
    """Cable tension estimate t = τ / r_e(θ) (§3.3.3) for the first len(effective_radius_m) axes, in N."""
    r = np.asarray(effective_radius_m, dtype=float)
    return np.asarray(torque_nm, dtype=float)[: r.shape[0]] / r


@dataclass(frozen=True)
class Feedback:
    """The drives' answer to one SYNC. position_rad, torque_nm (n,) float; statusword (n,) int."""

    cycle: int  # the cycle whose SYNC sampled it
    time_s: float
    position_rad: np.ndarray
    torque_nm: np.ndarray
    statusword: np.ndarray

    def tension_n(self, effective_radius_m: np.ndarray) -> np.ndarray:
        return cable_tension_n(self.torque_nm, effective_radius_m)


@dataclass
class StreamResult:
    """One row per cycle run: the targets sent and the feedback sampled at that cycle's SYNC."""

    cycle: np.ndarray  # (K,)
    time_s: np.ndarray  # (K,)
    target_rad: np.ndarray  # (K, n)
    position_rad: np.ndarray  # (K, n)
    torque_nm: np.ndarray  # (K, n)
    statusword: np.ndarray  # (K, n)
    answered: np.ndarray | None = None  # (K, n) bool: the feedback answers that row's SYNC (None: all do)

    def fresh(self) -> np.ndarray:
        """(K, n) bool: rows whose feedback is the answer to their own SYNC, not an earlier one (late TPDO)."""
        return np.ones(self.position_rad.shape, dtype=bool) if self.answered is None else self.answered


class SetpointBuffer:
    """Look-ahead buffer of setpoint blocks (K, n) rad, consumed one row per cycle; each block has a tag."""

    def __init__(self, n_axes: int):
        self.n_axes = n_axes
        self._blocks: deque[tuple[np.ndarray, object]] = deque()
        self._row = 0
        self._pending = 0

    def push(self, block_rad: np.ndarray, tag: object = None) -> None:
        block = np.asarray(block_rad, dtype=float)
        if block.ndim != 2 or block.shape[1] != self.n_axes:
            raise ValueError(f"setpoint block of shape {block.shape}: expected (K, {self.n_axes})")
        if not np.all(np.isfinite(block)):
            raise ValueError("setpoint block holds NaN or infinite targets")
        if block.shape[0]:
            self._blocks.append((block, tag))
            self._pending += block.shape[0]

    def pop(self) -> np.ndarray | None:
        item = self.pop_tagged()
        return None if item is None else item[0]

    def pop_tagged(self) -> tuple[np.ndarray, object, int, int] | None:
        """(row, tag of its block, row index in the block, block length), or None when empty."""
        if not self._blocks:
            return None
        block, tag = self._blocks[0]
        index = self._row
        row = block[index]
        self._row += 1
        self._pending -= 1
        if self._row == block.shape[0]:
            self._blocks.popleft()
            self._row = 0
        return row, tag, index, block.shape[0]

    def clear(self) -> None:
        self._blocks.clear()
        self._row = 0
        self._pending = 0

    def __len__(self) -> int:
        return self._pending


class _Recorder:
    """The feedback of one block's rows, as the cycle thread runs them."""

    def __init__(self, tag: object, size: int, n: int):
        self.tag = tag
        self.size = size
        self.k = 0
        self.cycle = np.zeros(size, dtype=np.int64)
        self.time_s = np.zeros(size)
        self.target = np.zeros((size, n))
        self.pos = np.zeros((size, n), dtype=np.int64)
        self.torque = np.zeros((size, n), dtype=np.int64)
        self.sw = np.zeros((size, n), dtype=np.int64)
        self.answered = np.zeros((size, n), dtype=bool)

    def add(self, cycle, time_s, target, pos, torque, sw, answered) -> None:
        k = self.k
        self.cycle[k], self.time_s[k], self.target[k] = cycle, time_s, target
        self.pos[k], self.torque[k], self.sw[k], self.answered[k] = pos, torque, sw, answered
        self.k = k + 1

    def result(self, counts_per_rad, torque_scale) -> StreamResult:
        k = self.k
        return StreamResult(self.cycle[:k], self.time_s[:k], self.target[:k], self.pos[:k] / counts_per_rad,
                            self.torque[:k] * torque_scale, self.sw[:k], self.answered[:k])


def _concat(results: list[StreamResult], n: int) -> StreamResult:
    if not results:
        return StreamResult(np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, n)), np.zeros((0, n)),
                            np.zeros((0, n)), np.zeros((0, n), dtype=np.int64))
    if len(results) == 1:
        return results[0]
    return StreamResult(*(np.concatenate([getattr(r, f) for r in results]) for f in
                          ("cycle", "time_s", "target_rad", "position_rad", "torque_nm", "statusword")),
                        np.concatenate([r.fresh() for r in results]))


class _PumpedNetwork(canopen.Network):
    """A canopen Network whose every send is followed by `pump()` (in-process simulated drives)."""

    pump: Callable[[], None] | None = None

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        super().send_message(can_id, data, remote)
        if self.pump is not None:
            self.pump()


class _Listener(can.Listener):
    def __init__(self, handler):
        self.handler = handler

    def on_message_received(self, msg: can.Message) -> None:
        self.handler(msg)


class _Channel:
    """One CAN channel: its python-can Bus, canopen Network, nodes and pre-built cyclic frames."""

    def __init__(self, name: str, bus: can.BusABC, network: _PumpedNetwork, axis_index: list[int]):
        self.name = name
        self.bus = bus
        self.network = network
        self.axis_index = axis_index
        self.tpdo_slots: dict[int, tuple] = {}
        self.rpdos: list[tuple] = []  # (axis index, message, struct, keys)
        self.sync = Frame(arbitration_id=0x80, data=b"", is_extended_id=False)
        self.notifier: can.Notifier | None = None
        self.on_other: Callable | None = None

    def handle(self, msg: can.Message) -> None:
        slot = self.tpdo_slots.get(msg.arbitration_id)
        if slot is not None:
            i, st, arrays, count = slot
            for arr, v in zip(arrays, st.unpack_from(msg.data), strict=True):
                arr[i] = v
            count[i] += 1
        elif not (msg.is_error_frame or msg.is_remote_frame):
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def poll(self) -> None:
        recv, handle = self.bus.recv, self.handle
        while True:
            msg = recv(0)
            if msg is None:
                return
            handle(msg)


class DriveBus:
    """The master of all drives of a machine's bus; see the module docstring."""

    def __init__(self):
        raise TypeError("use DriveBus.open(bus_cfg, clock, simulated)")

    @classmethod
    def open(cls, bus_cfg: Bus, clock: Clock, simulated: SimulatedDrives | None = None, *,
             motor: Motor | None = None, effective_radius_fn=None, max_speed_rad_s=None,
             quick_stop_decel_rad_s2: float | None = None, lateness_limit_s: float | None = None,
             record_lateness: bool = False, eds=EDS_PATH, bus_factory=None) -> DriveBus:
        """Check the budget, open every channel and add the nodes; nothing is sent yet.

        bus_factory(channel: BusChannel) -> can.BusABC, when given, opens the python-can bus of a channel
        (drives in another process reach the master through it); else the channel's interface is opened.
        """
        check_budget(bus_loads(bus_cfg), bus_cfg.load_ceiling)
        self = object.__new__(cls)
        self.cfg = bus_cfg
        self.clock = clock
        self.sim = simulated
        self.motor = motor
        self.effective_radius_fn = effective_radius_fn
        self.period_s = bus_cfg.period_s
        n = self.n = len(bus_cfg.axes)
        self.axes = bus_cfg.axes
        self.node_ids = [a.node_id for a in bus_cfg.axes]
        if len(set(self.node_ids)) != n:
            raise DriveFault(f"bus.axes: node ids {self.node_ids} are not unique")
        self.counts_per_rad = np.array([a.direction * a.counts_per_rev / TWO_PI for a in bus_cfg.axes])
        self.rated_torque_nm = motor.torque_max_nm if motor is not None else 6.0
        self._torque_scale = np.array([a.direction for a in bus_cfg.axes]) * self.rated_torque_nm / 1000.0
        if max_speed_rad_s is None:
            max_speed_rad_s = motor.speed_max_rad_s if motor is not None else np.inf
        max_speed = np.broadcast_to(np.asarray(max_speed_rad_s, dtype=float), (n,))
        self.max_step_rad = max_speed * self.period_s * 1.05
        self.quick_stop_decel_rad_s2 = quick_stop_decel_rad_s2
        self.lateness_limit_s = bus_cfg.lateness_limit_s if lateness_limit_s is None else lateness_limit_s
        self.threaded = not clock.is_virtual
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._closing = False
        self._stop_request: str | None = None
        self._open: list[_Recorder] = []  # blocks whose rows are not all answered yet
        self._completed: deque[tuple[object, StreamResult]] = deque()
        self.underrun_speed_rad_s = 0.02 * max_speed  # an empty buffer above this speed is an underrun
        self._heartbeat_frame = Frame(arbitration_id=0x700 + bus_cfg.master_node_id, data=b"\x05",
                                      is_extended_id=False)
        self._next_heartbeat_s = -math.inf
        self.record_lateness = record_lateness
        # feedback, raw, written by the frame handlers
        self._sw = np.zeros(n, dtype=np.int64)
        self._pos = np.zeros(n, dtype=np.int64)
        self._torque = np.zeros(n, dtype=np.int64)
        self._rx_count = np.zeros(n, dtype=np.int64)
        self._rx_seen = np.zeros(n, dtype=np.int64)
        self._rx_missed = np.zeros(n, dtype=np.int64)  # SYNCs sent minus TPDOs received, per node
        self._syncs_sent = 0  # since NMT start: each synchronous TPDO answers one SYNC
        self._last_heartbeat = np.full(n, -np.inf)
        self._booted = np.zeros(n, dtype=bool)
        self._emcy: list[tuple[int, int, str, float]] = []
        self._cycle = 0
        self._sync_cycle = 0
        self._sync_time = 0.0
        self._sync_pending = False
        self._t0 = clock.now()
        self._t_origin = 0.0 if clock.is_virtual else self._t0
        self._idle = True
        self._streaming = False
        self.fault: DriveFault | None = None
        self._targets_last = np.zeros(n)
        self._targets_prev = np.zeros(n)
        self._cw = [int(Controlword.SHUTDOWN)] * n
        self._counts_out = [0] * n
        self._vff_out = [0] * n
        self.buffer = SetpointBuffer(n)
        self.overruns = 0
        self.max_lateness_s = 0.0
        self.lateness_s: list[float] = []
        self.sim_time_s = 0.0
        self._pumping = False
        self.channels: list[_Channel] = []
        self.nodes: list[canopen.RemoteNode] = [None] * n
        try:
            for ch in bus_cfg.channels:
                idx = [i for i, a in enumerate(bus_cfg.axes) if a.channel == ch.name]
                if simulated is not None:
                    bus = can.Bus(interface="virtual", channel=simulated.channel_id(ch.name),
                                  receive_own_messages=False)
                elif bus_factory is not None:
                    bus = bus_factory(ch)
                else:
                    kwargs = {"bitrate": ch.bitrate}
                    if ch.fd:
                        kwargs.update(fd=True, data_bitrate=ch.data_bitrate)
                    bus = can.Bus(interface=ch.interface, channel=ch.channel, **kwargs)
                network = _PumpedNetwork(bus)
                channel = _Channel(ch.name, bus, network, idx)
                self.channels.append(channel)
                for i in idx:
                    node = network.add_node(self.node_ids[i], object_dictionary(self.node_ids[i], str(eds)))
                    node.sdo.RESPONSE_TIMEOUT = bus_cfg.sdo_timeout_s
                    self._wrap_sdo(i, node)
                    network.subscribe(0x700 + self.node_ids[i], self._heartbeat_handler(i))
                    node.emcy.add_callback(self._emcy_handler(i))
                    self.nodes[i] = node
                if simulated is not None:
                    network.pump = self._pump
                else:
                    channel.notifier = can.Notifier(bus, [_Listener(channel.handle)], 0.1)
                    network.notifier = channel.notifier
            missing = [a.axis for a in bus_cfg.axes if not any(a.channel == c.name for c in bus_cfg.channels)]
            if missing:
                raise DriveFault(f"bus.axes {missing}: their channel is not in bus.channels")
        except Exception:
            self.close()
            raise
        return self

    def _run_time(self) -> float:
        """Time for reports: the virtual clock's own, or seconds since open() on the real clock."""
        return self.clock.now() - self._t_origin

    # -- frame delivery ------------------------------------------------------------------------------------
    def _pump(self) -> None:
        if self._pumping:
            return
        self._pumping = True
        try:
            t = time.perf_counter()
            self.sim.process()
            self.sim_time_s += time.perf_counter() - t
            for ch in self.channels:
                ch.poll()
        finally:
            self._pumping = False

    def _heartbeat_handler(self, i: int):
        def on_heartbeat(can_id, data, timestamp):
            self._last_heartbeat[i] = self.clock.now()
            if data and data[0] == 0:
                self._booted[i] = True
        return on_heartbeat

    def _emcy_handler(self, i: int):
        def on_emcy(entry):
            if entry.code & 0xFF00:
                desc = EMCY_TEXT.get(entry.code) or entry.get_desc() or "unknown"
                self._emcy.append((i, entry.code, desc, self.clock.now()))
        return on_emcy

    def _wait(self, predicate, timeout_s: float) -> bool:
        """Poll (pumping simulated drives) until predicate() or timeout on the clock; 1 ms steps."""
        end = self.clock.now() + timeout_s
        while True:
            if self.sim is not None:
                self._pump()
            if predicate():
                return True
            if self.clock.now() >= end:
                return False
            self.clock.sleep_until(min(self.clock.now() + 0.001, end))

    # -- SDO with names --------------------------------------------------------------------------------------
    def _where(self, i: int) -> str:
        return f"node {self.node_ids[i]} ({self.axes[i].axis})"

    def _object_name(self, i: int, index: int, subindex: int) -> str:
        od = self.nodes[i].object_dictionary
        try:
            obj = od[index]
            name = obj.name
            if not isinstance(obj, canopen.objectdictionary.ODVariable):
                name += " / " + obj[subindex].name
        except KeyError:
            name = "not in the EDS"
        return f"0x{index:04X}:{subindex:02X} ({name})"

    def _wrap_sdo(self, i: int, node) -> None:
        upload, download = node.sdo.upload, node.sdo.download

        def checked(op, verb, index, subindex, *args):
            try:
                return op(index, subindex, *args)
            except SdoAbortedError as e:
                raise DriveFault(f"{self._where(i)}: SDO {verb} of {self._object_name(i, index, subindex)} "
                                 f"aborted with code 0x{e.code:08X} ({e})", node=self.node_ids[i],
                                 code=e.code, cycle=self._cycle, time_s=self._run_time()) from e
            except SdoCommunicationError as e:
                raise DriveFault(f"{self._where(i)}: SDO {verb} of {self._object_name(i, index, subindex)} "
                                 f"got no answer within {self.cfg.sdo_timeout_s} s ({e})",
                                 node=self.node_ids[i], cycle=self._cycle, time_s=self._run_time()) from e

        node.sdo.upload = lambda index, subindex: checked(upload, "read", index, subindex)
        node.sdo.download = lambda index, subindex, data, force_segment=False: checked(
            download, "write", index, subindex, data, force_segment)

    # -- start-up --------------------------------------------------------------------------------------------
    def start(self, fault_reset: bool = True) -> None:
        """NMT reset, SDO configuration of every node, NMT start, CiA-402 enable; raises DriveFault."""
        self._booted[:] = False
        for node in self.nodes:
            node.nmt.send_command(0x81)  # reset node
        boot_timeout = max(self.cfg.state_timeout_s, 1.0)
        if not self._wait(lambda: self._booted.all(), boot_timeout):
            quiet = np.flatnonzero(~self._booted)
            silent = [self._where(i) for i in quiet]
            raise DriveFault(f"no boot-up within {boot_timeout} s after NMT reset from {', '.join(silent)}",
                             node=self.node_ids[int(quiet[0])], time_s=self._run_time())
        for node in self.nodes:
            node.nmt.send_command(0x80)  # pre-operational
        for i in range(self.n):
            self._configure(i)
        for ch in self.channels:
            self._build_frames(ch)
        start_counts = [self.nodes[i].sdo[0x6064].raw for i in range(self.n)]
        self._pos[:] = start_counts
        self._rx_count[:] = 0  # no TPDO flows before NMT start, so from here answers and SYNCs pair up
        self._syncs_sent = 0
        for node in self.nodes:
            node.nmt.send_command(0x01)  # operational: PDOs flow from the next SYNC
        self._last_heartbeat[:] = self.clock.now()
        self._enable(fault_reset)
        if self.threaded:
            self._start_loop()

    def _configure(self, i: int) -> None:
        sdo = self.nodes[i].sdo
        axis = self.axes[i]
        sdo[0x6060].raw = CSP_MODE
        mode = sdo[0x6061].raw
        if mode != CSP_MODE:
            raise DriveFault(f"{self._where(i)}: 0x6061 (modes of operation display) reads {mode} after "
                             f"writing {CSP_MODE} (cyclic synchronous position)", node=self.node_ids[i])
        value, index = interpolation_period(self.period_s)
        sdo[0x60C2][1].raw = value
        sdo[0x60C2][2].raw = index
        window = self.cfg.following_error_window_rad * axis.counts_per_rev / TWO_PI
        sdo[0x6065].raw = min(int(math.ceil(window)), 0xFFFFFFFE)
        sdo[0x605A].raw = QUICK_STOP_OPTION_HOLD
        sdo[0x6076].raw = int(round(self.rated_torque_nm * 1000.0))
        if self.quick_stop_decel_rad_s2 is not None:
            sdo[0x6085].raw = int(round(self.quick_stop_decel_rad_s2 * axis.counts_per_rev / TWO_PI))
        sdo[0x1017].raw = int(round(self.cfg.heartbeat_period_s * 1000.0))
        consumer_ms = min(int(round(self.cfg.heartbeat_timeout_s * 1000.0)), 0xFFFF)
        sdo[0x1016][1].raw = (self.cfg.master_node_id << 16) | consumer_ms
        node = self.nodes[i]
        layouts = rpdo_layouts(self.cfg)
        for maps, wanted in ((node.rpdo.map, layouts), (node.tpdo.map, {1: TPDO1_OBJECTS})):
            for k, pdo_map in maps.items():
                pdo_map.cob_id = pdo_map.predefined_cob_id
                if k in wanted:
                    pdo_map.clear()
                    for index, subindex in wanted[k]:
                        pdo_map.add_variable(index, subindex)
                    pdo_map.trans_type = 1  # synchronous, every SYNC
                    pdo_map.enabled = True
                    pdo_map.save()
                else:
                    pdo_map.enabled = False
                    pdo_map.clear()
                    pdo_map.com_record[1].raw = pdo_map.cob_id | 0x80000000  # not valid

    def _build_frames(self, ch: _Channel) -> None:
        """Pre-built cyclic frames from canopen's PDO maps (their COB-IDs and layouts are the truth)."""
        ch.rpdos.clear()
        ch.tpdo_slots.clear()
        sources = {0x6041: self._sw, 0x6064: self._pos, 0x6077: self._torque}
        for i in ch.axis_index:
            node = self.nodes[i]
            for pdo_map in node.rpdo.map.values():
                if pdo_map.enabled:
                    st, keys = pdo_struct(pdo_map)
                    msg = Frame(arbitration_id=pdo_map.cob_id, data=bytearray(st.size),
                                      is_extended_id=False)
                    ch.rpdos.append((i, msg, st, keys))
            for pdo_map in node.tpdo.map.values():
                if pdo_map.enabled:
                    st, keys = pdo_struct(pdo_map)
                    ch.tpdo_slots[pdo_map.cob_id] = (i, st, tuple(sources[k] for k in keys), self._rx_count)

    def _enable(self, fault_reset: bool) -> None:
        """Walk every drive to OPERATION ENABLED through the cycle loop, each held at its actual position."""
        deadline = self.clock.now() + self.cfg.state_timeout_s
        enabled = np.zeros(self.n, dtype=bool)
        hold = self._pos.copy()
        self._idle = True
        while True:
            fresh = self._rx_count > self._rx_seen
            self._rx_seen[:] = self._rx_count
            self._sync_pending = False
            states = [cia402.state_from_statusword(int(sw)) for sw in self._sw]
            for i in range(self.n):
                if not fresh[i] and self._sync_cycle > 0:
                    continue
                state = states[i] if self._sync_cycle > 0 else None
                if state is State.OPERATION_ENABLED:
                    if not enabled[i]:
                        enabled[i] = True
                    continue
                enabled[i] = False
                hold[i] = self._pos[i]
                if state is State.FAULT and not fault_reset:
                    raise DriveFault(f"{self._where(i)} is in FAULT (statusword 0x{int(self._sw[i]):04X}) "
                                     f"and no fault reset was asked", node=self.node_ids[i],
                                     cycle=self._cycle, time_s=self._run_time())
                cw = cia402.controlword_towards_enabled(state, fault_reset)
                if cw == Controlword.FAULT_RESET and self._cw[i] & 0x80:
                    cw = Controlword.DISABLE_VOLTAGE  # bit 7 must fall before it can rise again
                self._cw[i] = int(cw)
            if enabled.all() and self._sync_cycle > 0:
                break
            if self.clock.now() > deadline:
                late = [f"{self._where(i)} in {states[i].value if states[i] else 'an unknown state'} "
                        f"(statusword 0x{int(self._sw[i]):04X})" for i in np.flatnonzero(~enabled)]
                raise DriveFault(f"not in OPERATION ENABLED within {self.cfg.state_timeout_s} s: "
                                 f"{'; '.join(late)}", node=self.node_ids[int(np.flatnonzero(~enabled)[0])],
                                 cycle=self._cycle, time_s=self._run_time())
            self._next_slot()
            self._counts_out = hold.tolist()
            self._send_cyclic()
        targets = hold / self.counts_per_rad
        self._targets_last = targets.copy()
        self._targets_prev = targets.copy()
        self._counts_out = hold.tolist()
        self._cw = [int(Controlword.ENABLE_OPERATION)] * self.n
        self._emcy.clear()
        self._streaming = True
        self._idle = True

    # -- the cycle -------------------------------------------------------------------------------------------
    def _next_slot(self) -> float:
        """Wait for the next period; returns its lateness in s (0 on a virtual clock)."""
        k = self._cycle + 1
        if self._idle:
            # A new stream continues the period grid when it follows on in time (back-to-back blocks), so
            # no SYNC comes early; after a real pause it starts a new grid one period from now.
            self._idle = False
            if self.clock.now() > self._t0 + (k + 1) * self.period_s:
                self._t0 = self.clock.now() - (k - 1) * self.period_s
        t_k = self._t0 + k * self.period_s
        self.clock.sleep_until(t_k)
        now = self.clock.now()
        late = now - t_k
        self._cycle = k
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = max(self._next_heartbeat_s + self.cfg.heartbeat_period_s, now)
            for ch in self.channels:
                ch.bus.send(self._heartbeat_frame)
        if late > self.max_lateness_s:
            self.max_lateness_s = late
        if late > 0.25 * self.period_s:
            self.overruns += 1
        if self.record_lateness:
            self.lateness_s.append(late)
        return late

    def _send_cyclic(self) -> None:
        """Every RPDO of every channel, then each channel's SYNC; then let simulated drives answer."""
        cw, counts, vff = self._cw, self._counts_out, self._vff_out
        for ch in self.channels:
            send = ch.bus.send
            for i, msg, st, keys in ch.rpdos:
                if len(keys) == 2:
                    st.pack_into(msg.data, 0, cw[i], counts[i])
                else:
                    values = {0x6040: cw[i], 0x607A: counts[i], 0x60B1: vff[i]}
                    st.pack_into(msg.data, 0, *(values[k] for k in keys))
                send(msg)
            send(ch.sync)
        self._syncs_sent += 1
        self._sync_cycle = self._cycle
        self._sync_time = self.clock.now()
        self._sync_pending = True
        if self.sim is not None:
            self._pump()

    def _supervise(self, late: float):
        """(axis index or None, what, code) of the first problem in the feedback since the last SYNC."""
        if late > self.lateness_limit_s:
            limit_ms = self.lateness_limit_s * 1e3
            return None, f"host late by {late * 1e3:.3f} ms (limit {limit_ms:.3f} ms)", None
        if self._emcy:
            i, code, desc, _ = self._emcy[0]
            return i, f"EMCY 0x{code:04X} ({desc}), statusword 0x{int(self._sw[i]):04X}", code
        if self._sync_pending:
            # how many SYNCs each node's answers lag behind (0: the last SYNC is answered)
            self._rx_missed = self._syncs_sent - self._rx_count
            self._rx_seen[:] = self._rx_count
            self._sync_pending = False
            over = self._rx_missed > self.cfg.missed_tpdo_limit
            if over.any():
                i = int(np.flatnonzero(over)[0])
                m = int(self._rx_missed[i])
                return i, (f"no TPDO answered the SYNC of cycle {self._sync_cycle}" + (
                    f" nor the {m - 1} before it (missed_tpdo_limit {self.cfg.missed_tpdo_limit})" if m > 1
                    else " (late or missing)")), None
        bad = (self._sw & 0x6F) != 0x27
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            sw = int(self._sw[i])
            state = cia402.state_from_statusword(sw)
            name = state.value if state else "a reserved state"
            return i, f"statusword 0x{sw:04X}: left OPERATION ENABLED for {name}", None
        error = self._targets_prev - self._pos / self.counts_per_rad
        # a node whose TPDO is late (within missed_tpdo_limit) has a stale position: not judged this cycle
        over = (np.abs(error) > self.cfg.following_error_window_rad) & (self._rx_missed == 0)
        if over.any():
            i = int(np.flatnonzero(over)[0])
            return i, (f"following error {error[i]:+.5f} rad beyond the window "
                       f"{self.cfg.following_error_window_rad} rad"), None
        if self.cfg.heartbeat_period_s > 0:
            silent = self.clock.now() - self._last_heartbeat > self.cfg.heartbeat_timeout_s
            if silent.any():
                i = int(np.flatnonzero(silent)[0])
                return i, (f"heartbeat lost: none for {self.clock.now() - self._last_heartbeat[i]:.3f} s "
                           f"(consumer time {self.cfg.heartbeat_timeout_s} s)"), None
        return None

    def _cycle_once(self, targets_rad: np.ndarray) -> None:
        if self.fault is not None:
            raise self.fault
        if not self._streaming:
            raise DriveFault("the drives are not enabled: call start() first")
        late = self._next_slot()
        problem = self._supervise(late)
        if problem is None:
            step = np.abs(targets_rad - self._targets_last)
            jump = ~(step <= self.max_step_rad)  # NaN counts as a jump
            if jump.any():
                i = int(np.flatnonzero(jump)[0])
                problem = i, (f"target jump of {step[i]:.5f} rad in one period, above the physical limit "
                              f"{self.max_step_rad[i]:.5f} rad"), None
        if problem is not None:
            raise self._stop(*problem)
        if self.threaded:  # the answer to the previous SYNC, before this cycle's TPDOs start coming in
            self._fb_answer = (self._pos.copy(), self._torque.copy(), self._sw.copy(), self._rx_missed == 0)
        counts = np.rint(targets_rad * self.counts_per_rad).astype(np.int64)
        self._counts_out = counts.tolist()
        if self.cfg.velocity_feedforward == "pdo":
            v = (targets_rad - self._targets_last) / self.period_s
            self._vff_out = np.rint(v * self.counts_per_rad).astype(np.int64).tolist()
        self._targets_prev = self._targets_last
        self._targets_last = targets_rad
        self._send_cyclic()

    def cycle(self, targets_rad) -> Feedback:
        """One control period with these targets (n,) rad; returns the feedback of its SYNC."""
        row = np.array(targets_rad, dtype=float).reshape(self.n)
        if self.threaded:
            self.stream(row[None, :])
        else:
            self._cycle_once(row)
        return self.feedback

    def feed(self, block_rad: np.ndarray) -> None:
        """Queue a setpoint block (K, n) rad in the look-ahead buffer (run() consumes it)."""
        if self.threaded:
            self.submit(block_rad, None)
        else:
            self.buffer.push(block_rad)

    def run(self, max_cycles: int | None = None) -> StreamResult:
        """Run cycles from the buffer until it is empty (or max_cycles); the next run starts a new stream.

        With the cycle loop in its own thread (real clock): wait until what feed() queued has run."""
        if self.threaded:
            if max_cycles is not None:
                raise ValueError("run(max_cycles) needs the virtual clock")
            self.drain()
            return _concat([r for tag, r in self.take_completed() if tag is None], self.n)
        k_total = len(self.buffer) if max_cycles is None else min(max_cycles, len(self.buffer))
        n = self.n
        cycles = np.zeros(k_total, dtype=np.int64)
        times = np.zeros(k_total)
        tgt = np.zeros((k_total, n))
        pos = np.zeros((k_total, n), dtype=np.int64)
        tq = np.zeros((k_total, n), dtype=np.int64)
        sw = np.zeros((k_total, n), dtype=np.int64)
        done = 0
        try:
            while done < k_total:
                row = self.buffer.pop()
                self._cycle_once(row)
                cycles[done] = self._sync_cycle
                times[done] = self._sync_time
                tgt[done] = row
                pos[done] = self._pos
                tq[done] = self._torque
                sw[done] = self._sw
                done += 1
        finally:
            if not len(self.buffer):
                self._idle = True
        return StreamResult(cycles[:done], times[:done], tgt[:done], pos[:done] / self.counts_per_rad,
                            tq[:done] * self._torque_scale, sw[:done])

    def stream(self, block_rad: np.ndarray) -> StreamResult:
        """Feed a block (K, n) rad and run it to the end."""
        if self.threaded:
            tag = object()
            self.submit(block_rad, tag)
            self.drain()
            mine = [r for t, r in self.take_completed(keep=lambda t: t is not tag)]
            return _concat(mine, self.n)
        self.feed(block_rad)
        return self.run()

    # -- queued streaming (the host's print path) --------------------------------------------------------
    def submit(self, block_rad: np.ndarray, tag: object = None) -> None:
        """Queue a block (K, n) rad; its feedback comes back as (tag, StreamResult) from take_completed().

        Virtual clock: the block runs now. Real clock: it is queued for the cycle thread, waiting while
        more than `bus.buffer_time` is already queued. Raises the DriveFault of a stop."""
        if not self.threaded:
            self.buffer.push(block_rad)
            res = self.run()
            self._completed.append((tag, res))
            return
        limit = max(1, int(round(self.cfg.buffer_time_s / self.period_s)))
        with self._cond:
            while len(self.buffer) >= limit and self._loop_alive():
                self._cond.wait(0.05)
            if self.fault is not None:
                raise self.fault
            if not self._loop_alive():
                raise DriveFault("the cycle loop is not running: call start() first")
            self.buffer.push(block_rad, tag)
            self._cond.notify_all()

    def take_completed(self, keep=None) -> list[tuple[object, StreamResult]]:
        """The blocks run to their end (or to a stop) since the last call, in order: [(tag, StreamResult)].

        keep(tag) -> True leaves that block's result for a later call."""
        with self._cond:
            out, left = [], deque()
            while self._completed:
                item = self._completed.popleft()
                (left if keep is not None and keep(item[0]) else out).append(item)
            self._completed = left
        return out

    def drain(self) -> None:
        """Wait until every queued row has run; raises the DriveFault of a stop."""
        if not self.threaded:
            if self.fault is not None:
                raise self.fault
            return
        with self._cond:
            while (len(self.buffer) or self._open) and self._loop_alive():
                self._cond.wait(0.05)
            if self.fault is not None:
                raise self.fault

    @property
    def queued_s(self) -> float:
        """Setpoints queued ahead of the drives, in s."""
        return len(self.buffer) * self.period_s

    # -- the cycle thread (real clock) ---------------------------------------------------------------------
    def _record_last(self, sent) -> None:
        """Before a stop: the row sent last cycle gets the feedback that has come in for it."""
        if sent is not None:
            answered = (self._syncs_sent - self._rx_count) == 0
            self._fb_answer = (self._pos.copy(), self._torque.copy(), self._sw.copy(), answered)
            self._record(*sent)

    def _record(self, rec: _Recorder, row, cycle: int, time_s: float) -> None:
        """A row sent last cycle got its answer (the feedback at this cycle's supervision): record it."""
        rec.add(cycle, time_s, row, *self._fb_answer)
        if rec.k == rec.size:
            with self._cond:
                self._open.remove(rec)
                self._completed.append((rec.tag, rec.result(self.counts_per_rad, self._torque_scale)))
                self._cond.notify_all()

    def _loop_alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive() and self.fault is None

    def _start_loop(self) -> None:
        # the GIL is handed over every 5 ms by default: far too coarse next to a 4 ms period
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, 0.1 * self.period_s))
        # a full garbage collection of what the host has loaded (numpy, scipy, canopen's dictionaries, the
        # machine model) takes 10-20 ms, several periods, in whichever thread triggers it: what exists now
        # is moved out of the collector's sight, so later collections only scan what the run creates
        gc.collect()
        gc.freeze()
        self._thread = threading.Thread(target=self._loop, name="cdpr-cycle-loop", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        """The cycle thread: cycles until a stop or close(), then the heartbeat alone until close()."""
        self._cycles()
        self._heartbeat_until_closed()

    def _cycles(self) -> None:
        """Every period: the next queued row (or the last targets again), RPDOs, SYNC. The TPDOs answering
        SYNC k arrive on the receive thread during period k; they are recorded for row k at cycle k + 1."""
        cond = self._cond
        sent = None  # (row, cycle, time, is the last row of its block) sent in the previous cycle
        try:
            while True:
                with cond:
                    if self._closing:
                        return
                    reason = self._stop_request
                    item = self.buffer.pop_tagged() if reason is None else None
                    cond.notify_all()
                if reason is not None:
                    self._next_slot()
                    with cond:  # (a re-entrant lock) nobody sees the last row done before the stop
                        self._record_last(sent)
                        self._stop(None, reason, None)
                    return
                if item is None:
                    speed = np.abs(self._targets_last - self._targets_prev) / self.period_s
                    if np.any(speed > self.underrun_speed_rad_s):
                        i = int(np.argmax(speed - self.underrun_speed_rad_s))
                        self._next_slot()
                        with cond:
                            self._record_last(sent)
                            self._stop(i, f"setpoint underrun: the look-ahead buffer ran dry while moving at "
                                          f"{speed[i]:.3f} rad/s (the host did not keep up)", None)
                        return
                    row = self._targets_last
                else:
                    row, tag, index, size = item
                    if index == 0:
                        rec = _Recorder(tag, size, self.n)
                        with cond:
                            self._open.append(rec)
                    else:
                        rec = self._open[-1]
                self._cycle_once(row)
                if sent is not None:
                    self._record(*sent)
                sent = None if item is None else (rec, row, self._sync_cycle, self._sync_time)
        except DriveFault:
            pass  # self.fault holds it
        except Exception as e:  # a CAN error, a closed socket: stop what can still be stopped
            if self.fault is None:
                try:
                    self._stop(None, f"cycle loop failed: {type(e).__name__}: {e}", None)
                except Exception:
                    self.fault = DriveFault(f"host: cycle loop failed at cycle {self._cycle}: {e}; the quick "
                                            f"stop could not be sent", cycle=self._cycle, time_s=self._run_time())
        finally:
            with cond:
                for rec in self._open:  # cut short by a stop: what ran, with its feedback
                    self._completed.append((rec.tag, rec.result(self.counts_per_rad, self._torque_scale)))
                self._open.clear()
                cond.notify_all()

    def _heartbeat_until_closed(self) -> None:
        """After a stop the master is still there: its heartbeat goes on until close(), so the drives keep
        holding in QUICK STOP ACTIVE instead of faulting on a lost master after heartbeat_timeout."""
        period = self.cfg.heartbeat_period_s
        while True:
            with self._cond:
                if self._closing:
                    return
                self._cond.wait(period)
                if self._closing:
                    return
            try:
                for ch in self.channels:
                    ch.bus.send(self._heartbeat_frame)
            except Exception:
                return  # the bus is gone: nothing left to tell the drives

    @property
    def feedback(self) -> Feedback:
        return Feedback(self._sync_cycle, self._sync_time, self._pos / self.counts_per_rad,
                        self._torque * self._torque_scale, self._sw.copy())

    def tension_n(self) -> np.ndarray:
        """Cable tension estimate (n_cables,) N from the last feedback; needs effective_radius_fn."""
        if self.effective_radius_fn is None:
            raise DriveFault("no effective_radius_fn was given to DriveBus.open: tension needs r_e(θ)")
        fb = self.feedback
        n_cables = sum(1 for a in self.axes if a.axis.startswith("cable"))
        r = self.effective_radius_fn(fb.position_rad[:n_cables])
        return fb.tension_n(r)

    # -- stopping --------------------------------------------------------------------------------------------
    def _stop(self, i: int | None, what: str, code: int | None) -> DriveFault:
        """Quick stop on every axis in this cycle (RPDOs then SYNC per channel), then send nothing more."""
        k, now = self._cycle, self._run_time()
        self._cw = [int(Controlword.QUICK_STOP)] * self.n
        self._counts_out = np.rint(self._targets_last * self.counts_per_rad).astype(np.int64).tolist()
        self._vff_out = [0] * self.n
        try:
            self._send_cyclic()
        finally:
            self._streaming = False
            self.buffer.clear()
            who = self._where(i) if i is not None else "host"
            self.fault = DriveFault(
                f"{who}: {what} at cycle {k} (t = {now:.4f} s); quick stop sent to all {self.n} axes in "
                f"cycle {k}, no further targets", node=self.node_ids[i] if i is not None else None,
                cycle=k, time_s=now, code=code)
        return self.fault

    def quick_stop_all(self, reason: str) -> DriveFault:
        """Stop every axis now (in one cycle) and refuse further targets; returns the DriveFault."""
        if self.fault is not None:
            return self.fault
        if self.threaded and self._thread is not None and self._thread.is_alive():
            wait_s = max(1.0, 10 * self.period_s)
            with self._cond:
                self._stop_request = reason
                self._cond.notify_all()
                self._cond.wait_for(lambda: self.fault is not None or not self._thread.is_alive(), wait_s)
            if self.fault is not None:
                return self.fault
            if self._thread.is_alive():
                raise DriveFault(f"host: the cycle loop did not stop within {wait_s} s ({reason})")
        self._next_slot()
        return self._stop(None, reason, None)

    @property
    def stopped(self) -> bool:
        return self.fault is not None

    @property
    def cycle_count(self) -> int:
        return self._cycle

    def close(self) -> None:
        """Stop the cycle loop and the receive threads and release the buses.

        The drives keep holding their last target; without the master's heartbeat they fault (to their
        brakes) after `heartbeat_timeout`, and the next start() resets them."""
        if self._thread is not None:
            with self._cond:
                self._closing = True
                self._cond.notify_all()
            self._thread.join(2.0)
            sys.setswitchinterval(self._switch_interval)
            gc.unfreeze()
        for ch in self.channels:
            if ch.notifier is not None:
                ch.notifier.stop(1.0)
                ch.network.notifier = None
            ch.network.pump = None
            try:
                ch.bus.shutdown()
            except Exception:
                pass
        self.channels = []
