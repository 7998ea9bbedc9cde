"""gatewayd.canio: python-can's udp_multicast wire format read and written in batches.

Checked against python-can itself (its pack_message / unpack_message and a real
UdpMulticastBus on loopback), with garbage datagrams and a second group on the same port.
"""
from __future__ import annotations

import os
import socket
import time

import can
import msgpack
import pytest
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from conftest import wait_until
from gatewayd.canbus import BusRunner, open_bus
from gatewayd.canio import Frame, UdpMulticastIO, frame_io, pack_datagram, unpack_datagram


def _bus(group: str, port: int) -> can.BusABC:
    return open_bus("udp_multicast", group, options={"port": port})


def test_datagram_round_trips_through_python_can():
    msg = can.Message(timestamp=12.5, arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False)
    f = unpack_datagram(pack_message(msg), 99.0)
    assert (f.arbitration_id, bytes(f.data), f.timestamp, f.is_extended_id, f.is_remote_frame,
            f.is_error_frame, f.dlc) == (0x181, bytes(range(8)), 99.0, False, False, False, 8)
    back = unpack_message(pack_datagram(msgpack.Packer(use_bin_type=True), 0x701, b"\x05"), check=True)
    assert (back.arbitration_id, bytes(back.data), back.is_extended_id, back.dlc) == (0x701, b"\x05", False, 1)
    assert f.to_message().equals(can.Message(timestamp=99.0, arbitration_id=0x181, data=bytes(range(8)),
                                             is_extended_id=False))


@pytest.mark.parametrize("raw", [b"", os.urandom(24), b"\x93\x01\x02\x03", msgpack.packb({"x": 1}),
                                 msgpack.packb({"arbitration_id": 0x800, "is_extended_id": False, "data": b""}),
                                 msgpack.packb({"arbitration_id": 1, "data": b"\0" * 9}),
                                 msgpack.packb({"arbitration_id": "1", "data": b""}),
                                 msgpack.packb({"arbitration_id": 1, "data": "text"})])
def test_a_datagram_that_is_no_frame_is_none(raw):
    assert unpack_datagram(raw, 0.0) is None


def test_read_drains_a_burst_with_kernel_timestamps(mcast):
    group, port = mcast
    rx, tx = _bus(group, port), _bus(group, port)
    io = frame_io(rx)
    assert isinstance(io, UdpMulticastIO)
    try:
        t0 = time.time()
        for k in range(20):
            tx.send(can.Message(arbitration_id=0x180 + k, data=[k] * 4, is_extended_id=False))
        # the 20 datagrams are queued before the first read on an idle machine; on a loaded one
        # the kernel may hand them over in parts, so read until all are in (5 s) and require
        # that fewer reads than frames returned any: each read drains what has arrived
        time.sleep(0.05)
        got: list[Frame] = []
        batches, deadline = 0, time.monotonic() + 5.0
        while len(got) < 20 and time.monotonic() < deadline:
            batch = io.read(0.5)
            got += batch
            batches += bool(batch)
        assert batches < 20
        assert [f.arbitration_id for f in got] == [0x180 + k for k in range(20)]
        assert [bytes(f.data) for f in got] == [bytes([k] * 4) for k in range(20)]
        ts = [f.timestamp for f in got]
        assert ts == sorted(ts) and t0 - 0.01 <= ts[0] <= ts[-1] <= time.time()
        assert io.read(0.01) == []
        io.send(0x080, b"")                          # and python-can hears what we send
        m = tx.recv(1.0)
        while m is not None and m.arbitration_id != 0x080:
            m = tx.recv(1.0)
        assert m is not None and m.dlc == 0 and not m.is_extended_id
    finally:
        io.close()
        rx.shutdown()
        tx.shutdown()


def test_garbage_datagrams_are_counted_and_the_bus_stays_up(mcast):
    """100 non-CAN datagrams to the group: counted as malformed, no reconnect, frames still flow."""
    group, port = mcast
    runner = BusRunner("can0", lambda: _bus(group, port))
    got: list[Frame] = []
    runner.register(0x181, got.append)
    runner.open()
    runner.start()
    tx = _bus(group, port)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    try:
        for _ in range(100):
            raw.sendto(os.urandom(24), (group, port))
        tx.send(can.Message(arbitration_id=0x181, data=b"\1\2", is_extended_id=False))
        wait_until(lambda: got and runner.health()["malformed"] >= 100, "garbage counted, frame received", 5.0)
        h = runner.health()
        assert h["malformed"] == 100 and h["reconnects"] == 0 and h["bus_errors"] == 0 and h["state"] == "up"
        assert bytes(got[0].data) == b"\1\2"
    finally:
        raw.close()
        tx.shutdown()
        runner.stop()


