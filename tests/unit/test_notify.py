"""Tests for gatewayd.notify against a real (fake) NOTIFY_SOCKET.

No systemd needed: a SOCK_DGRAM AF_UNIX socket is bound in a temporary directory (and in
the abstract namespace) and plays the part of PID 1. Timing is never asserted tightly: waits
poll with timeouts of several seconds, and the stall test synchronises on the watchdog's own
check counters instead of wall time.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import sys
import tempfile
import threading
import time
import uuid

import pytest

from conftest import wait_until
from gatewayd.notify import (
    LoopHeartbeat,
    Notifier,
    Watchdog,
    monotonic_usec,
    watchdog_interval,
)

pytestmark = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="AF_UNIX abstract sockets are Linux-only"
)

TIMEOUT = 10.0  # generous: CI machines are noisy


class FakeSystemd:
    """A bound AF_UNIX datagram socket that collects sd_notify messages."""

    def __init__(self, bind_addr: str | bytes, env_value: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(bind_addr)
        self.env_value = env_value

    def recv(self, timeout: float = TIMEOUT) -> str:
        self.sock.settimeout(timeout)
        return self.sock.recv(65536).decode()

    def drain(self) -> list[str]:
        out = []
        self.sock.setblocking(False)
        try:
            while True:
                out.append(self.sock.recv(65536).decode())
        except BlockingIOError:
            pass
        return out

    def wait_for(self, text: str, count: int = 1, timeout: float = TIMEOUT) -> list[str]:
        """Receive until ``count`` datagrams equal to ``text`` arrived; return all seen."""
        deadline = time.monotonic() + timeout
        seen: list[str] = []
        while sum(1 for m in seen if m == text) < count:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"waited {timeout}s for {count}x {text!r}, got {seen!r}")
            try:
                seen.append(self.recv(left))
            except TimeoutError:
                pass
        return seen

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def short_dir(tmp_path):
    """tmp_path, or a shorter temp dir: sun_path is limited to 108 bytes."""
    if len(str(tmp_path)) < 80:
        yield str(tmp_path)
        return
    d = tempfile.mkdtemp(prefix="gwn-", dir="/tmp")
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(params=["path", "abstract"])
def fake_systemd(request, short_dir):
    if request.param == "path":
        path = os.path.join(short_dir, "notify.sock")
        fs = FakeSystemd(path, path)
    else:
        name = f"gatewayd-test-{uuid.uuid4().hex}"
        fs = FakeSystemd(b"\0" + name.encode(), "@" + name)
    yield fs
    fs.close()


@pytest.fixture
def notifier(fake_systemd):
    n = Notifier.from_env({"NOTIFY_SOCKET": fake_systemd.env_value})
    yield n
    n.close()


# --- Notifier ------------------------------------------------------------------------------


def test_enabled_with_socket(notifier, fake_systemd):
    assert notifier.enabled
    assert notifier.address == fake_systemd.env_value


def test_ready_with_status(notifier, fake_systemd):
    assert notifier.ready(status="running: 3 sources, 1000 Hz")
    assert fake_systemd.recv() == "READY=1\nSTATUS=running: 3 sources, 1000 Hz"
    assert notifier.sent == 1 and notifier.errors == 0


def test_ready_without_status(notifier, fake_systemd):
    assert notifier.ready()
    assert fake_systemd.recv() == "READY=1"


def test_status_is_single_line(notifier, fake_systemd):
    assert notifier.status("state=degraded\nrate=998Hz\r\nsource can0 stale\n")
    msg = fake_systemd.recv()
    assert msg.startswith("STATUS=")
    assert "\n" not in msg and "\r" not in msg
    assert msg == "STATUS=state=degraded rate=998Hz source can0 stale"


def test_ready_status_newlines_do_not_inject_fields(notifier, fake_systemd):
    notifier.ready(status="ok\nSTOPPING=1")
    msg = fake_systemd.recv()
    assert msg.split("\n") == ["READY=1", "STATUS=ok STOPPING=1"]


def test_stopping(notifier, fake_systemd):
    assert notifier.stopping()
    assert fake_systemd.recv() == "STOPPING=1"


def test_watchdog_ping(notifier, fake_systemd):
    assert notifier.watchdog()
    assert fake_systemd.recv() == "WATCHDOG=1"


def test_reloading_has_monotonic_usec(notifier, fake_systemd):
    before = monotonic_usec()
    assert notifier.reloading()
    after = monotonic_usec()
    msg = fake_systemd.recv()
    m = re.fullmatch(r"RELOADING=1\nMONOTONIC_USEC=(\d+)", msg)
    assert m, msg
    usec = int(m.group(1))
    assert before <= usec <= after
    # CLOCK_MONOTONIC in microseconds, not seconds or nanoseconds.
    assert abs(usec - time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000) < 60_000_000


def test_send_fields(notifier, fake_systemd):
    assert notifier.send(STATUS="a\nb", ERRNO=5)
    assert fake_systemd.recv() == "STATUS=a b\nERRNO=5"
    assert notifier.send_raw("EXTEND_TIMEOUT_USEC=5000000")
    assert fake_systemd.recv() == "EXTEND_TIMEOUT_USEC=5000000"


def test_close_makes_noop(notifier, fake_systemd):
    notifier.close()
    assert not notifier.enabled
    assert notifier.ready() is False
    notifier.close()  # idempotent
    assert fake_systemd.drain() == []


def test_concurrent_senders(notifier, fake_systemd):
    n_threads, per_thread = 4, 5  # stays under the default unix dgram queue length (10)...
    received: list[str] = []

    def reader():
        while len(received) < n_threads * per_thread:
            try:
                received.append(fake_systemd.recv(TIMEOUT))
            except TimeoutError:
                return

    rt = threading.Thread(target=reader)
    rt.start()

    def writer(i):
        for j in range(per_thread):
            # ...and if the reader lags, a full queue is an error, not a hang.
            while not notifier.status(f"t{i} m{j}"):
                time.sleep(0.001)

    ws = [threading.Thread(target=writer, args=(i,)) for i in range(n_threads)]
    for w in ws:
        w.start()
    for w in ws:
        w.join(TIMEOUT)
    rt.join(TIMEOUT)
    assert sorted(received) == sorted(
        f"STATUS=t{i} m{j}" for i in range(n_threads) for j in range(per_thread)
    )


# --- disabled / error paths ----------------------------------------------------------------


@pytest.mark.parametrize("env", [{}, {"NOTIFY_SOCKET": ""}, {"NOTIFY_SOCKET": "relative/x"}])
def test_disabled_when_unset_or_unusable(env):
    n = Notifier.from_env(env)
    assert not n.enabled
    assert n.ready(status="x") is False
    assert n.status("x") is False
    assert n.watchdog() is False
    assert n.stopping() is False
    assert n.reloading() is False
    assert n.send(READY=1) is False
    assert n.errors == 0 and n.sent == 0
    n.close()


def test_from_env_defaults_to_os_environ(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    assert not Notifier.from_env().enabled


def test_from_env_unset_removes_variables(fake_systemd):
    env = {"NOTIFY_SOCKET": fake_systemd.env_value, "WATCHDOG_USEC": "1000", "OTHER": "1"}
    n = Notifier.from_env(env, unset=True)
    try:
        assert n.enabled
        assert env == {"OTHER": "1"}
    finally:
        n.close()


def test_send_error_is_counted_not_raised(short_dir):
    missing = os.path.join(short_dir, "nobody-listens.sock")
    n = Notifier.from_env({"NOTIFY_SOCKET": missing})
    try:
        assert n.enabled
        assert n.ready(status="x") is False
        assert n.watchdog() is False
        assert n.errors == 2 and n.sent == 0
    finally:
        n.close()


@pytest.mark.timeout(30)
def test_send_is_non_blocking_when_receiver_is_full(fake_systemd):
    # Nobody reads: the receive queue fills up; sends must fail fast, never block.
    n = Notifier.from_env({"NOTIFY_SOCKET": fake_systemd.env_value})
    try:
        # 2000 x 1 KiB exceeds any socket buffer / net.unix.max_dgram_qlen (10, or 512
        # where systemd's sysctl.d raises it).
        pad = "x" * 1024
        results = [n.status(f"m{i} {pad}") for i in range(2000)]
        assert any(results)
        assert not all(results)
        assert n.errors == results.count(False)
        assert n.sent == results.count(True)
    finally:
        n.close()


# --- watchdog_interval ---------------------------------------------------------------------


def test_watchdog_interval_half_of_usec():
    assert watchdog_interval({"WATCHDOG_USEC": "2000000"}) == pytest.approx(1.0)
    assert watchdog_interval({"WATCHDOG_USEC": "500000"}) == pytest.approx(0.25)


def test_watchdog_interval_pid_match_and_mismatch():
    me = str(os.getpid())
    assert watchdog_interval({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": me}) == pytest.approx(
        1.0
    )
    other = str(os.getpid() + 1)
    assert watchdog_interval({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": other}) is None


@pytest.mark.parametrize(
    "env",
    [
        {},
        {"WATCHDOG_USEC": ""},
        {"WATCHDOG_USEC": "0"},
        {"WATCHDOG_USEC": "-5"},
        {"WATCHDOG_USEC": "abc"},
        {"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "notapid"},
    ],
)
def test_watchdog_interval_disabled(env):
    assert watchdog_interval(env) is None


def test_watchdog_interval_defaults_to_os_environ(monkeypatch):
    monkeypatch.setenv("WATCHDOG_USEC", "3000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    assert watchdog_interval() == pytest.approx(1.5)


# --- LoopHeartbeat -------------------------------------------------------------------------


def test_heartbeat_alive():
    hb = LoopHeartbeat()
    assert not hb.alive(1000.0)
    assert hb.age() is None and hb.last is None
    hb.tick()
    assert hb.alive(1000.0)
    assert hb.age() is not None and hb.age() >= 0
    time.sleep(0.02)
    assert not hb.alive(0.001)


# --- Watchdog thread -----------------------------------------------------------------------


class FakeLoop:
    """Stands in for the cycle loop: ticks a heartbeat from its own thread while running."""

    def __init__(self, hb: LoopHeartbeat, period_s: float = 0.005) -> None:
        self.hb = hb
        self.period_s = period_s
        self.ticking = threading.Event()
        self.quit = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self.quit.is_set():
            if self.ticking.is_set():
                self.hb.tick()
            time.sleep(self.period_s)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.quit.set()
        self.thread.join(TIMEOUT)


def test_watchdog_rejects_bad_interval(notifier):
    with pytest.raises(ValueError):
        Watchdog(notifier, 0, lambda: True)


def test_watchdog_pings_only_while_loop_ticks(notifier, fake_systemd):
    hb = LoopHeartbeat()
    interval = 0.05
    max_silence = 0.3
    wd = Watchdog(notifier, interval, lambda: hb.alive(max_silence))
    with FakeLoop(hb) as loop:
        loop.ticking.set()
        wd.start()
        try:
            assert wd.running
            # 1. loop alive: repeated pings.
            fake_systemd.wait_for("WATCHDOG=1", count=3)

            # 2. loop stalls: stop ticking, wait until the heartbeat is stale and the watchdog
            #    has completed a few checks that saw it stale. Any ping from an earlier "alive"
            #    check has been sent by then (the thread is sequential), so drain and assert
            #    silence over further checks.
            loop.ticking.clear()
            wait_until(lambda: not hb.alive(max_silence), "heartbeat to go stale", TIMEOUT)
            skipped0 = wd.skipped
            wait_until(lambda: wd.skipped >= skipped0 + 2, "stale checks", TIMEOUT)
            fake_systemd.drain()
            pings_stalled = wd.pings
            skipped1 = wd.skipped
            wait_until(lambda: wd.skipped >= skipped1 + 5, "more stale checks", TIMEOUT)
            assert fake_systemd.drain() == []
            assert wd.pings == pings_stalled

            # 3. loop resumes: pings come back.
            loop.ticking.set()
            fake_systemd.wait_for("WATCHDOG=1", count=2)
        finally:
            wd.stop()
    assert not wd.running
    assert notifier.errors == 0


def test_watchdog_is_alive_exception_counts_as_dead(notifier, fake_systemd):
    calls = []

    def boom():
        calls.append(1)
        raise RuntimeError("broken check")

    with Watchdog(notifier, 0.02, boom) as wd:
        wait_until(lambda: wd.skipped >= 3, "skipped checks", TIMEOUT)
        assert wd.running
    assert fake_systemd.drain() == []
    assert wd.pings == 0


def test_watchdog_stop_start_idempotent(notifier, fake_systemd):
    hb = LoopHeartbeat()
    hb.tick()
    wd = Watchdog(notifier, 0.02, lambda: True)
    wd.stop()  # stop before start is fine
    wd.start()
    wd.start()  # second start is a no-op
    fake_systemd.wait_for("WATCHDOG=1", count=1)
    wd.stop()
    wd.stop()
    assert not wd.running
    fake_systemd.drain()
    time.sleep(0.1)
    assert fake_systemd.drain() == []
    wd.start()  # restartable
    fake_systemd.wait_for("WATCHDOG=1", count=1)
    wd.stop()


def test_watchdog_with_disabled_notifier_is_harmless():
    n = Notifier.from_env({})
    with Watchdog(n, 0.01, lambda: True) as wd:
        wait_until(lambda: wd.pings >= 3, "pings", TIMEOUT)
    assert n.sent == 0 and n.errors == 0
