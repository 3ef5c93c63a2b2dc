"""`LocalBus`: a python-can bus between objects of one process that hands frames over without copying them.

python-can's `virtual` interface deep-copies every frame for every receiver (and takes a lock per queue);
for the simulated drives and the master, which share one thread and handle each frame before its sender
touches it again (`PumpedTransport`: the peer is pumped right after every send), that copy is pure cost.

    LocalBus(channel, receive_own_messages=False)   a can.BusABC on the channel id `channel`
        .send(msg)          every other LocalBus of the channel gets `msg` itself; a python-can `virtual`
                            bus opened on the same channel id (a sniffer, a test's injector) gets a copy,
                            as python-can would give it
        .recv(timeout=None) the next frame or None (timeout 0: never waits)

The contract that makes the missing copy safe: a receiver handles (or copies) a frame before the sender
sends the same object again; the master's RPDOs and the drives' TPDOs are re-packed in place each cycle.
Frames from a `virtual` bus of python-can on the same channel id arrive here as that bus's own copies.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from copy import deepcopy

import can
from can.interfaces import virtual as _virtual

_LOCK = threading.RLock()


class _Inbox(deque):
    """A LocalBus's receive queue, also a member of python-can's virtual channel list (so that its buses,
    which call `put`, deliver into it)."""

    def __init__(self):
        super().__init__()
        self.waiters = 0
        self.cond = threading.Condition(threading.Lock())

    def put(self, msg, block=True, timeout=None) -> None:  # python-can's VirtualBus.send calls this
        self.append(msg)
        if self.waiters:
            with self.cond:
                self.cond.notify_all()


class LocalBus(can.BusABC):
    """A bus of the channel id `channel` in this process; see the module docstring."""

    def __init__(self, channel="local-0", receive_own_messages: bool = False, **kwargs):
        super().__init__(channel=channel, **kwargs)
        self.channel_id = channel
        self.channel_info = f"local bus channel {channel}"
        self.receive_own_messages = receive_own_messages
        self._inbox = _Inbox()
        with _LOCK, _virtual.channels_lock:
            self._members = _virtual.channels.setdefault(channel, [])  # shared with python-can's virtual buses
            self._members.append(self._inbox)
        self._open = True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("Cannot operate on a closed bus")
        msg.timestamp = time.time()
        own = self._inbox
        for q in self._members:
            if q is own and not self.receive_own_messages:
                continue
            if type(q) is _Inbox:
                q.append(msg)
                if q.waiters:
                    with q.cond:
                        q.cond.notify_all()
            else:  # a python-can virtual bus: its own copy, as its peers would give
                copy = deepcopy(msg)
                copy.channel = self.channel_id
                copy.is_rx = True
                q.put(copy, block=True, timeout=timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        inbox = self._inbox
        if inbox:
            return inbox.popleft()
        if timeout == 0 or not self._open:
            return None
        deadline = None if timeout is None else time.monotonic() + timeout
        with inbox.cond:
            inbox.waiters += 1
            try:
                while not inbox:
                    left = None if deadline is None else deadline - time.monotonic()
                    if left is not None and left <= 0:
                        return None
                    inbox.cond.wait(left)
            finally:
                inbox.waiters -= 1
        return inbox.popleft()

    def _recv_internal(self, timeout):  # for BusABC's iterator; recv above is the fast path
        return self.recv(timeout), False

    def shutdown(self) -> None:
        if not self._open:
            return
        self._open = False
        with _LOCK, _virtual.channels_lock:
            for k, q in enumerate(self._members):
                if q is self._inbox:  # by identity: deques compare by their contents
                    del self._members[k]
                    break
            if not self._members and _virtual.channels.get(self.channel_id) is self._members:
                del _virtual.channels[self.channel_id]
        super().shutdown()