def test_two_groups_on_one_port_do_not_mix(mcast):
    group, port = mcast
    other = group.rsplit(".", 1)[0] + f".{(int(group.rsplit('.', 1)[1]) % 254) + 1}"
    a, b, tx = _bus(group, port), _bus(other, port), _bus(other, port)
    io_a = frame_io(a)
    try:
        tx.send(can.Message(arbitration_id=0x181, data=b"\1", is_extended_id=False))
        assert b.recv(1.0) is not None              # the other group's own member hears it
        assert io_a.read(0.2) == []                 # a member of our group does not
    finally:
        io_a.close()
        for x in (a, b, tx):
            x.shutdown()


def test_one_receive_loop_serves_several_buses_and_reopens_a_failed_one(mcast):
    """ReceiveLoop: two udp_multicast buses in one thread; frames of both are dispatched, in
    that thread; a bus whose socket fails is closed, reopened with backoff and received again."""
    import threading

    from gatewayd.canbus import ReceiveLoop
    group, port = mcast
    other = group.rsplit(".", 1)[0] + f".{(int(group.rsplit('.', 1)[1]) % 254) + 1}"
    runners = [BusRunner("can0", lambda: _bus(group, port), own_loop=False),
               BusRunner("can1", lambda: _bus(other, port), own_loop=False)]
    got: list[tuple[str, int, str]] = []
    for r in runners:
        r.register(0x181, lambda f, n=r.name: got.append((n, f.data[0], threading.current_thread().name)))
        r.open()
    loop = ReceiveLoop(runners)
    loop.start()
    tx = [_bus(group, port), _bus(other, port)]
    try:
        for k in range(5):
            for b in tx:
                b.send(can.Message(arbitration_id=0x181, data=[k], is_extended_id=False))
        wait_until(lambda: len(got) == 10, "10 frames from two buses", 5.0)
        assert sorted((n, k) for n, k, _ in got) == sorted((n, k) for n in ("can0", "can1") for k in range(5))
        assert {t for _, _, t in got} == {"gatewayd-rx"}
        # break can1's receive socket under the loop: a bus failure, then a reopen
        os.close(runners[1].io.fileno())
        wait_until(lambda: runners[1].reconnects >= 1 and runners[1].state == "up", "can1 reopened", 5.0)
        assert runners[1].bus_errors >= 1 and runners[0].reconnects == 0
        got.clear()
        tx[1].send(can.Message(arbitration_id=0x181, data=[9], is_extended_id=False))
        tx[0].send(can.Message(arbitration_id=0x181, data=[8], is_extended_id=False))
        wait_until(lambda: len(got) == 2, "both buses received after the reopen", 5.0)
        assert sorted((n, k) for n, k, _ in got) == [("can0", 8), ("can1", 9)]
    finally:
        loop.stop()
        for r in runners:
            r.stop()
        for b in tx:
            b.shutdown()


def test_frames_of_several_buses_are_dispatched_in_receive_time_order():
    """Batches drained bus by bus are handed on merged by timestamp (equal stamps included)."""
    from gatewayd.canbus import ReceiveLoop
    a, b = BusRunner("can0", lambda: None, own_loop=False), BusRunner("can1", lambda: None, own_loop=False)
    seen: list[tuple[str, int]] = []
    for r in (a, b):
        for i in (0x80, 0x181, 0x182):
            r.register(i, lambda f, n=r.name: seen.append((n, f.arbitration_id)))
    fa = [Frame(0x80, b"", 1.0), Frame(0x181, b"", 1.0), Frame(0x80, b"", 2.0), Frame(0x181, b"", 2.0)]
    fb = [Frame(0x182, b"", 1.5), Frame(0x182, b"", 2.5)]
    ReceiveLoop._dispatch_in_time_order([(a, fa), (b, fb)])
    assert seen == [("can0", 0x80), ("can0", 0x181), ("can1", 0x182), ("can0", 0x80), ("can0", 0x181),
                    ("can1", 0x182)]
    assert a.frames == 4 and b.frames == 2


def test_accept_only_on_a_python_can_bus_sets_its_filters():
    """FrameIO.accept_only is the bus's own set_filters (kernel filters on SocketCAN; python-can
    filters here, on a virtual bus): frames of other ids never reach read()."""
    rx = can.Bus(interface="virtual", channel="accept-only", receive_own_messages=False)
    tx = can.Bus(interface="virtual", channel="accept-only")
    io = frame_io(rx)
    assert not isinstance(io, UdpMulticastIO)
    try:
        io.accept_only([0x000, 0x601])
        for i in (0x181, 0x601, 0x701, 0x000):
            tx.send(can.Message(arbitration_id=i, data=b"\x01\x00", is_extended_id=False))
        got = []
        wait_until(lambda: got.extend(io.read(0.05)) or len(got) >= 2, "the two accepted frames", 2.0)
        time.sleep(0.05)
        got += io.read(0.01)
        assert [f.arbitration_id for f in got] == [0x601, 0x000]
        io.accept_only(None)                                  # every id again
        tx.send(can.Message(arbitration_id=0x181, data=b"", is_extended_id=False))
        assert [f.arbitration_id for f in io.read(1.0)] == [0x181]
    finally:
        rx.shutdown()
        tx.shutdown()
