"""Simulated CiA-402 drives: canopen `LocalNode` slaves on python-can's virtual bus, driving their motors.

    SimulatedDrives(bus_cfg: Bus, motor: Motor, servo: Servo, clock: Clock, *, faults=(),
                    electrical: MotorElectrical = None (its defaults), eds=EDS_PATH, bus_factory=None)
        .load_torque_nm          (n_axes,) N·m, settable: the load each winch feels (cable tension × radius)
        .on_step                 optional callable(position_rad (n,), velocity_rad_s (n,), dt_s) -> load (n,)
        .initial_position_rad    (n_axes,) rad, settable before start: absolute encoder positions
        .channel_id(name) -> the virtual channel id the master must open for bus channel `name`
        .process(frames=None)    handle every frame waiting on the simulated side (called by the master's
                                 transport after each send), or
                                 the given [(channel name, can.Message)] (drives in their own process)
        .set_cable_load(torque_nm (m,) or (K, m), delay_s=None)   the load torque of the first m axes, one
                                 row per period from delay_s on (the host's queue ahead of the drives:
                                 sim/load_plan.py)
        .buses() -> [(channel name, can.BusABC)]   the drives' side
        .model                   the axes' CascadeModel (sim/cascade.py); .model.state (n, 6) by CascadeState
        .position_rad, .velocity_rad_s, .torque_nm   (n,) the true motor state (axis coordinates)
        .close()
`bus_factory(channel) -> can.BusABC` replaces the virtual buses (drives in their own process, sim_process.py).
Axis order and coordinates are the master's (`Bus.axes`, rad of winch angle after `direction`).

One python-can `virtual` Bus per channel carries all the simulated drives of that channel; the master uses
another Bus on the same channel. Nothing here runs a thread: the master's transport (`PumpedTransport`, to
which this is an `InProcessPeer`) calls `process()` after it has sent its frames, the drives answer at once,
so a run on a `VirtualClock` is deterministic. Object dictionary, PDO layouts and NMT names: `bus/od.py`.
Per SYNC every drive samples its state into its TPDO, latches the RPDO values it received before the SYNC,
and all axes are stepped together by one vectorised `CascadeModel` over the interpolation period.

Gaps of canopen 2.4.1's `LocalNode` filled here and in sim/drive_config.py (NMT commands, the object
dictionary's hooks; issues #145, #558): received RPDOs are decoded with
struct into arrays (and served back to SDO reads), TPDOs are sent on SYNC, PDO maps written by the master
are re-read from the dictionary on NMT start, NMT reset sends the boot-up and enters PRE-OPERATIONAL, and
the heartbeat is produced on the simulated clock instead of by canopen's periodic-send thread. Each drive
consumes the master's heartbeat as configured in 0x1016 (monitoring starts with the first one received, as
CiA 301 says) and faults with EMCY 0x8130 when it stays away longer than the consumer time.

The motor (Figure 15, Table 2, Table 3) is `sim/cascade.py`; this module fills its inputs per period: the
setpoint slope of the CSP linear interpolation, the feed-forwards and the load torque. Velocity
feed-forward (Bus.velocity_feedforward): "interpolator" derives it from successive targets (the slope of
the linear interpolation over 0x60C2), "pdo" takes 0x60B1 from RPDO2, "none" leaves it out (the position
loop then lags by v / kp). Disabled or faulted axes hold on their brake.
"""

from __future__ import annotations

import itertools
import math
import operator

import can
import canopen
import numpy as np

from cdpr_printer.bus import cia402
from cdpr_printer.bus.cia402 import State
from cdpr_printer.bus.frames import Frame
from cdpr_printer.bus.local import LocalBus
from cdpr_printer.bus.od import (
    CSP_MODE,
    EDS_PATH,
    FOLLOWING_ERROR_EMCY,
    HEARTBEAT_COB_BASE,
    HEARTBEAT_EMCY,
    NMT_COB_ID,
    NMT_INITIALISING,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    SYNC_COB_ID,
    object_dictionary,
)
from cdpr_printer.config.machine import Bus, Motor, Servo
from cdpr_printer.sim.cascade import N_INPUTS, CascadeInput, CascadeModel, CascadeState, MotorElectrical
from cdpr_printer.sim.drive_config import DriveConfiguration
from cdpr_printer.sim.faults import FAULT_EMCY_CODE, FaultInjector
from cdpr_printer.sim.load_plan import LoadPlan
from cdpr_printer.units import TWO_PI

