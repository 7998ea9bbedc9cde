"""The compiled udp_multicast drain (gatewayd/_canio.c) against its Python reference.

Two receivers on one multicast group hear the same datagrams: one drains with the C function,
the other with ``UdpMulticastIO.read_ready_reference`` (recvmsg + ``unpack_datagram`` per
datagram). Every datagram — python-can's own, hand-made maps of every msgpack shape, truncated
and mutated ones — must give the same frames (all attributes, the kernel receive times) and
the same malformed count on both.

Set GATEWAYD_REQUIRE_KERNELS=1 (CI) to make a missing extension a failure instead of a skip.
"""
from __future__ import annotations

import os
import random
import socket
import struct
import time

import can
import msgpack
import pytest
from can.interfaces.udp_multicast.utils import pack_message

from gatewayd import canio
from gatewayd.canbus import open_bus
from gatewayd.canio import UdpMulticastIO, frame_io, pack_datagram

ATTRS = ("arbitration_id", "data", "is_extended_id", "is_remote_frame", "is_error_frame", "dlc",
         "is_fd", "channel")


def test_the_compiled_drain_is_built_when_required():
    if os.environ.get("GATEWAYD_REQUIRE_KERNELS", "").strip() not in ("", "0"):
        assert canio._canio is not None, "GATEWAYD_REQUIRE_KERNELS=1 but gatewayd._canio is missing"
    elif canio._canio is None:
        pytest.skip("gatewayd._canio not built (no C compiler at install)")


needs_kernel = pytest.mark.skipif(canio._canio is None, reason="gatewayd._canio not built")


def _bus(group: str, port: int) -> can.BusABC:
    return open_bus("udp_multicast", group, options={"port": port})


def _mp(*parts: bytes) -> bytes:
    return b"".join(parts)


def _s(k: str) -> bytes:                       # fixstr
    b = k.encode()
    return bytes([0xA0 | len(b)]) + b


def _bin(b: bytes) -> bytes:
    return b"\xc4" + bytes([len(b)]) + b


