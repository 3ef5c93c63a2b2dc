"""The drives' object dictionary and the names of the standard: shared by the master and the simulated drives.

    EDS_PATH                          the drive's EDS (data/cdpr_drive.eds): the single truth for indices and types
    object_dictionary(node_id, eds=str(EDS_PATH)) -> canopen.ObjectDictionary   parsed once per node id (cached)
    pdo_struct(pdo_map) -> (struct.Struct, object indices (tuple[int, ...]))     how the cycle path packs a PDO
    interpolation_period(period_s) -> (value, index)   0x60C2 with value · 10**index == period_s
    RPDO1_OBJECTS, RPDO2_FEEDFORWARD_OBJECTS, TPDO1_OBJECTS   PDO layouts ((index, subindex), ...)
    OBJECT_BITS                       bits of every mapped object (the bus budget's frame sizes)
    FEEDFORWARD_CHOICES               the values of Bus.velocity_feedforward
    CSP_MODE, QUICK_STOP_OPTION_HOLD  0x6060 and 0x605A values the master writes
    EMCY_TEXT {code: text}; FOLLOWING_ERROR_EMCY, HEARTBEAT_EMCY, PARAMETER_ERROR_EMCY
    NMT_RESET_NODE, NMT_RESET_COMMUNICATION, NMT_ENTER_PRE_OPERATIONAL, NMT_START, NMT_STOP   NMT command codes
    NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL   NMT states (heartbeat byte)
    SYNC_COB_ID, NMT_COB_ID, HEARTBEAT_COB_BASE   CiA 301 predefined identifiers
The NMT codes are canopen's own (`canopen.nmt.NMT_COMMANDS`, `NMT_STATES`), looked up by their names in the
standard, so neither end writes a raw 0x81 or 127.
"""

from __future__ import annotations

import functools
import struct
from pathlib import Path

import canopen
from canopen.nmt import NMT_COMMANDS, NMT_STATES
from canopen.objectdictionary import datatypes

EDS_PATH = Path(__file__).parent.parent / "data" / "cdpr_drive.eds"
CSP_MODE = 8  # 0x6060 modes of operation: cyclic synchronous position
QUICK_STOP_OPTION_HOLD = 6  # 0x605A: quick-stop ramp, then stay in QUICK STOP ACTIVE, holding

# PDO layouts (index, subindex); the budget and both ends derive their frames from these
RPDO1_OBJECTS = ((0x6040, 0), (0x607A, 0))  # controlword, target position
RPDO2_FEEDFORWARD_OBJECTS = ((0x60B1, 0),)  # velocity offset, only with velocity_feedforward "pdo"
TPDO1_OBJECTS = ((0x6041, 0), (0x6064, 0), (0x6077, 0))  # statusword, position actual, torque actual
OBJECT_BITS = {0x6040: 16, 0x607A: 32, 0x60B1: 32, 0x6041: 16, 0x6064: 32, 0x6077: 16}
FEEDFORWARD_CHOICES = ("interpolator", "pdo", "none")

# EMCY codes (CiA 301 / 402) worth a precise word; others get canopen's class description
FOLLOWING_ERROR_EMCY = 0x8611
HEARTBEAT_EMCY = 0x8130
PARAMETER_ERROR_EMCY = 0x6320
EMCY_TEXT = {
    0x2310: "continuous over-current", 0x3210: "DC-link over-voltage", 0x4310: "drive over-temperature",
    PARAMETER_ERROR_EMCY: "parameter error", 0x7305: "position encoder error",
    HEARTBEAT_EMCY: "heartbeat or life guard error", FOLLOWING_ERROR_EMCY: "following error",
}

# NMT (CiA 301 §7.2.8.3): command specifiers and the states a heartbeat reports
NMT_RESET_NODE = NMT_COMMANDS["RESET"]
NMT_RESET_COMMUNICATION = NMT_COMMANDS["RESET COMMUNICATION"]
NMT_ENTER_PRE_OPERATIONAL = NMT_COMMANDS["PRE-OPERATIONAL"]
NMT_START = NMT_COMMANDS["OPERATIONAL"]
NMT_STOP = NMT_COMMANDS["STOPPED"]
_NMT_STATE_CODE = {name: code for code, name in NMT_STATES.items()}
NMT_INITIALISING = _NMT_STATE_CODE["INITIALISING"]  # also the boot-up message's byte
NMT_STOPPED = _NMT_STATE_CODE["STOPPED"]
NMT_OPERATIONAL = _NMT_STATE_CODE["OPERATIONAL"]
NMT_PRE_OPERATIONAL = _NMT_STATE_CODE["PRE-OPERATIONAL"]

NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
HEARTBEAT_COB_BASE = 0x700  # + node id

_STRUCT_CODES = {
    datatypes.INTEGER8: "b", datatypes.INTEGER16: "h", datatypes.INTEGER32: "i",
    datatypes.UNSIGNED8: "B", datatypes.UNSIGNED16: "H", datatypes.UNSIGNED32: "I",
}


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


def interpolation_period(period_s: float) -> tuple[int, int]:
    """0x60C2 (value, index) with value · 10**index == period_s, value in 1..255."""
    for index in range(0, -7, -1):
        value = period_s / 10.0**index
        if 1 <= round(value) <= 255 and abs(round(value) - value) < 1e-6 * max(value, 1.0):
            return int(round(value)), index
    raise ValueError(f"control period {period_s} s cannot be written to 0x60C2 as value · 10^index")
