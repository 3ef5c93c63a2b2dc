"""Bus budget: worst-case bits per control cycle on each CAN channel, the load, and the refusal.

Classic CAN (11-bit identifiers), after Davis et al. (2007): a frame of n data bytes is at most
8n + 47 + floor((34 + 8n - 1) / 4) bits including the 3-bit interframe space, i.e. 55 + 10n for n <= 8.
CAN FD with bit-rate switch: the arbitration phase and the ACK/EOF/IFS tail (12 bits) run at the nominal
rate, the rest at the data rate; dynamic stuffing covers SOF..data, the CRC field has fixed stuff bits.
Besides the cyclic frames, each channel carries one heartbeat (1 byte) per drive and one from the master
every heartbeat period: a steady share of the channel's time, added to the load.

    classic_frame_bits(n_bytes) -> int
    fd_frame_bits(n_bytes) -> (nominal_bits, data_bits)
    frame_time_s(n_bytes, channel: BusChannel) -> float
    channel_loads(bus: Bus, frames_per_node: [(label, n_bytes)]) -> [ChannelLoad]
    check_budget(loads, ceiling) -> None, raises ConfigError naming load, fastest period and the options
    rpdo_layouts(bus) -> {RPDO number: ((index, subindex), ...)}   for this bus's feed-forward choice
    cyclic_frames(bus) -> [(label, n_bytes)]   every cyclic frame one node exchanges per period
    bus_loads(bus) -> [ChannelLoad]            channel_loads of those frames
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cdpr_printer.bus.od import (
    FEEDFORWARD_CHOICES,
    OBJECT_BITS,
    RPDO1_OBJECTS,
    RPDO2_FEEDFORWARD_OBJECTS,
    TPDO1_OBJECTS,
)
from cdpr_printer.config.machine import Bus, BusChannel
from cdpr_printer.errors import ConfigError

FD_PAYLOAD_SIZES = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def classic_frame_bits(n_bytes: int) -> int:
    """Worst-case bits of a classic base-format data frame with n_bytes (0..8), IFS included."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"a classic CAN frame carries 0..8 bytes, not {n_bytes}")
    stuffable = 34 + 8 * n_bytes
    return 8 * n_bytes + 47 + (stuffable - 1) // 4


def fd_payload(n_bytes: int) -> int:
    """The CAN FD data length that carries n_bytes (padded up to a valid DLC size)."""
    for size in FD_PAYLOAD_SIZES:
        if size >= n_bytes:
            return size
    raise ValueError(f"a CAN FD frame carries at most 64 bytes, not {n_bytes}")


def fd_frame_bits(n_bytes: int) -> tuple[int, int]:
    """Worst-case (nominal-rate bits, data-rate bits) of a CAN FD base frame with bit-rate switch."""
    n = fd_payload(n_bytes)
    arbitration = 17  # SOF, 11-bit id, RRS, IDE, FDF, res, BRS
    data_dynamic = 1 + 4 + 8 * n  # ESI, DLC, data
    stuff_total = (arbitration + data_dynamic - 1) // 4
    stuff_arbitration = (arbitration - 1) // 4
    crc = 17 if n <= 16 else 21
    crc_field = 4 + crc  # stuff count (3 + parity) and CRC
    fixed_stuff = math.ceil(crc_field / 4)
    crc_delimiter = 1
    data_bits = data_dynamic + (stuff_total - stuff_arbitration) + crc_field + fixed_stuff + crc_delimiter
    nominal_bits = arbitration + stuff_arbitration + 12  # ACK slot, ACK delimiter, EOF 7, IFS 3
    return nominal_bits, data_bits


def frame_time_s(n_bytes: int, channel: BusChannel) -> float:
    """Worst-case time one frame occupies `channel`."""
    if channel.fd:
        nominal, data = fd_frame_bits(n_bytes)
        return nominal / channel.bitrate + data / channel.data_bitrate
    return classic_frame_bits(n_bytes) / channel.bitrate