def _corpus(rng: random.Random) -> list[bytes]:
    pk = msgpack.Packer(use_bin_type=True)
    good = [
        pack_message(can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False)),
        pack_message(can.Message(arbitration_id=0x1ABCDEF, data=b"\x01\x02", is_extended_id=True)),
        pack_message(can.Message(arbitration_id=0x601, is_remote_frame=True, dlc=8, is_extended_id=False)),
        pack_message(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False)),
        pack_message(can.Message(is_error_frame=True, arbitration_id=0x20000004, data=bytes(8))),
        pack_message(can.Message(arbitration_id=0x123, data=bytes(12), is_fd=True, is_extended_id=False)),
        pack_message(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False, channel="can1")),
        pack_message(can.Message(arbitration_id=0x123, data=bytes(3), is_extended_id=False, channel=2)),
        pack_datagram(pk, 0x701, b"\x05"),
        pack_datagram(pk, 0x281, b"\x37\x02\x0a", timestamp=1e9),
    ]
    hand = [
        msgpack.packb({"arbitration_id": 0x181, "data": b"ab"}),                  # ext defaults True
        msgpack.packb({"arbitration_id": 0x800, "is_extended_id": False, "data": b""}),
        msgpack.packb({"arbitration_id": 0x1FFFFFFF, "data": b""}),
        msgpack.packb({"arbitration_id": 0x20000000, "data": b""}),
        msgpack.packb({"arbitration_id": -1, "data": b""}),
        msgpack.packb({"arbitration_id": 2**64 - 1, "data": b""}),
        msgpack.packb({"arbitration_id": 2**40, "data": b""}),
        msgpack.packb({"arbitration_id": True, "data": b""}),
        msgpack.packb({"arbitration_id": 1.0, "data": b""}),
        msgpack.packb({"arbitration_id": "1", "data": b""}),
        msgpack.packb({"arbitration_id": 1, "data": "text"}),
        msgpack.packb({"arbitration_id": 1, "data": None}),
        msgpack.packb({"arbitration_id": 1, "data": [1, 2]}),
        msgpack.packb({"arbitration_id": 1, "data": b"\0" * 9}),
        msgpack.packb({"arbitration_id": 1, "data": b"\0" * 9, "is_fd": True}),
        msgpack.packb({"arbitration_id": 1, "data": b"\0" * 65, "is_fd": True}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "dlc": None}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "dlc": 15}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "dlc": -3}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "dlc": "8"}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "dlc": 2.5}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "is_remote_frame": 2}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "is_remote_frame": "yes"}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "is_extended_id": None}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "is_error_frame": 0.0}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "timestamp": [1, 2], "channel": {"a": 1}}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "channel": "kanal-ü"}),
        msgpack.packb({"arbitration_id": 1, "data": b"", "zähler": 1}),
        msgpack.packb({"arbitration_id": 1, "data": b"", b"raw-key": 1}, use_bin_type=True),
        msgpack.packb({"arbitration_id": 1, "data": b"", 5: 1}),                 # int key
        msgpack.packb({"x": 1}),
        msgpack.packb([1, 2, 3]),
        msgpack.packb(7),
        b"", b"\x80", b"\xde\x00", b"\xdf\x00\x00\x00\x00",
        _mp(b"\x82", _s("arbitration_id"), b"\x05", _s("data"), _bin(b"xy"), b"\x00"),   # trailing
        _mp(b"\x83", _s("arbitration_id"), b"\x05", _s("data"), _bin(b"xy"),
            _s("arbitration_id"), b"\xcd\x01\x81"),                                        # last wins
        _mp(b"\xde\x00\x02", _s("arbitration_id"), b"\xce\x00\x00\x01\x81", _s("data"),
            b"\xc5\x00\x02ab"),                                                            # map16 / bin16
        _mp(b"\x82", _s("arbitration_id"), b"\xd0\xff", _s("data"), _bin(b"")),            # int8 −1
        _mp(b"\x82", _s("arbitration_id"), b"\xd1\x01\x81", _s("data"), _bin(b"")),        # int16
        _mp(b"\x82", _s("arbitration_id"), b"\xd3" + struct.pack(">q", 0x181), _s("data"), _bin(b"")),
        _mp(b"\x82", b"\xd9\x0earbitration_id", b"\x05", _s("data"), _bin(b"q")),          # str8 key
        _mp(b"\x82", _s("arbitration_id"), b"\x05", _s("data"), b"\xc6\x00\x00\x00\x01z"),  # bin32
        _mp(b"\x82", _s("arbitration_id"), b"\x05", _s("data"), b"\xc4\x09abc"),           # bin too short
        _mp(b"\x82", _s("arbitration_id"), b"\xcb" + struct.pack(">d", 3.0), _s("data"), _bin(b"")),
        _mp(b"\x83", _s("arbitration_id"), b"\x05", _s("data"), _bin(b""), _s("timestamp"),
            b"\xca" + struct.pack(">f", 1.5)),
        _mp(b"\x82", _s("arbitration_id"), b"\x05", _s("data"), b"\xd4\x01\x00"),          # fixext
        _mp(b"\x82", _s("arbitration_id"), b"\x05", _s("dat\xff"), _bin(b"")),             # bad UTF-8 key
        os.urandom(24), b"\x93\x01\x02\x03",
    ]
    mutated = []
    for _ in range(400):                       # byte flips, truncations and splices of good ones
        b = bytearray(rng.choice(good + hand[:3]))
        op = rng.random()
        if op < 0.5 and b:
            for _ in range(rng.randint(1, 3)):
                b[rng.randrange(len(b))] = rng.randrange(256)
        elif op < 0.8 and b:
            del b[rng.randrange(len(b)):]
        else:
            b += bytes(rng.randrange(256) for _ in range(rng.randint(1, 4)))
        mutated.append(bytes(b))
    return good + hand + mutated


def _sender() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
    return s


def _frames(fs):
    return [tuple(getattr(f, a) if a != "data" else bytes(f.data) for a in ATTRS) for f in fs]


def _drain(io: UdpMulticastIO, n_expected: int, timeout: float = 2.0) -> list:
    got, deadline = [], time.time() + timeout
    while time.time() < deadline:
        got += io.read(0.05)
        if len(got) + io.malformed + io.filtered >= n_expected:
            break
    return got


#: an emulator's accept set: a few standard ids (the rest of the corpus is dropped in the drain)
ACCEPT = set(range(0x000, 0x0A0)) | {0x601, 0x7FF}