# the cascade's columns, bound once: the per-SYNC code below uses a dozen a cycle, and looking up an IntEnum
# member costs 70 ns against 7 ns for a module global (Python 3.11)
_SETPOINT, _POSITION, _VELOCITY, _CURRENT = (CascadeState.SETPOINT, CascadeState.POSITION, CascadeState.VELOCITY,
                                             CascadeState.CURRENT)
_SETPOINT_SLOPE, _VELOCITY_FEEDFORWARD = CascadeInput.SETPOINT_SLOPE, CascadeInput.VELOCITY_FEEDFORWARD
_LOAD_TORQUE, _CURRENT_FEEDFORWARD = CascadeInput.LOAD_TORQUE, CascadeInput.CURRENT_FEEDFORWARD

_POWERED = (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
_STATUSWORDS: dict[tuple, int] = {}  # (state, CSP following, following error) -> statusword, filled as met


class SimulatedDrives(DriveConfiguration):
    """All simulated drives of a machine's bus; see the module docstring."""

    _serial = itertools.count(1)

    def __init__(self, bus_cfg: Bus, motor: Motor, servo: Servo, clock, *, faults=(),
                 electrical: MotorElectrical | None = None, eds=EDS_PATH, bus_factory=None):
        self.bus_cfg = bus_cfg
        self.motor = motor
        self.clock = clock
        self.faults = faults if isinstance(faults, FaultInjector) else FaultInjector(faults)
        axes = bus_cfg.axes
        self.n = n = len(axes)
        self.node_ids = [a.node_id for a in axes]
        self.faults.check_nodes(self.node_ids)
        self._index_of = {a.node_id: i for i, a in enumerate(axes)}
        self.direction = np.array([a.direction for a in axes], dtype=float)
        self.counts_per_rad = np.array([a.counts_per_rev / TWO_PI for a in axes])
        self.model = CascadeModel(n, motor, servo, bus_cfg.period_s, electrical or MotorElectrical())
        self.period_s = bus_cfg.period_s
        self.load_torque_nm = np.zeros(n)
        self._load_plan = LoadPlan(bus_cfg.period_s)  # rows from set_cable_load (sim/load_plan.py)
        self.on_step = None
        self.feedforward = bus_cfg.velocity_feedforward
        # drive-side data, per axis
        self.cia_state = [State.NOT_READY_TO_SWITCH_ON] * n
        self.nmt_state = [NMT_INITIALISING] * n
        # what the RPDOs write (lists of n ints: a list item write costs a third of a numpy one)
        self.controlword = [0] * n
        self._cw_applied = [0] * n
        self.target_counts = [0] * n
        self.velocity_offset = [0] * n
        self.torque_offset = [0] * n
        self.mode = [0] * n
        self.following_window_counts = [math.inf] * n
        self.following_error_flag = [False] * n
        # 0x6076 as the master writes it at start-up (read again on NMT start); until then the motor's own
        self.rated_torque_nm = np.full(n, motor.torque_max_nm)
        self._rated_torque_list = self.rated_torque_nm.tolist()
        self._statusword_of: tuple[list, list, list, list[int]] | None = None  # (states, modes, flags, words)
        self.quick_stop_decel = np.full(n, np.inf)  # rad/s², motor side
        self.heartbeat_s = [0.0] * n
        self._next_heartbeat = [math.inf] * n
        self.consumer = [(0, 0.0)] * n  # 0x1016:1 per axis: (producer node id, consumer time s)
        self._fault_at = [0.0] * n
        self._heard: dict[int, float] = {}  # producer node id -> time of its last heartbeat
        self._watch_until = -math.inf  # before this no consumer can time out (-inf: check them all)
        self._held_tpdos: list[list[can.Message]] = [[] for _ in range(n)]
        self._rpdo_slots: dict[int, tuple] = {}
        self._tpdos: list[list[tuple]] = [[] for _ in range(n)]
        self._synced = [False] * n  # the axes whose SYNC came since the last step
        self.sync_count = 0
        self.emcy_sent: list[tuple[int, int, float]] = []  # (node, code, time)
        # canopen side: one Bus and Network per channel
        tag = next(self._serial)
        self._channel_ids = {}
        self._channels = []
        self.nodes: list[canopen.LocalNode] = [None] * n
        for ch in bus_cfg.channels:
            cid = f"{ch.channel}@sim{tag}"
            self._channel_ids[ch.name] = cid
            if bus_factory is None:
                bus = LocalBus(channel=cid, receive_own_messages=False)  # python-can's virtual copies each frame
            else:
                bus = bus_factory(ch)
            network = canopen.Network(bus)  # no Notifier: process() delivers frames
            idx = [i for i, a in enumerate(axes) if a.channel == ch.name]
            for i in idx:
                node_id = axes[i].node_id
                node = canopen.LocalNode(node_id, object_dictionary(node_id, str(eds)))
                network.add_node(node)
                network.unsubscribe(NMT_COB_ID, node.nmt.on_command)
                # canopen's NmtSlave starts a periodic-send thread on a 0x1017 write: heartbeats are ours
                node._write_callbacks.clear()
                node.add_write_callback(self._make_write_callback(i))
                node.add_read_callback(self._make_read_callback(i))
                self.nodes[i] = node
            network.subscribe(NMT_COB_ID, self._make_nmt_handler(idx))
            self._channels.append((bus, network, idx))
        self._network_of = {ch.name: nw for ch, (_, nw, _) in zip(bus_cfg.channels, self._channels, strict=True)}
        self._axes_of_network = {id(nw): ix for _, nw, ix in self._channels}
        self._bus_index = [self._bus_of(i) for i in range(n)]
        self._tpdo_keys: set[int] = set()
        self._tpdo_layouts: set[tuple] = set()
        self._tpdo_plans: dict[int, tuple | None] = {}  # id(axes of a channel) -> _tpdo_plan(axes)
        self._counts_per_rad_list = self.counts_per_rad.tolist()
        self._counts_per_rad_max = max(self._counts_per_rad_list)
        self._state_key = None  # the cia_state tuple _step last derived its masks from, and the masks
        self._state_masks = None
        for i in range(n):
            self._reset_application(i)
            self.nmt_state[i] = NMT_PRE_OPERATIONAL  # powered up: boot-up done, pre-operational
        self._closed = False

    # -- public -----------------------------------------------------------------------------------------
    def channel_id(self, name: str) -> str:
        return self._channel_ids[name]

    def buses(self) -> list[tuple[str, can.BusABC]]:
        """(channel name, python-can Bus) of the drives' side of every channel."""
        return [(ch.name, bus) for ch, (bus, _, _) in zip(self.bus_cfg.channels, self._channels, strict=True)]

    @property
    def initial_position_rad(self) -> np.ndarray:
        return self.direction * self.model.state[:, _POSITION]

    @initial_position_rad.setter
    def initial_position_rad(self, value) -> None:
        th = self.direction * np.broadcast_to(np.asarray(value, dtype=float), (self.n,))
        self.model.state[:] = 0.0
        self.model.state[:, _POSITION] = th
        self.model.state[:, _SETPOINT] = th

    @property
    def position_rad(self) -> np.ndarray:
        """True winch angle (axis coordinates), not quantised."""
        return self.direction * self.model.state[:, _POSITION]

    @property
    def velocity_rad_s(self) -> np.ndarray:
        return self.direction * self.model.state[:, _VELOCITY]

    @property
    def torque_nm(self) -> np.ndarray:
        """Motor torque kt·i (axis coordinates)."""
        return self.direction * self.model.kt * self.model.state[:, _CURRENT]

    def state_of(self, node_id: int) -> State:
        return self.cia_state[self._index_of[node_id]]

    def process(self, frames=None) -> None:
        """Handle every waiting frame in order (or the given [(channel name, msg)]); after a SYNC, step the
        motors one period; then produce and check heartbeats."""
        now = self.clock.now()
        synced = self._synced
        synced[:] = [False] * self.n
        if frames is None:
            for bus, network, _ in self._channels:
                recv = bus.recv
                while True:
                    msg = recv(0)
                    if msg is None:
                        break
                    self._handle(network, msg, now)
        else:
            # frames as they came off a real bus: several cycles may be in one batch, so the motors step
            # at each SYNC, before the next cycle's RPDOs are latched
            networks = self._network_of
            for name, msg in frames:
                self._handle(networks[name], msg, now)
                if msg.arbitration_id == SYNC_COB_ID:
                    self._step()
                    synced[:] = [False] * self.n
        if True in synced:
            self._step()
        self._heartbeats(now)

    def _handle(self, network, msg, now: float) -> None:
        cid = msg.arbitration_id
        slot = self._rpdo_slots.get(cid)
        if slot is not None:
            i, st, arrays = slot
            if self.nmt_state[i] == NMT_OPERATIONAL:
                if len(arrays) == 2:  # RPDO1: controlword, target position
                    a, b = arrays
                    a[i], b[i] = st.unpack_from(msg.data)
                else:
                    for arr, v in zip(arrays, st.unpack_from(msg.data), strict=True):
                        arr[i] = v
        elif cid == SYNC_COB_ID:
            self._on_sync(network, now)
        elif HEARTBEAT_COB_BASE + 1 <= cid <= HEARTBEAT_COB_BASE + 0x7F and not msg.is_remote_frame:
            self._heard[cid - HEARTBEAT_COB_BASE] = now
            self._watch_until = -math.inf
        elif not (msg.is_error_frame or msg.is_remote_frame):
            network.notify(cid, msg.data, now)

    def set_cable_load(self, torque_nm, delay_s: float | None = None) -> None:
        """The load torque (cable tension × winding radius) of the first m axes, N·m: torque_nm (m,) is one
        load, (K, m) one row per period. Without delay_s it applies at once (rows from the next SYNC on);
        with it, from the first SYNC at or after delay_s from now — the host passes how far ahead of the
        drives its setpoints are queued, so each row meets the setpoint it belongs to. The last row stays."""
        rows = np.atleast_2d(np.asarray(torque_nm, dtype=float))
        if delay_s is None:
            self._load_plan.clear()
            self.load_torque_nm[: rows.shape[1]] = rows[0]
            if rows.shape[0] == 1:
                return
            delay_s = 0.0
        self._load_plan.add(self.clock.now() + delay_s, rows)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for bus, _, _ in self._channels:
            bus.shutdown()

    # -- SYNC ---------------------------------------------------------------------------------------------
    def _on_sync(self, network, now: float) -> None:
        self.sync_count += 1
        idx = self._axes_of_network[id(network)]
        x = self.model.state
        if self.faults.faults:
            for f in self.faults.take_due("fault", now):
                i = self._index_of[f.node]
                if i in idx:
                    self._enter_fault(i, FAULT_EMCY_CODE, now)
        controlword, nmt, applied, states = self.controlword, self.nmt_state, self._cw_applied, self.cia_state
        # the usual SYNC: every drive operational, no controlword changed, no state passing by itself
        if (controlword != applied or nmt.count(NMT_OPERATIONAL) != self.n
                or State.FAULT_REACTION_ACTIVE in states or State.NOT_READY_TO_SWITCH_ON in states):
            for i in idx:
                if nmt[i] != NMT_OPERATIONAL:
                    continue
                cw = controlword[i]
                state = states[i]
                transient = state is State.FAULT_REACTION_ACTIVE or state is State.NOT_READY_TO_SWITCH_ON
                if cw != applied[i] or transient:
                    command = cia402.command_from_controlword(cw, applied[i])
                    applied[i] = cw
                    new = cia402.next_state(state, command)
                    if new is not state:
                        if new is State.OPERATION_ENABLED and state is not State.QUICK_STOP_ACTIVE:
                            th = x[i, _POSITION]
                            x[i, _SETPOINT] = th  # demand starts at the actual position
                            self.target_counts[i] = int(round(th * self.counts_per_rad[i]))
                        if new is State.SWITCH_ON_DISABLED and state is State.FAULT:
                            self.following_error_flag[i] = False
                        states[i] = new
        # drive-side following error, on the state at this SYNC; the state's columns as lists, once
        columns = x.T.tolist()
        setpoint, position = columns[_SETPOINT], columns[_POSITION]
        window, cpr = self.following_window_counts, self._counts_per_rad_list
        # the largest error times the largest counts/rad within the smallest window: every axis is within its
        # own (rounding is monotonic), and the loop is not needed
        if max(map(abs, map(operator.sub, setpoint, position))) * self._counts_per_rad_max > min(window):
            for i in idx:
                if abs((setpoint[i] - position[i]) * cpr[i]) > window[i] and states[i] is State.OPERATION_ENABLED:
                    self.following_error_flag[i] = True
                    self._enter_fault(i, FOLLOWING_ERROR_EMCY, now)
        self._send_tpdos(idx, now, columns)
        synced = self._synced
        for i in idx:
            synced[i] = True

    def _send_tpdos(self, idx, now: float, columns: list[list[float]]) -> None:
        """Each operational drive's TPDOs, packed into its own frames (the bus hands them on without copying
        them: the master reads them before the next SYNC packs them again); a held (late) TPDO is a copy.
        columns: the cascade state by column (CascadeState), lists of n."""
        # per axis in plain Python: for 9 values that is cheaper than a dozen numpy calls, and the same
        # arithmetic (floor(p·c + 0.5); round half to even as np.rint; the clip of the 16-bit torque)
        cpr = self._counts_per_rad_list
        keys = self._tpdo_keys
        values = {}
        if 0x6041 in keys:
            values[0x6041] = self._statuswords()
        if 0x6064 in keys or 0x60F4 in keys:
            position = columns[_POSITION]
            values[0x6064] = [math.floor(p * c + 0.5) for p, c in zip(position, cpr, strict=True)]
            if 0x60F4 in keys:
                values[0x60F4] = [round((s - p) * c) for s, p, c in zip(columns[_SETPOINT], position, cpr,
                                                                        strict=True)]
        if 0x606C in keys:
            values[0x606C] = [round(v * c) for v, c in zip(columns[_VELOCITY], cpr, strict=True)]
        if 0x6077 in keys:
            k = 1000.0 * self.model.kt
            values[0x6077] = [min(max(round(k * a / r), -32768), 32767)
                              for a, r in zip(columns[_CURRENT], self._rated_torque_list, strict=True)]
        values[0x6061] = self.mode
        nmt = self.nmt_state
        faults = self.faults if self.faults.faults else None
        if faults is None and nmt.count(NMT_OPERATIONAL) == self.n:
            plan = self._tpdo_plans.get(id(idx), False)
            if plan is False:
                plan = self._tpdo_plans[id(idx)] = self._tpdo_plan(idx)
            if plan is not None:  # the usual SYNC: one TPDO per drive, all of one layout, none held back
                layout, entries = plan
                rows = list(zip(*[values[key] for key in layout], strict=True))
                for data, pack_into, send, frame, i in entries:
                    pack_into(data, 0, *rows[i])
                    send(frame)
                return
        # each layout's values per axis, as one tuple per axis
        rows = {layout: list(zip(*[values[key] for key in layout], strict=True)) for layout in self._tpdo_layouts}
        for i in idx:
            if nmt[i] != NMT_OPERATIONAL:
                continue
            late = faults is not None and faults.active("late-tpdo", self.node_ids[i], now)
            held = self._held_tpdos[i]
            send = self._bus_index[i].send
            if not late and not held:
                for frame, st, layout in self._tpdos[i]:
                    st.pack_into(frame.data, 0, *rows[layout][i])
                    send(frame)
                continue
            out = []
            for frame, st, layout in self._tpdos[i]:
                data = st.pack(*rows[layout][i])
                out.append(Frame(arbitration_id=frame.arbitration_id, data=data, is_extended_id=False))
            if late:
                out_now, self._held_tpdos[i] = held, out
            else:
                out_now, self._held_tpdos[i] = held + out, []
            for m in out_now:
                send(m)

    def _tpdo_plan(self, idx) -> tuple | None:
        """(layout, [(frame data, pack_into, send, frame, axis)]) for the axes idx of one channel when each
        has one TPDO and all share a layout, else None (then _send_tpdos takes them one by one)."""
        tpdos = [self._tpdos[i] for i in idx]
        if not all(len(tp) == 1 for tp in tpdos) or len({tp[0][2] for tp in tpdos}) != 1:
            return None
        entries = [(frame.data, st.pack_into, self._bus_index[i].send, frame, i)
                   for i, ((frame, st, _keys),) in zip(idx, tpdos, strict=True)]
        return tpdos[0][0][2], entries

    def _step(self) -> None:
        n = self.n
        x = self.model.state
        key = self.cia_state
        if key != self._state_key:  # the states change rarely: their masks are kept until they do
            self._state_key = key[:]
            self._state_masks = (np.array([s in _POWERED for s in key]),
                                 np.array([s is State.OPERATION_ENABLED for s in key]))
            self._state_all_enabled = bool(self._state_masks[1].all())
        powered_state, enabled = self._state_masks
        all_synced = False not in self._synced  # the usual case: one SYNC for every axis
        synced = None if all_synced else np.array(self._synced)
        powered = powered_state if all_synced else powered_state & synced
        t = self.period_s
        u = np.zeros((n, N_INPUTS))
        target = np.array(self.target_counts, dtype=float) / self.counts_per_rad
        all_enabled = self._state_all_enabled  # the usual case while printing: no masks to apply
        slope = (target - x[:, _SETPOINT]) / t
        if not all_enabled:
            quick = powered & ~enabled
            slope = np.where(enabled, slope, 0.0)
            if quick.any():
                # quick stop: the setpoint decelerates at 0x6085, then holds
                v0 = x[:, _VELOCITY]
                dv = self.quick_stop_decel * t
                slowed = np.where(np.isfinite(dv), np.sign(v0) * np.maximum(np.abs(v0) - dv, 0.0), 0.0)
                slope = np.where(quick, slowed, slope)
        else:
            quick = None
        u[:, _SETPOINT_SLOPE] = slope
        if self.feedforward == "interpolator":
            u[:, _VELOCITY_FEEDFORWARD] = slope
        elif self.feedforward == "pdo":
            offset = np.array(self.velocity_offset, dtype=float) / self.counts_per_rad
            u[:, _VELOCITY_FEEDFORWARD] = offset if quick is None else np.where(enabled, offset,
                                                                                np.where(quick, slope, 0.0))
        if any(self.torque_offset):  # (0x60B2 is mapped by no RPDO the master writes: mostly all zero)
            torque_offset_a = np.array(self.torque_offset, dtype=float) * self.rated_torque_nm / 1000.0 / self.model.kt
            u[:, _CURRENT_FEEDFORWARD] = torque_offset_a if all_enabled else np.where(enabled, torque_offset_a, 0.0)
        if self.on_step is not None:
            load = np.asarray(self.on_step(self.position_rad, self.velocity_rad_s, t), dtype=float)
        else:
            if self._load_plan:
                self._load_plan.advance(self.clock.now(), self.load_torque_nm)
            load = self.load_torque_nm
        u[:, _LOAD_TORQUE] = self.direction * load
        if all_synced:
            self.model.step(u, powered)
            if all_enabled:  # the ramp ends exactly on the target (no drift from the matrix product)
                self.model.state[:, _SETPOINT] = target
                return
        else:
            old = self.model.state.copy()
            self.model.step(u, powered)
            self.model.state[~synced] = old[~synced]
        if enabled.any():
            # the ramp ends exactly on the target (no drift from the matrix product)
            ramp = enabled if all_synced else enabled & synced
            self.model.state[ramp, _SETPOINT] = target[ramp]

    # -- CiA-402 and NMT ---------------------------------------------------------------------------------
    def _statuswords(self) -> list[int]:
        """Every drive's statusword, made again only when a state, mode or following-error flag changed."""
        known = self._statusword_of
        if (known is None or known[0] != self.cia_state or known[1] != self.mode
                or known[2] != self.following_error_flag):
            words = [self._statusword(i) for i in range(self.n)]
            known = self._statusword_of = (self.cia_state[:], self.mode[:], self.following_error_flag[:], words)
        return known[3]

    def _statusword(self, i: int) -> int:
        state = self.cia_state[i]
        key = (state, state is State.OPERATION_ENABLED and self.mode[i] == CSP_MODE, bool(self.following_error_flag[i]))
        sw = _STATUSWORDS.get(key)
        if sw is None:
            extra = cia402.SW_REMOTE
            if key[1]:
                extra |= cia402.SW_CSP_FOLLOWING
            if key[2]:
                extra |= cia402.SW_FOLLOWING_ERROR
            sw = _STATUSWORDS[key] = cia402.statusword_for(state, extra)
        return sw

    def _enter_fault(self, i: int, code: int, now: float) -> None:
        if self.cia_state[i] in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        self.cia_state[i] = State.FAULT_REACTION_ACTIVE
        self._fault_at[i] = now
        node = self.nodes[i]
        node.data_store.setdefault(0x1001, {})[0] = bytes([0x01 | (0x02 if code & 0xF000 == 0x2000 else 0)])
        node.emcy.send(code, 0x01)
        self.emcy_sent.append((self.node_ids[i], code, now))

    def _reset_application(self, i: int) -> None:
        node = self.nodes[i]
        node.data_store.clear()
        self.cia_state[i] = State.SWITCH_ON_DISABLED  # NOT READY passes at once (transition 1)
        self.controlword[i] = 0
        self._cw_applied[i] = 0
        self.mode[i] = 0
        self.following_error_flag[i] = False
        self.heartbeat_s[i] = 0.0
        self._next_heartbeat[i] = math.inf
        self.consumer[i] = (0, 0.0)
        self._held_tpdos[i] = []
        self._drop_pdos(i)

    def _drop_pdos(self, i: int) -> None:
        self._rpdo_slots = {c: s for c, s in self._rpdo_slots.items() if s[0] != i}
        self._tpdos[i] = []
        self._tpdo_plans = {}

    def _schedule_heartbeat(self, i: int) -> None:
        period = self.heartbeat_s[i]
        self._next_heartbeat[i] = self.clock.now() + period if period > 0 else math.inf

    def _heartbeats(self, now: float) -> None:
        if State.FAULT_REACTION_ACTIVE in self.cia_state:
            for i, state in enumerate(self.cia_state):
                # the fault reaction ends on the drive's own time, SYNC or not (a master that fell silent)
                if state is State.FAULT_REACTION_ACTIVE and now - self._fault_at[i] >= self.period_s:
                    self.cia_state[i] = State.FAULT
        if now >= self._watch_until:
            # the consumers: each heard producer checked, and the earliest time one can next time out kept
            # (less 1 ns for rounding), so that the SYNCs before it skip this loop; a heartbeat received or
            # a consumer configured starts it again
            watch = math.inf
            for i, (producer, timeout_s) in enumerate(self.consumer):
                if producer:
                    heard = self._heard.get(producer)
                    if heard is None:
                        continue
                    if self.nmt_state[i] == NMT_OPERATIONAL and now - heard > timeout_s:
                        self._enter_fault(i, HEARTBEAT_EMCY, now)
                        self.consumer[i] = (0, 0.0)  # reported once; configured again at the next start
                        continue
                    watch = min(watch, heard + timeout_s - 1e-9)
            self._watch_until = watch
        if now < min(self._next_heartbeat):
            return
        for i in range(self.n):
            if now >= self._next_heartbeat[i]:
                period = self.heartbeat_s[i]
                while self._next_heartbeat[i] <= now:
                    self._next_heartbeat[i] += period
                if self.faults.active("heartbeat", self.node_ids[i], now):
                    continue
                self._bus_of(i).send(can.Message(arbitration_id=HEARTBEAT_COB_BASE + self.node_ids[i],
                                                 data=bytes([self.nmt_state[i]]), is_extended_id=False))

    def _bus_of(self, i: int):
        for bus, _, idx in self._channels:
            if i in idx:
                return bus
        raise KeyError(i)
