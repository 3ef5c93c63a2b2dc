"""bus/local.py: frames between LocalBuses are handed on as they are; python-can virtual buses on the same
channel id still send and receive, with copies of their own."""

import threading

import can

from cdpr_printer.bus.local import LocalBus


def test_local_buses_share_frames_and_virtual_buses_get_copies():
    a, b = LocalBus("t-share"), LocalBus("t-share")
    sniffer = can.Bus(interface="virtual", channel="t-share")
    try:
        msg = can.Message(arbitration_id=0x181, data=bytearray([1, 2, 3]), is_extended_id=False)
        a.send(msg)
        got = b.recv(0)
        assert got is msg  # no copy between our own buses
        assert a.recv(0) is None  # not its own frame
        seen = sniffer.recv(1.0)
        assert seen is not msg and seen.arbitration_id == 0x181 and bytes(seen.data) == b"\x01\x02\x03"
        msg.data[0] = 9  # the sender re-packs its frame: the sniffer's copy keeps what was sent
        assert seen.data[0] == 1
        sniffer.send(can.Message(arbitration_id=0x201, data=b"\x05", is_extended_id=False))
        for bus in (a, b):  # a python-can virtual bus delivers into both LocalBuses
            m = bus.recv(0)
            assert m is not None and m.arbitration_id == 0x201 and bytes(m.data) == b"\x05"
    finally:
        for bus in (a, b, sniffer):
            bus.shutdown()


def test_recv_waits_for_a_frame_from_another_thread_and_closed_buses_leave_the_channel():
    a, b = LocalBus("t-wait"), LocalBus("t-wait")
    started = threading.Event()
    out = {}

    def receive():
        started.set()
        out["msg"] = b.recv(30.0)

    t = threading.Thread(target=receive)
    t.start()
    started.wait()
    a.send(can.Message(arbitration_id=0x77, data=b"", is_extended_id=False))
    t.join(30.0)
    assert out["msg"] is not None and out["msg"].arbitration_id == 0x77
    b.shutdown()
    a.send(can.Message(arbitration_id=0x78, data=b"", is_extended_id=False))  # nobody else on the channel now
    assert b.recv(0) is None
    a.shutdown()
    c = LocalBus("t-wait")
    try:
        assert c.recv(0) is None  # nothing left over from the closed buses
    finally:
        c.shutdown()