@needs_kernel
@pytest.mark.parametrize("fd, accept", [(False, None), (True, None), (False, ACCEPT), (True, ACCEPT)])
def test_compiled_and_reference_drains_agree_on_every_datagram(mcast, fd, accept):
    group, port = mcast
    kw = {"port": port, "fd": fd}
    rx_c = open_bus("udp_multicast", group, options=kw)
    rx_py = open_bus("udp_multicast", group, options=kw)
    io_c, io_py = frame_io(rx_c), frame_io(rx_py)
    assert isinstance(io_c, UdpMulticastIO) and io_c.compiled
    io_py.compiled = False
    for io in (io_c, io_py):
        io.accept_only(accept)
    tx = _sender()
    corpus = _corpus(random.Random(1234))
    try:
        got_c, got_py = [], []
        for k in range(0, len(corpus), 50):      # in slices: the socket buffers never overflow
            chunk = corpus[k:k + 50]
            t0 = time.time()
            for raw in chunk:
                tx.sendto(raw, (group, port))
            mal_c, mal_py, fil_c, fil_py = io_c.malformed, io_py.malformed, io_c.filtered, io_py.filtered
            a, b = _drain(io_c, len(chunk)), _drain(io_py, len(chunk))
            time.sleep(0.02)
            a += io_c.read(0.0)
            b += io_py.read(0.0)
            assert _frames(a) == _frames(b), f"datagrams {k}…{k + len(chunk)}"
            assert io_c.malformed - mal_c == io_py.malformed - mal_py
            assert io_c.filtered - fil_c == io_py.filtered - fil_py
            assert len(a) + io_c.malformed - mal_c + io_c.filtered - fil_c == len(chunk)
            if accept is not None:
                assert all(f.is_extended_id or f.arbitration_id in accept for f in a)
            for fa, fb in zip(a, b):              # kernel receive times, one per datagram
                assert abs(fa.timestamp - fb.timestamp) < 0.05
                assert t0 - 0.01 <= fa.timestamp <= time.time()
            got_c += a
            got_py += b
        assert len(got_c) >= (40 if accept is None else 20) and io_c.malformed >= 40   # both kinds
        if accept is None:
            assert io_c.filtered == io_py.filtered == 0
        else:                                                 # kept and dropped standard ids
            assert io_c.filtered >= 20
        if not fd:
            assert not any(f.is_fd for f in got_c)
        elif accept is None:
            assert any(f.is_fd and len(f.data) == 12 for f in got_c)
    finally:
        tx.close()
        rx_c.shutdown()
        rx_py.shutdown()


@needs_kernel
def test_compiled_drain_hands_on_at_most_a_batch_and_keeps_the_rest(mcast, monkeypatch):
    group, port = mcast
    rx, tx = _bus(group, port), _bus(group, port)
    io = frame_io(rx)
    batch = 100                 # (MAX_BATCH + more would not fit the socket's receive buffer)
    monkeypatch.setattr(canio, "MAX_BATCH", batch)
    try:
        n = batch + 40
        sock = _sender()
        pk = msgpack.Packer(use_bin_type=True)
        for k in range(n):
            sock.sendto(pack_datagram(pk, 0x100 + k % 0x600, struct.pack("<I", k)), (group, port))
            if k % 64 == 63:
                time.sleep(0.005)
        sock.close()
        time.sleep(0.05)
        first = io.read_ready()
        assert len(first) == batch
        rest = io.read(0.5)
        seq = [struct.unpack("<I", f.data)[0] for f in first + rest]
        assert seq == list(range(n))
    finally:
        rx.shutdown()
        tx.shutdown()


@needs_kernel
def test_compiled_datagram_bytes_equal_the_reference():
    pk = msgpack.Packer(use_bin_type=True)
    rng = random.Random(7)
    ids = [0, 1, 0x7F, 0x80, 0xFF, 0x100, 0x7FF, 0xFFFF, 0x10000, 0x1FFFFFFF]
    for k in range(400):
        aid = ids[k] if k < len(ids) else rng.randrange(0x20000000)
        data = bytes(rng.randrange(256) for _ in range(rng.choice([0, 1, 3, 8, 8, 12, 64])))
        ext, rtr = bool(rng.getrandbits(1)), bool(rng.getrandbits(1))
        t = rng.uniform(0, 2e9)
        assert canio._canio.pack_udp(aid, data, ext, rtr, t) == pack_datagram(
            pk, aid, data, is_extended_id=ext, is_remote_frame=rtr, timestamp=t)
    with pytest.raises(ValueError):
        canio._canio.pack_udp(0x20000000, b"", True, False, 0.0)
    with pytest.raises(ValueError):
        canio._canio.pack_udp(1, bytes(65), True, False, 0.0)