@dataclass(frozen=True)
class ChannelLoad:
    """Per-cycle traffic of one channel. bits_per_cycle counts nominal-rate-equivalent bits."""

    channel: str
    nodes: tuple[int, ...]
    frames: tuple[tuple[str, int], ...]  # (label, data bytes) of every frame in one cycle
    time_per_cycle_s: float
    bits_per_cycle: int  # classic: exact bits; FD: nominal + data bits (mixed rates, for reading only)
    period_s: float
    load: float  # fraction of the channel's time
    fastest_period_s: float  # at the configured ceiling
    sync_time_s: float  # the SYNC's share of time_per_cycle_s
    heartbeat_load: float = 0.0  # fraction of the channel's time taken by the heartbeats (drives + master)

    def as_dict(self) -> dict:
        return {
            "channel": self.channel,
            "nodes": list(self.nodes),
            "frames_per_cycle": len(self.frames),
            "bits_per_cycle": self.bits_per_cycle,
            "time_per_cycle_us": round(self.time_per_cycle_s * 1e6, 3),
            "period_ms": self.period_s * 1e3,
            "load_percent": round(self.load * 100.0, 2),
            "heartbeat_load_percent": round(self.heartbeat_load * 100.0, 3),
            "fastest_period_ms": (round(self.fastest_period_s * 1e3, 4) if math.isfinite(self.fastest_period_s)
                                  else None),
            "max_rate_hz_at_100_percent": round(1.0 / self.time_per_cycle_s, 1),
        }


def channel_loads(bus: Bus, frames_per_node: list[tuple[str, int]]) -> list[ChannelLoad]:
    """Load of every channel of `bus`: each node's cyclic frames plus one SYNC (0 bytes) per channel every
    period, and the heartbeats of its nodes and of the master every heartbeat period."""
    loads = []
    for ch in bus.channels:
        nodes = tuple(a.node_id for a in bus.axes if a.channel == ch.name)
        frames = [(f"node {node} {label}", n) for node in nodes for label, n in frames_per_node]
        frames.append(("SYNC", 0))
        t = sum(frame_time_s(n, ch) for _, n in frames)
        if ch.fd:
            bits = sum(sum(fd_frame_bits(n)) for _, n in frames)
        else:
            bits = sum(classic_frame_bits(n) for _, n in frames)
        heartbeat_load = (len(nodes) + 1) * frame_time_s(1, ch) / bus.heartbeat_period_s
        room = bus.load_ceiling - heartbeat_load
        loads.append(ChannelLoad(
            channel=ch.name, nodes=nodes, frames=tuple(frames), time_per_cycle_s=t, bits_per_cycle=bits,
            period_s=bus.period_s, load=t / bus.period_s + heartbeat_load,
            fastest_period_s=t / room if room > 0 else math.inf, sync_time_s=frame_time_s(0, ch),
            heartbeat_load=heartbeat_load,
        ))
    return loads


def check_budget(loads: list[ChannelLoad], ceiling: float) -> None:
    """Refuse (ConfigError) when any channel is above `ceiling`; the message says what would fit."""
    over = [ld for ld in loads if ld.load > ceiling]
    if not over:
        return
    lines = []
    for ld in over:
        per_node = (ld.time_per_cycle_s - ld.sync_time_s) / max(len(ld.nodes), 1)
        per_node_heartbeat = ld.heartbeat_load / (len(ld.nodes) + 1)
        room = (ceiling - per_node_heartbeat) * ld.period_s - ld.sync_time_s  # the master's heartbeat stays
        per_node_total = per_node + per_node_heartbeat * ld.period_s
        fit = max(int(room / per_node_total), 0) if per_node_total > 0 else 0
        fastest = (f"the fastest feasible period is {ld.fastest_period_s * 1e3:.3f} ms"
                   if math.isfinite(ld.fastest_period_s) else
                   f"no period is feasible: the heartbeats alone take {ld.heartbeat_load * 100:.1f} % "
                   f"(a longer bus.heartbeat_period)")
        lines.append(
            f"bus channel {ld.channel!r}: {ld.load * 100:.1f} % load at period {ld.period_s * 1e3:g} ms "
            f"({len(ld.frames)} frames, {ld.bits_per_cycle} bits per cycle worst case, heartbeats "
            f"{ld.heartbeat_load * 100:.2f} %) is above the {ceiling * 100:.0f} % ceiling; {fastest}. "
            f"Options: a longer bus.period_s; fewer feedback PDOs per cycle (e.g. velocity_feedforward: "
            f"interpolator instead of pdo); another channel (this one fits {fit} of its {len(ld.nodes)} "
            f"nodes at this period); CAN FD with a data bitrate"
        )
    raise ConfigError("; ".join(lines))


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
    frames = [(f"RPDO{k}", sum(OBJECT_BITS[i] for i, _ in objs) // 8)
              for k, objs in rpdo_layouts(bus_cfg).items()]
    frames.append(("TPDO1", sum(OBJECT_BITS[i] for i, _ in TPDO1_OBJECTS) // 8))
    return frames


def bus_loads(bus_cfg: Bus) -> list[ChannelLoad]:
    """The worst-case load of every channel of `bus_cfg`."""
    return channel_loads(bus_cfg, cyclic_frames(bus_cfg))
