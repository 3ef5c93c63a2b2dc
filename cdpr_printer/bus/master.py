"""CANopen CiA-402 master: the drives of the cables and the extruder in cyclic synchronous position (mode 8).

    DriveBus(bus_cfg: Bus, clock: Clock, transport: Transport, *, motor: Motor, max_speed_rad_s=None,
             quick_stop_decel_rad_s2=None, lateness_limit_s=None, record_lateness=False, eds=EDS_PATH)
                                                 checks the bus budget (ConfigError), opens every channel
    DriveBus.open(bus_cfg, clock, peer: InProcessPeer | None = None, *, motor: Motor, bus_factory=None,
                  **options) -> DriveBus         PumpedTransport(peer) with a peer, else CanTransport(bus_factory)
    .start(fault_reset=True) -> None             NMT reset, SDO configuration, NMT start, enable all
    .cycle(targets_rad (n,)) -> Feedback         one control period: supervise, write RPDOs, SYNC
    .feed(block_rad (K, n)); .run() -> StreamResult   look-ahead buffer and its consumer
    .stream(block_rad (K, n)) -> StreamResult    feed + run
    .submit(block_rad (K, n), tag); .take_completed() -> [(tag, StreamResult)]; .drain()
                                                 queue a block without waiting for it (the host's print path)
    .feedback -> Feedback                        position_rad (n,), torque_nm (n,), statusword (n,)
    .quick_stop_all(reason) -> DriveFault
    .close()
    .threaded, .stopped, .fault, .cycle_count, .queued_s, .overruns, .max_lateness_s, .lateness_s
Axis order is `Bus.axes` (the cables, then the extruder); angles in rad of the winch (or extruder) shaft
after the configured encoder direction, torques in N·m (0x6076 rated torque = motor.torque_max_nm, 1 ‰ per
count). Every failure is a `DriveFault` naming the node, what happened (object and SDO abort code, EMCY
code, statusword, ...) and the cycle and time.

Built on canopen 2.4.1 objects: `RemoteNode` SDO clients for configuration, its `pdo` maps (written with
`PdoMap.save`, and read back as the truth for COB-IDs and layouts), NMT master commands and the EMCY
consumer. Not used, on purpose: `BaseNode402` (sends nothing with synchronous RPDOs, polls in 0.4 s steps)
and `network.sync.start()` (a thread not phase-locked to the RPDOs). The cycle path (bus/cycle.py) packs
every RPDO with struct into pre-built frames, sends them and then the SYNC with `bus.send`, and decodes
TPDOs with struct; canopen's per-variable PDO callbacks stay off that path.

Two choices, independent of each other:
* how frames travel, bus/transport.py: `PumpedTransport` (drives in this process answer after every send,
  no threads) or `CanTransport` (python-can interfaces, a Notifier thread per channel);
* who runs the cycles, bus/streaming.py, chosen by `clock.is_virtual`: the caller (`InlineStreamer`) or a
  cycle thread from the end of `start()` until `close()` (`ThreadedStreamer`).
Master heartbeat: every `heartbeat_period` the master sends its own heartbeat (node `bus.master_node`,
state operational) from the cycle loop, and every drive is configured (0x1016) to consume it within
`heartbeat_timeout`: a host that hangs or dies is noticed by the drives themselves (EMCY 0x8130).
Supervision (bus/supervision.py) runs at the start of every cycle on what has arrived since the previous
SYNC; a fault seen in cycle k is answered by quick-stop RPDOs to every axis and one SYNC per channel in
cycle k, and nothing is sent after that.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from cdpr_printer.bus import cia402
from cdpr_printer.bus.budget import bus_loads, check_budget, rpdo_layouts
from cdpr_printer.bus.buffer import Feedback, SetpointBuffer, StreamResult
from cdpr_printer.bus.cia402 import Controlword, State
from cdpr_printer.bus.cycle import CycleCore
from cdpr_printer.bus.frames import Frame
from cdpr_printer.bus.od import (
    CSP_MODE,
    EDS_PATH,
    EMCY_TEXT,
    HEARTBEAT_COB_BASE,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_INITIALISING,
    NMT_RESET_NODE,
    NMT_START,
    QUICK_STOP_OPTION_HOLD,
    TPDO1_OBJECTS,
    interpolation_period,
    object_dictionary,
    pdo_struct,
)
from cdpr_printer.bus.streaming import InlineStreamer, Streamer, ThreadedStreamer
from cdpr_printer.bus.supervision import Limits
from cdpr_printer.bus.transport import CanTransport, Channel, InProcessPeer, PumpedTransport, Transport
from cdpr_printer.config.machine import Bus, BusChannel, Motor
from cdpr_printer.errors import DriveFault
from cdpr_printer.units import TWO_PI

if TYPE_CHECKING:
    from cdpr_printer.bus.clock import Clock

_LOG = logging.getLogger(__name__)


class DriveBus:
    """The master of all drives of a machine's bus; see the module docstring."""

    def __init__(self, bus_cfg: Bus, clock: Clock, transport: Transport, *, motor: Motor,
                 max_speed_rad_s=None, quick_stop_decel_rad_s2: float | None = None,
                 lateness_limit_s: float | None = None, record_lateness: bool = False, eds=EDS_PATH):
        """Check the budget, open every channel through `transport` and add the nodes; nothing is sent yet.

        max_speed_rad_s (n,) or scalar: the top speed of each axis for the target-jump check (default
        motor.speed_max_rad_s)."""
        check_budget(bus_loads(bus_cfg), bus_cfg.load_ceiling)
        n = len(bus_cfg.axes)
        node_ids = [a.node_id for a in bus_cfg.axes]
        if len(set(node_ids)) != n:
            raise DriveFault(f"bus.axes: node ids {node_ids} are not unique")
        self.cfg = bus_cfg
        self.clock = clock
        self.transport = transport
        self.motor = motor
        self.period_s = bus_cfg.period_s
        self.n = n
        self.axes = bus_cfg.axes
        self.node_ids = node_ids
        self.counts_per_rad = np.array([a.direction * a.counts_per_rev / TWO_PI for a in bus_cfg.axes])
        self.rated_torque_nm = motor.torque_max_nm  # written to 0x6076: the torque feedback's scale
        torque_scale = np.array([a.direction for a in bus_cfg.axes]) * self.rated_torque_nm / 1000.0
        if max_speed_rad_s is None:
            max_speed_rad_s = motor.speed_max_rad_s
        self.quick_stop_decel_rad_s2 = quick_stop_decel_rad_s2
        self.limits = Limits.from_bus(bus_cfg, max_speed_rad_s, lateness_limit_s)
        self._core = core = CycleCore(bus_cfg, clock, transport, self.limits, self.counts_per_rad, torque_scale,
                                      record_lateness)
        self._streamer: Streamer = InlineStreamer(core) if clock.is_virtual else \
            ThreadedStreamer(core, bus_cfg.buffer_time_s)
        self.channels: list[Channel] = []
        self.nodes: list[canopen.RemoteNode] = [None] * n
        try:
            for ch in bus_cfg.channels:
                idx = [i for i, a in enumerate(bus_cfg.axes) if a.channel == ch.name]
                channel = Channel(ch.name, transport.open(ch), idx)
                self.channels.append(channel)
                for i in idx:
                    node = channel.network.add_node(node_ids[i], object_dictionary(node_ids[i], str(eds)))
                    node.sdo.RESPONSE_TIMEOUT = bus_cfg.sdo_timeout_s
                    self._wrap_sdo(i, node)
                    channel.network.subscribe(HEARTBEAT_COB_BASE + node_ids[i], self._heartbeat_handler(i))
                    node.emcy.add_callback(self._emcy_handler(i))
                    self.nodes[i] = node
            core.channels = self.channels
            transport.attach(self.channels)
            missing = [a.axis for a in bus_cfg.axes if not any(a.channel == c.name for c in bus_cfg.channels)]
            if missing:
                raise DriveFault(f"bus.axes {missing}: their channel is not in bus.channels")
        except Exception:
            self.close()
            raise

    @classmethod
    def open(cls, bus_cfg: Bus, clock: Clock, peer: InProcessPeer | None = None, *, motor: Motor,
             bus_factory: Callable[[BusChannel], can.BusABC] | None = None, **options) -> DriveBus:
        """The master over drives in this process (`peer`, pumped) or over python-can: each channel's
        interface from the configuration, or bus_factory(channel) (drives in another process). options:
        those of the constructor."""
        if peer is not None and bus_factory is not None:
            raise ValueError("DriveBus.open: an in-process peer or a bus_factory, not both")
        transport = PumpedTransport(peer) if peer is not None else CanTransport(bus_factory)
        return cls(bus_cfg, clock, transport, motor=motor, **options)

    # -- canopen callbacks -----------------------------------------------------------------------------------
    def _heartbeat_handler(self, i: int):
        core = self._core

        def on_heartbeat(can_id, data, timestamp):
            core.last_heartbeat[i] = self.clock.now()
            if data and data[0] == NMT_INITIALISING:  # the boot-up message
                core.booted[i] = True
        return on_heartbeat

    def _emcy_handler(self, i: int):
        core = self._core

        def on_emcy(entry):
            if entry.code & 0xFF00:  # 0x00xx: error reset or no error
                desc = EMCY_TEXT.get(entry.code) or entry.get_desc() or "unknown"
                core.emcy.append((i, entry.code, desc, self.clock.now()))
        return on_emcy

    def _wait(self, predicate, timeout_s: float) -> bool:
        """Let frames in until predicate() or timeout on the clock; 1 ms steps."""
        end = self.clock.now() + timeout_s
        while True:
            self.transport.exchange()
            if predicate():
                return True
            if self.clock.now() >= end:
                return False
            self.clock.sleep_until(min(self.clock.now() + 0.001, end))

    # -- SDO with names --------------------------------------------------------------------------------------
    def _where(self, i: int) -> str:
        return self._core.where(i)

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
        core = self._core

        def checked(op, verb, index, subindex, *args):
            try:
                return op(index, subindex, *args)
            except SdoAbortedError as e:
                raise DriveFault(f"{self._where(i)}: SDO {verb} of {self._object_name(i, index, subindex)} "
                                 f"aborted with code 0x{e.code:08X} ({e})", node=self.node_ids[i],
                                 code=e.code, cycle=core.cycle, time_s=core.run_time()) from e
            except SdoCommunicationError as e:
                raise DriveFault(f"{self._where(i)}: SDO {verb} of {self._object_name(i, index, subindex)} "
                                 f"got no answer within {self.cfg.sdo_timeout_s} s ({e})",
                                 node=self.node_ids[i], cycle=core.cycle, time_s=core.run_time()) from e

        node.sdo.upload = lambda index, subindex: checked(upload, "read", index, subindex)
        node.sdo.download = lambda index, subindex, data, force_segment=False: checked(
            download, "write", index, subindex, data, force_segment)

    # -- start-up --------------------------------------------------------------------------------------------
    def start(self, fault_reset: bool = True) -> None:
        """NMT reset, SDO configuration of every node, NMT start, CiA-402 enable; raises DriveFault."""
        core = self._core
        self._streamer.prepare()
        core.booted[:] = False
        for node in self.nodes:
            node.nmt.send_command(NMT_RESET_NODE)
        boot_timeout = max(self.cfg.state_timeout_s, 1.0)
        if not self._wait(lambda: core.booted.all(), boot_timeout):
            quiet = np.flatnonzero(~core.booted)
            silent = [self._where(i) for i in quiet]
            raise DriveFault(f"no boot-up within {boot_timeout} s after NMT reset from {', '.join(silent)}",
                             node=self.node_ids[int(quiet[0])], time_s=core.run_time())
        for node in self.nodes:
            node.nmt.send_command(NMT_ENTER_PRE_OPERATIONAL)
        for i in range(self.n):
            self._configure(i)
        for ch in self.channels:
            self._build_frames(ch)
        start_counts = [self.nodes[i].sdo[0x6064].raw for i in range(self.n)]
        core.pos[:] = start_counts
        core.rx_count[:] = [0] * self.n  # no TPDO flows before NMT start: from here answers and SYNCs pair up
        core.syncs_sent = 0
        for node in self.nodes:
            node.nmt.send_command(NMT_START)  # operational: PDOs flow from the next SYNC
        core.last_heartbeat[:] = [self.clock.now()] * self.n
        self._enable(fault_reset)
        self._streamer.begin()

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

    def _build_frames(self, ch: Channel) -> None:
        """Pre-built cyclic frames from canopen's PDO maps (their COB-IDs and layouts are the truth)."""
        core = self._core
        ch.rpdos.clear()
        ch.tpdo_slots.clear()
        sources = {0x6041: core.sw, 0x6064: core.pos, 0x6077: core.torque}
        for i in ch.axis_index:
            node = self.nodes[i]
            for pdo_map in node.rpdo.map.values():
                if pdo_map.enabled:
                    st, keys = pdo_struct(pdo_map)
                    msg = Frame(arbitration_id=pdo_map.cob_id, data=bytearray(st.size), is_extended_id=False)
                    ch.rpdos.append((i, msg, st, keys))
            for pdo_map in node.tpdo.map.values():
                if pdo_map.enabled:
                    st, keys = pdo_struct(pdo_map)
                    ch.tpdo_slots[pdo_map.cob_id] = (i, st, tuple(sources[k] for k in keys), core.rx_count)

    def _enable(self, fault_reset: bool) -> None:
        """Walk every drive to OPERATION ENABLED through the cycle loop, each held at its actual position."""
        core = self._core
        deadline = self.clock.now() + self.cfg.state_timeout_s
        enabled = np.zeros(self.n, dtype=bool)
        hold = core.pos.copy()
        core.idle = True
        while True:
            fresh = [c > s for c, s in zip(core.rx_count, core.rx_seen, strict=True)]
            core.rx_seen = core.rx_count[:]
            core.syncs_seen = core.syncs_sent
            core.sync_pending = False
            states = [cia402.state_from_statusword(int(sw)) for sw in core.sw]
            for i in range(self.n):
                if not fresh[i] and core.sync_cycle > 0:
                    continue
                state = states[i] if core.sync_cycle > 0 else None
                if state is State.OPERATION_ENABLED:
                    enabled[i] = True
                    continue
                enabled[i] = False
                hold[i] = core.pos[i]
                if state is State.FAULT and not fault_reset:
                    raise DriveFault(f"{self._where(i)} is in FAULT (statusword 0x{int(core.sw[i]):04X}) "
                                     f"and no fault reset was asked", node=self.node_ids[i],
                                     cycle=core.cycle, time_s=core.run_time())
                cw = cia402.controlword_towards_enabled(state, fault_reset)
                if cw == Controlword.FAULT_RESET and core.cw[i] & 0x80:
                    cw = Controlword.DISABLE_VOLTAGE  # bit 7 must fall before it can rise again
                core.cw[i] = int(cw)
            if enabled.all() and core.sync_cycle > 0:
                break
            if self.clock.now() > deadline:
                late = [f"{self._where(i)} in {states[i].value if states[i] else 'an unknown state'} "
                        f"(statusword 0x{int(core.sw[i]):04X})" for i in np.flatnonzero(~enabled)]
                raise DriveFault(f"not in OPERATION ENABLED within {self.cfg.state_timeout_s} s: "
                                 f"{'; '.join(late)}", node=self.node_ids[int(np.flatnonzero(~enabled)[0])],
                                 cycle=core.cycle, time_s=core.run_time())
            core.next_slot()
            core.counts_out = hold[:]
            core.send_cyclic()
        core.hold_targets(np.array(hold, dtype=np.int64) / self.counts_per_rad)
        core.counts_out = hold[:]
        core.cw = [int(Controlword.ENABLE_OPERATION)] * self.n
        core.emcy.clear()
        core.streaming = True
        core.idle = True

    # -- streaming -------------------------------------------------------------------------------------------
    def cycle(self, targets_rad) -> Feedback:
        """One control period with these targets (n,) rad; returns the feedback of its SYNC."""
        self._streamer.cycle(np.array(targets_rad, dtype=float).reshape(self.n))
        return self.feedback

    def feed(self, block_rad: np.ndarray) -> None:
        """Queue a setpoint block (K, n) rad in the look-ahead buffer (run() consumes it)."""
        self._streamer.feed(block_rad)

    def run(self, max_cycles: int | None = None) -> StreamResult:
        """Run cycles from the buffer until it is empty (or max_cycles); the next run starts a new stream.

        With the cycle loop in its own thread (real clock): wait until what feed() queued has run."""
        return self._streamer.run(max_cycles)

    def stream(self, block_rad: np.ndarray) -> StreamResult:
        """Feed a block (K, n) rad and run it to the end."""
        return self._streamer.stream(block_rad)

    def submit(self, block_rad: np.ndarray, tag: object = None) -> None:
        """Queue a block (K, n) rad; its feedback comes back as (tag, StreamResult) from take_completed().

        Virtual clock: the block runs now. Real clock: it is queued for the cycle thread, waiting while
        more than `bus.buffer_time` is already queued. Raises the DriveFault of a stop."""
        self._streamer.submit(block_rad, tag)

    def take_completed(self, keep=None) -> list[tuple[object, StreamResult]]:
        """The blocks run to their end (or to a stop) since the last call, in order: [(tag, StreamResult)].

        keep(tag) -> True leaves that block's result for a later call."""
        return self._streamer.take_completed(keep)

    def drain(self) -> None:
        """Wait until every queued row has run; raises the DriveFault of a stop."""
        self._streamer.drain()

    @property
    def buffer(self) -> SetpointBuffer:
        return self._core.buffer

    @property
    def queued_s(self) -> float:
        """Setpoints queued ahead of the drives, in s."""
        return len(self._core.buffer) * self.period_s

    @property
    def feedback(self) -> Feedback:
        return self._core.feedback

    @property
    def threaded(self) -> bool:
        """True when the cycles run in their own thread (real clock)."""
        return self._streamer.threaded

    # -- stopping --------------------------------------------------------------------------------------------
    def quick_stop_all(self, reason: str) -> DriveFault:
        """Stop every axis now (in one cycle) and refuse further targets; returns the DriveFault."""
        if self._core.fault is not None:
            return self._core.fault
        return self._streamer.quick_stop(reason)

    @property
    def fault(self) -> DriveFault | None:
        return self._core.fault

    @property
    def stopped(self) -> bool:
        return self._core.fault is not None

    # -- how well the period was kept ------------------------------------------------------------------------
    @property
    def cycle_count(self) -> int:
        return self._core.cycle

    @property
    def overruns(self) -> int:
        """Cycles whose slot came more than a quarter period late."""
        return self._core.overruns

    @overruns.setter
    def overruns(self, value: int) -> None:
        self._core.overruns = value

    @property
    def max_lateness_s(self) -> float:
        return self._core.max_lateness_s

    @property
    def lateness_s(self) -> list[float]:
        """Every cycle's lateness in s, with record_lateness (else empty)."""
        return self._core.lateness_s

    def close(self) -> None:
        """Stop the cycle loop and the receive threads and release the buses.

        The drives keep holding their last target; without the master's heartbeat they fault (to their
        brakes) after `heartbeat_timeout`, and the next start() resets them."""
        self._streamer.close()
        self.transport.detach()
        for ch in self.channels:
            try:
                ch.bus.shutdown()
            except Exception as e:  # a bus already gone (closed socket): nothing left to release
                _LOG.debug("shutdown of %s: %s", ch.name, e)
        self.channels = []
        self._core.channels = []