@needs_kernel
@pytest.mark.parametrize("compiled", [True, False])
def test_a_sent_burst_reaches_python_can_in_order(mcast, compiled):
    group, port = mcast
    tx, rx = _bus(group, port), _bus(group, port)
    io = frame_io(tx)
    io.compiled = compiled
    frames = [canio.Frame(0x080, b""), canio.Frame(0x601, b"", is_remote_frame=True, dlc=0)]
    frames += [canio.Frame(0x181 + k, bytes([k] * (k % 9))) for k in range(70)]     # > one chunk
    frames += [can.Message(arbitration_id=0x1ABCDE, data=b"\x01", is_extended_id=True),
               canio.Frame(0x1FFFFFFF, b"\xff" * 8, is_extended_id=True)]
    try:
        t0 = time.time()
        assert io.send_frames(frames) == 0
        got = []
        while len(got) < len(frames):
            m = rx.recv(1.0)
            assert m is not None, f"{len(got)} of {len(frames)} received"
            got.append(m)
        assert [(m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_remote_frame) for m in got] == \
            [(f.arbitration_id, bytes(f.data), f.is_extended_id, f.is_remote_frame) for f in frames]
        assert all(t0 - 0.01 <= m.timestamp <= time.time() for m in got)
    finally:
        tx.shutdown()
        rx.shutdown()


@needs_kernel
def test_a_closed_socket_is_a_bus_error_and_a_burst_on_it_is_lost(mcast):
    group, port = mcast
    bus = _bus(group, port)
    io = frame_io(bus)
    try:
        io._sock.close()                          # the descriptor goes away under the reader
        with pytest.raises(can.CanOperationError) as e:
            io.read_ready()
        assert e.value.error_code is not None
        assert io.send_frames([canio.Frame(0x181, b"\1")] * 3) == 3 and io.send_errors == 3
    finally:
        bus.shutdown()


@needs_kernel
def test_two_threads_draining_two_buses_keep_their_own_frames(mcast):
    """Building a Frame runs Python code, so the interpreter may switch threads inside a drain:
    each reader has its own receive buffers (a shared one would hand one bus the other's data)."""
    import sys
    import threading
    group, port = mcast
    groups = [group, group.rsplit(".", 1)[0] + "." + str((int(group.rsplit(".", 1)[1]) % 250) + 1)]
    buses = [_bus(g, port) for g in groups]
    ios = [frame_io(b) for b in buses]
    n = 3000
    got: list[list[tuple[int, int]]] = [[], []]
    done = threading.Event()

    def reader(k):
        while not done.is_set() or ios[k].read(0.0):
            for f in ios[k].read(0.01):
                got[k].append((f.arbitration_id, struct.unpack("<I", f.data)[0]))

    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)                  # switch threads as often as the interpreter can
    threads = [threading.Thread(target=reader, args=(k,)) for k in (0, 1)]
    for th in threads:
        th.start()
    sock, pk = _sender(), msgpack.Packer(use_bin_type=True)
    try:
        for i in range(n):
            for k in (0, 1):
                sock.sendto(pack_datagram(pk, 0x100 + k, struct.pack("<I", i)), (groups[k], port))
            if i % 100 == 99:            # bursts: every drain unpacks many datagrams
                time.sleep(0.004)
        time.sleep(0.2)
    finally:
        done.set()
        for th in threads:
            th.join(5)
        sys.setswitchinterval(old)
        sock.close()
        for b in buses:
            b.shutdown()
    for k in (0, 1):
        assert {a for a, _ in got[k]} == {0x100 + k}, f"bus {k} got another bus's frames"
        seq = [i for _, i in got[k]]
        assert seq == sorted(seq) and len(seq) > 0.95 * n, (k, len(seq))
