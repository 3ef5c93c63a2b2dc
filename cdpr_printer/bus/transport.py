"""How the master's frames reach the drives, and their answers the master: one interface, two ways.

    Transport (Protocol)
        .open(channel: BusChannel) -> can.BusABC   the master's python-can bus of one channel
        .attach(channels: [Channel]) -> None       start delivering received frames to Channel.handle
        .exchange() -> None                        frames were just sent: let every answer that can come, come
        .detach() -> None                          stop delivering (before the buses shut down)
    PumpedTransport(peer: InProcessPeer)   drives in this process, no threads, frames on `bus.local.LocalBus`
        (a python-can bus that does not copy them; a python-can `virtual` bus on the channel id sees them too):
        after every send the peer
        handles its frames (`peer.process()`) and the master drains its receive queues, so every SDO is
        answered before canopen's SDO client waits and every cycle's TPDOs are in before the cycle returns;
        with a virtual clock the run is deterministic and as fast as the CPU allows
    CanTransport(bus_factory=None)         real drives, or drives in another process: the channel's python-can
        interface opened by name from the configuration (or bus_factory(channel) -> can.BusABC), and one
        python-can Notifier thread per channel feeding the same frame handler
    InProcessPeer (Protocol): .channel_id(name) -> virtual channel id; .process() -> None
    Channel(name, bus, network, axis_index): one CAN channel's bus, canopen Network, TPDO slots and cyclic frames
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import can
import canopen

from cdpr_printer.bus.frames import Frame
from cdpr_printer.bus.local import LocalBus
from cdpr_printer.bus.od import SYNC_COB_ID
from cdpr_printer.config.machine import BusChannel


class InProcessPeer(Protocol):
    """Whatever answers the master's frames in this process, on the master's own thread."""

    def channel_id(self, name: str) -> str: ...

    def process(self) -> None: ...


class _Network(canopen.Network):
    """A canopen Network that tells its transport after every send (SDO, NMT), so pumped peers answer at once."""

    after_send: Callable[[], None] | None = None

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        super().send_message(can_id, data, remote)
        if self.after_send is not None:
            self.after_send()


class Channel:
    """One CAN channel: its python-can Bus, canopen Network, nodes' TPDO slots and pre-built cyclic frames."""

    def __init__(self, name: str, bus: can.BusABC, axis_index: list[int]):
        self.name = name
        self.bus = bus
        self.network = _Network(bus)
        self.axis_index = axis_index
        self.tpdo_slots: dict[int, tuple] = {}  # COB-ID -> (axis index, struct, target lists, counts list)
        self.rpdos: list[tuple] = []  # (axis index, message, struct, keys)
        self.sync = Frame(arbitration_id=SYNC_COB_ID, data=b"", is_extended_id=False)

    def handle(self, msg: can.Message) -> None:
        """A received frame: a TPDO goes straight into its arrays, the rest to canopen (SDO, EMCY, heartbeat)."""
        slot = self.tpdo_slots.get(msg.arbitration_id)
        if slot is not None:
            i, st, arrays, count = slot
            if len(arrays) == 3:  # TPDO1: statusword, position, torque
                a, b, c = arrays
                a[i], b[i], c[i] = st.unpack_from(msg.data)
            else:
                for arr, v in zip(arrays, st.unpack_from(msg.data), strict=True):
                    arr[i] = v
            count[i] += 1
        elif not (msg.is_error_frame or msg.is_remote_frame):
            self.network.notify(msg.arbitration_id, msg.data, msg.timestamp)

    def poll(self) -> None:
        """Handle every frame waiting in the receive queue, without waiting."""
        recv, handle = self.bus.recv, self.handle
        while True:
            msg = recv(0)
            if msg is None:
                return
            handle(msg)


class Transport(Protocol):
    def open(self, channel: BusChannel) -> can.BusABC: ...

    def attach(self, channels: list[Channel]) -> None: ...

    def exchange(self) -> None: ...

    def detach(self) -> None: ...


class PumpedTransport:
    """Frames to and from an in-process peer on the caller's thread; see the module docstring."""

    def __init__(self, peer: InProcessPeer):
        self.peer = peer
        self._channels: list[Channel] = []
        self._pumping = False

    def open(self, channel: BusChannel) -> can.BusABC:
        # the peer handles every frame before the master sends it again: no copy needed (bus/local.py)
        return LocalBus(channel=self.peer.channel_id(channel.name), receive_own_messages=False)

    def attach(self, channels: list[Channel]) -> None:
        self._channels = list(channels)
        for ch in self._channels:
            ch.network.after_send = self.exchange

    def exchange(self) -> None:
        if self._pumping:  # the peer's answer handled here may itself send (canopen callbacks)
            return
        self._pumping = True
        try:
            self.peer.process()
            for ch in self._channels:
                ch.poll()
        finally:
            self._pumping = False

    def detach(self) -> None:
        for ch in self._channels:
            ch.network.after_send = None
        self._channels = []


class _Listener(can.Listener):
    def __init__(self, handler: Callable[[can.Message], None]):
        self.handler = handler

    def on_message_received(self, msg: can.Message) -> None:
        self.handler(msg)


class CanTransport:
    """python-can buses with a Notifier thread per channel; see the module docstring."""

    def __init__(self, bus_factory: Callable[[BusChannel], can.BusABC] | None = None):
        self.bus_factory = bus_factory
        self._notifiers: list[tuple[can.Notifier, Channel]] = []

    def open(self, channel: BusChannel) -> can.BusABC:
        if self.bus_factory is not None:
            return self.bus_factory(channel)
        kwargs = {"bitrate": channel.bitrate}
        if channel.fd:
            kwargs.update(fd=True, data_bitrate=channel.data_bitrate)
        return can.Bus(interface=channel.interface, channel=channel.channel, **kwargs)

    def attach(self, channels: list[Channel]) -> None:
        for ch in channels:
            notifier = can.Notifier(ch.bus, [_Listener(ch.handle)], 0.1)
            ch.network.notifier = notifier
            self._notifiers.append((notifier, ch))

    def exchange(self) -> None:
        """Nothing to do: the Notifier threads hand every frame over as it arrives."""

    def detach(self) -> None:
        for notifier, ch in self._notifiers:
            notifier.stop(1.0)
            ch.network.notifier = None
        self._notifiers = []
