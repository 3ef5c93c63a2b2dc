"""Fault injection for the simulated drives: `KIND:NODE@SECONDS`, as on the command line (`--sim-fault`).

KIND is one of
    fault       the drive enters FAULT (via FAULT REACTION ACTIVE) and sends EMCY 0x2310 (continuous
                over-current) at the first SYNC at or after SECONDS
    heartbeat   the drive stops producing heartbeats from SECONDS on (everything else goes on)
    late-tpdo   from SECONDS on, each TPDO leaves one SYNC late (the master sees a cycle without it)
    sdo-abort   from SECONDS on, every SDO write to the node aborts with 0x08000020 (data cannot be
                transferred or stored); use @0 to fail the start-up configuration
NODE is the CANopen node id, SECONDS the clock time (virtual or real) counted from the clock's origin.

    parse_sim_fault(text) -> SimFault          raises ConfigError naming the bad part
    FaultInjector(faults).active(kind, node, now_s) -> bool
    FaultInjector.take_due(kind, now_s) -> [SimFault]   one-shot faults that fall due (each once)
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from cdpr_printer.errors import ConfigError

KINDS = ("fault", "heartbeat", "late-tpdo", "sdo-abort")
FAULT_EMCY_CODE = 0x2310  # CiA 301/402: continuous over-current
SDO_ABORT_CODE = 0x08000020  # data cannot be transferred or stored to the application

_SPEC = re.compile(r"^\s*([a-z-]+)\s*:\s*(\d+)\s*@\s*([0-9]*\.?[0-9]+(?:[eE][-+]?\d+)?)\s*$")


@dataclass(frozen=True)
class SimFault:
    kind: str
    node: int
    time_s: float

    def __str__(self) -> str:
        return f"{self.kind}:{self.node}@{self.time_s:g}"


def parse_sim_fault(text: str) -> SimFault:
    """Parse `KIND:NODE@SECONDS` (e.g. `fault:3@2.5`)."""
    m = _SPEC.match(text)
    if not m:
        raise ConfigError(f"--sim-fault {text!r}: expected KIND:NODE@SECONDS, e.g. fault:3@2.5, "
                          f"with KIND one of {', '.join(KINDS)}")
    kind, node, t = m.group(1), int(m.group(2)), float(m.group(3))
    if kind not in KINDS:
        raise ConfigError(f"--sim-fault {text!r}: unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
    if not 1 <= node <= 127:
        raise ConfigError(f"--sim-fault {text!r}: node id {node} is outside 1..127")
    return SimFault(kind, node, t)


class FaultInjector:
    """The faults scheduled for one set of simulated drives; queried by the drives as time goes on."""

    def __init__(self, faults=()):
        self.faults: list[SimFault] = [parse_sim_fault(f) if isinstance(f, str) else f for f in faults]
        self._fired: set[SimFault] = set()

    def add(self, fault: SimFault | str) -> None:
        self.faults.append(parse_sim_fault(fault) if isinstance(fault, str) else fault)

    def check_nodes(self, node_ids) -> None:
        """Raise ConfigError for a fault aimed at a node that is not on the bus."""
        known = set(node_ids)
        for f in self.faults:
            if f.node not in known:
                raise ConfigError(f"--sim-fault {f}: node {f.node} is not on the bus (nodes {sorted(known)})")

    def active(self, kind: str, node: int, now_s: float) -> bool:
        """A lasting fault of `kind` at `node` has started by now_s."""
        for f in self.faults:
            if f.kind == kind and f.node == node and now_s >= f.time_s:
                return True
        return False

    def take_due(self, kind: str, now_s: float) -> list[SimFault]:
        """One-shot faults of `kind` due by now_s that have not fired yet; marks them fired."""
        due = [f for f in self.faults if f.kind == kind and now_s >= f.time_s and f not in self._fired]
        self._fired.update(due)
        return due

    def __bool__(self) -> bool:
        return bool(self.faults)
