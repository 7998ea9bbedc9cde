"""Shared fixtures: free ports, private multicast groups, derived configs, processes, Zenoh."""
from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
SHARED = ROOT.parent / "shared"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def vcan_available(name: str = "vcan0") -> bool:
    return Path(f"/sys/class/net/{name}").exists()


@pytest.fixture
def zport() -> int:
    return free_port()


@pytest.fixture
def mcast() -> tuple[str, int]:
    """A private multicast group and UDP port, so parallel runs never hear each other."""
    return f"239.74.{random.randint(1, 254)}.{random.randint(1, 254)}", random.randint(20000, 60000)


def derived_config(tmp_path: Path, base: str = "arm7.yaml", *, bus: dict | None = None,
                   zenoh_port: int | None = None, patch=None, name: str = "cfg.yaml") -> Path:
    """A copy of a shipped config with the bus and the Zenoh endpoint replaced. With a port the
    daemon also connects nowhere (not to a Zenoh router that may run on this host's 7447): a
    test sees only its own daemon."""
    data = yaml.safe_load((CONFIG / base).read_text())
    if bus is not None:
        for b in data["buses"].values():
            b.clear()
            b.update(bus)
    if zenoh_port is not None:
        data["zenoh"]["listen"] = [f"tcp/127.0.0.1:{zenoh_port}"]
        data["zenoh"].setdefault("connect", [])
    if patch is not None:
        patch(data)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def wait_until(cond, what: str, timeout: float = 15.0, *, info=None, poll: float = 0.005):
    """Poll ``cond()`` until it returns something true; return that. On timeout: AssertionError
    naming ``what`` (and ``info()`` if given)."""
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}"
                                 + (f": {info()}" if info is not None else ""))
        time.sleep(poll)


def wait_health(health, pred, timeout: float, what: str, *, show=lambda h: h, poll: float = 0.02) -> dict:
    """Poll ``health()`` until ``pred`` holds for it; return that health (the one the test then
    asserts on, never a second snapshot). On timeout: AssertionError with ``show`` of the last."""
    def ok():
        h = health()
        return (h,) if pred(h) else None
    return wait_until(ok, what, timeout, info=lambda: show(health()), poll=poll)[0]


def published_after(samples: list, n: int, settle_s: float = 0.1, *, select=lambda s: s) -> list:
    """What a runtime published in the ``settle_s`` after the test read ``n = len(samples)`` on
    seeing a fault in health, from its first invalid sample on (``select`` picks a sample's dict
    out of an entry, or None to leave the entry out). The cycle in flight when health saw the
    fault read its clock before, so its one sample may still be valid; more than one is a failure,
    and so is none invalid."""
    time.sleep(settle_s)
    later = [b for b in map(select, samples[n:]) if b is not None]
    first = next((i for i, b in enumerate(later) if not b["valid"]), None)
    assert first is not None and first <= 1, [b["valid"] for b in later[:5]]
    return later[first:]


def bound(drv, first_bit: int = 0):
    """A driver wired as the runtime wires it (gatewayd/wiring.py), without the runtime: its state
    blocks in a frozen StateStore, and its inputs bound to a cycle that records the (bit, time)
    marks. Returns (blocks, store, marks)."""
    from gatewayd.state import StateStore
    from gatewayd.wiring import bind_inputs
    store = StateStore()
    blocks = store.blocks_for(drv.signals())
    store.freeze()
    marks: list[tuple[int, float]] = []
    bind_inputs([drv], lambda bit, t: marks.append((bit, t)), first=first_bit)
    return blocks, store, marks


def cia402_on_virtual(channel: str, params):
    """The daemon side of a CiA 402 rig, as the runtime builds it: a BusRunner on the python-can
    virtual ``channel``, a Cia402Driver ``drives`` with ``params`` (Cia402Params) at 1 kHz, its
    state blocks, bound to no cycle. Returns (runner, driver, blocks); the caller starts them
    (``runner.open(); drv.start(); runner.start()``) when its device side is ready."""
    import can

    from gatewayd.drivers.base import DriverContext
    from gatewayd.canbus import BusRunner
    from gatewayd.drivers.cia402.driver import Cia402Driver
    runner = BusRunner("can0", lambda: can.Bus(interface="virtual", channel=channel))
    drv = Cia402Driver("drives", params, DriverContext(bus=lambda n: runner, cycle_period_s=1e-3, clock=time.time))
    blocks, _, _ = bound(drv)
    return runner, drv, blocks


def zenoh_session(mode: str, *, listen: list[str] = (), connect: list[str] = ()):
    """A plain python-zenoh session on loopback — a router standing in for zenohd / rmw_zenohd, or
    a client on the far side of one — without gatewayd's own session code."""
    import json

    import zenoh
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)


