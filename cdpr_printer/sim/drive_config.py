"""What the master configures in a simulated drive: NMT commands, SDO writes and reads of its object
dictionary, and the PDO maps and CiA-402 parameters read back from it at NMT start.

    DriveConfiguration    a part of `SimulatedDrives` (sim/drives.py; a mixin: it works on its fields)
        ._make_nmt_handler(axes) -> canopen subscriber of the NMT COB-ID for the axes of one channel
        ._nmt_command(i, cmd)    reset node / communication (boot-up message), start, stop, pre-operational
        ._load_parameters(i)     on NMT start: RPDO slots and TPDO frames from the PDO maps, mode, following
                                 window, rated torque, quick-stop deceleration, interpolation period
        ._make_write_callback(i), ._make_read_callback(i)   canopen LocalNode hooks: 0x6060 (CSP only),
                                 0x1017 heartbeat, 0x1016 consumer; reads of the live drive values
Faults: `sdo-abort` aborts every SDO write of its node (sim/faults.py).
"""

from __future__ import annotations

import math
import struct

import can
from canopen.sdo import SdoAbortedError

from cdpr_printer.bus.frames import Frame
from cdpr_printer.bus.od import (
    CSP_MODE,
    HEARTBEAT_COB_BASE,
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_INITIALISING,
    NMT_OPERATIONAL,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    NMT_STOPPED,
    PARAMETER_ERROR_EMCY,
    pdo_struct,
)
from cdpr_printer.sim.cascade import CascadeState
from cdpr_printer.sim.faults import SDO_ABORT_CODE

_POSITION, _VELOCITY, _CURRENT = CascadeState.POSITION, CascadeState.VELOCITY, CascadeState.CURRENT


class DriveConfiguration:
    """NMT and object-dictionary side of `SimulatedDrives`; see the module docstring."""

    def _make_nmt_handler(self, idx):
        def on_nmt(can_id, data, timestamp):
            cmd, target = data[0], data[1]
            for i in idx:
                if target not in (0, self.node_ids[i]):
                    continue
                self._nmt_command(i, cmd)
        return on_nmt

    def _nmt_command(self, i: int, cmd: int) -> None:
        node = self.nodes[i]
        if cmd in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
            if cmd == NMT_RESET_NODE:
                self._reset_application(i)
            else:
                for key in [k for k in node.data_store if 0x1000 <= k < 0x2000]:
                    del node.data_store[key]
                self._drop_pdos(i)
            self.nmt_state[i] = NMT_INITIALISING
            self._bus_of(i).send(can.Message(arbitration_id=HEARTBEAT_COB_BASE + self.node_ids[i],
                                             data=bytes([NMT_INITIALISING]), is_extended_id=False))  # boot-up
            self.nmt_state[i] = NMT_PRE_OPERATIONAL  # canopen's slave would stay INITIALISING
            self._schedule_heartbeat(i)
        elif cmd == NMT_START:
            self._load_parameters(i)
            self.nmt_state[i] = NMT_OPERATIONAL
        elif cmd == NMT_STOP:
            self.nmt_state[i] = NMT_STOPPED
        elif cmd == NMT_ENTER_PRE_OPERATIONAL:
            self.nmt_state[i] = NMT_PRE_OPERATIONAL

    def _load_parameters(self, i: int) -> None:
        """Re-read what the master configured: PDO maps and the CiA-402 parameters (on NMT start)."""
        node = self.nodes[i]
        sdo = node.sdo
        self._drop_pdos(i)
        node.rpdo.read()
        node.tpdo.read()
        arrays = {0x6040: self.controlword, 0x607A: self.target_counts, 0x60B1: self.velocity_offset,
                  0x60B2: self.torque_offset}
        for pdo_map in node.rpdo.map.values():
            if pdo_map.enabled and pdo_map.map:
                st, keys = pdo_struct(pdo_map)
                self._rpdo_slots[pdo_map.cob_id] = (i, st, tuple(arrays[k] for k in keys))
        for pdo_map in node.tpdo.map.values():
            if pdo_map.enabled and pdo_map.map:
                st, keys = pdo_struct(pdo_map)
                frame = Frame(arbitration_id=pdo_map.cob_id, data=bytearray(st.size), is_extended_id=False)
                self._tpdos[i].append((frame, st, keys))
        self._tpdo_keys = {k for tp in self._tpdos for _f, _st, ks in tp for k in ks}
        self._tpdo_layouts = {ks for tp in self._tpdos for _f, _st, ks in tp}
        self._tpdo_plans = {}
        self.mode[i] = sdo[0x6060].raw
        window = sdo[0x6065].raw
        self.following_window_counts[i] = math.inf if window == 0xFFFFFFFF else float(window)
        self.rated_torque_nm[i] = sdo[0x6076].raw / 1000.0
        self._rated_torque_list = self.rated_torque_nm.tolist()
        decel = sdo[0x6085].raw
        self.quick_stop_decel[i] = math.inf if decel >= 0x7FFFFFFF else decel / self.counts_per_rad[i]
        value, index = sdo[0x60C2][1].raw, sdo[0x60C2][2].raw
        period = value * 10.0 ** index
        if abs(period - self.period_s) > 1e-9:
            # the vectorised model has one period for all drives: a different one is a parameter error
            self._enter_fault(i, PARAMETER_ERROR_EMCY, self.clock.now())

    def _make_write_callback(self, i: int):
        node_id = self.node_ids[i]

        def on_write(index, subindex, od, data):
            if self.faults.active("sdo-abort", node_id, self.clock.now()):
                raise SdoAbortedError(SDO_ABORT_CODE)
            if index == 0x6060:
                mode = struct.unpack("<b", data)[0]
                if mode not in (0, CSP_MODE):
                    raise SdoAbortedError(0x06090030)  # value range exceeded: CSP only
                self.mode[i] = mode
            elif index == 0x1017:
                self.heartbeat_s[i] = struct.unpack("<H", data)[0] / 1000.0
                self._schedule_heartbeat(i)
            elif index == 0x1016 and subindex == 1:
                value = struct.unpack("<I", data)[0]
                producer, ms = (value >> 16) & 0x7F, value & 0xFFFF
                self.consumer[i] = (producer, ms / 1000.0) if producer and ms else (0, 0.0)
                self._heard.pop(producer, None)  # monitoring starts with the next heartbeat
                self._watch_until = -math.inf
        return on_write

    def _make_read_callback(self, i: int):
        def on_read(index, subindex, od):
            x = self.model.state
            if index == 0x6041:
                return self._statusword(i)
            if index == 0x6061:
                return self.mode[i]
            if index == 0x6064:
                return int(math.floor(x[i, _POSITION] * self.counts_per_rad[i] + 0.5))
            if index == 0x606C:
                return int(round(x[i, _VELOCITY] * self.counts_per_rad[i]))
            if index == 0x6077:
                return int(round(1000.0 * self.model.kt * x[i, _CURRENT] / self.rated_torque_nm[i]))
            if index == 0x6040:
                return int(self.controlword[i])
            if index == 0x607A:
                return int(self.target_counts[i])
            return None
        return on_read