def udp_bus(mcast: tuple[str, int]) -> dict:
    group, port = mcast
    return {"interface": "udp_multicast", "channel": group, "options": {"port": port}}


class Proc:
    """A gatewayd subprocess with captured output, stopped with SIGTERM."""

    def __init__(self, *args: str, env: dict | None = None):
        self.args = args
        self.p = subprocess.Popen([sys.executable, "-m", "gatewayd.cli", *args], cwd=ROOT,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                  env={**os.environ, **(env or {})})
        self.lines: list[str] = []
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))

    @property
    def output(self) -> str:
        return "\n".join(self.lines)

    def stop(self, timeout: float = 5.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self._t.join(1.0)
        return self.p.returncode


@pytest.fixture
def procs():
    started: list[Proc] = []

    def start(*args: str, env: dict | None = None) -> Proc:
        p = Proc(*args, env=env)
        started.append(p)
        return p
    yield start
    for p in started:
        p.stop()


class Collector:
    """A Zenoh subscriber in the test process; callbacks only append (never call Zenoh)."""

    def __init__(self, port: int, keyexpr: str | list[str]):
        import zenoh
        from gatewayd.settings import ZenohSettings
        from gatewayd.zenohio import build_config
        self.session = zenoh.open(build_config(ZenohSettings(), connect=[f"tcp/127.0.0.1:{port}"],
                                               role="client"))
        self.samples: list[tuple[float, str, dict]] = []
        self._lock = threading.Lock()
        # subscribe to what the test needs only: decoding every 1 kHz stream in Python would load
        # the 2-core machine the daemon under test runs on
        self.subs = [self.session.declare_subscriber(k, self._on)
                     for k in ([keyexpr] if isinstance(keyexpr, str) else keyexpr)]

    def _on(self, sample) -> None:
        from gatewayd import codec
        rx = time.time()
        body = codec.decode(sample.encoding, sample.payload.to_bytes())
        with self._lock:
            self.samples.append((rx, str(sample.key_expr), body))

    def of(self, key_suffix: str, since: float = 0.0) -> list[dict]:
        with self._lock:
            return [b for rx, k, b in self.samples if k.endswith(key_suffix) and rx >= since]

    def wait_for(self, pred, timeout: float, what: str = "condition"):
        return wait_until(pred, what, timeout, poll=0.05)

    def healthy(self, timeout: float = 3.0, part=lambda h: h) -> dict:
        """The first ``/health`` (or the ``part`` of it) in state ok received from now on.

        A single message can be a real, momentary "stale" on a loaded 2-core CI machine (a 1 kHz
        sample 5 ms late); a daemon that stays unhealthy still fails, with the last message shown.
        """
        since = time.time()

        def first_ok():
            return next((h for h in self.of("/health", since=since) if part(h)["state"] == "ok"), None)

        def last():
            got = self.of("/health")
            return got[-1] if got else None
        return wait_health(first_ok, lambda h: h is not None, timeout, "a healthy /health",
                           show=lambda _: f"last: {last()}", poll=0.05)

    def query(self, key: str, timeout: float = 5.0) -> dict:
        from gatewayd import codec
        for _ in range(int(timeout / 0.5)):
            for reply in self.session.get(key, timeout=0.5):
                if reply.ok is not None:
                    return codec.decode(reply.ok.encoding, reply.ok.payload.to_bytes())
        raise AssertionError(f"no reply from {key}")

    def close(self) -> None:
        from gatewayd.zenohio import close_session
        for sub in self.subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        close_session(self.session)


@pytest.fixture
def collector():
    made: list[Collector] = []

    def make(port: int, keyexpr: str | list[str]) -> Collector:
        c = Collector(port, keyexpr)
        made.append(c)
        return c
    yield make
    for c in made:
        c.close()


class FakePort:
    """A driver's view of a CAN bus (drivers.base.BusPort) without a bus: handlers by id, and
    `feed` to deliver a frame as the receive loop would."""

    def __init__(self, name: str = "can0"):
        self.name = name
        self.handlers: dict = {}
        self.sent: list = []

    def register(self, arbitration_id, handler):
        assert arbitration_id not in self.handlers, f"0x{arbitration_id:03X} registered twice"
        self.handlers[arbitration_id] = handler

    def send(self, msg):
        self.sent.append(msg)

    def feed(self, frame_id, data, t, **kw):
        import can
        self.handlers[frame_id](can.Message(arbitration_id=frame_id, data=data, timestamp=t,
                                            is_extended_id=False, **kw))

    def feed_msg(self, msg, t):
        """Deliver an emulator's frame at time ``t`` (ids without a handler are dropped)."""
        if msg.arbitration_id in self.handlers:
            self.feed(msg.arbitration_id, bytes(msg.data), t)
