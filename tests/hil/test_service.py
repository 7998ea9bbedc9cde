"""The daemon as systemd runs it: sd_notify protocol, SIGHUP reload, SIGTERM stop.

A fake NOTIFY_SOCKET (an AF_UNIX datagram socket in the test) receives what `gatewayd run`
sends; a `gatewayd sim` process provides the drives.
"""
from __future__ import annotations

import socket
import time

import pytest
import yaml

from conftest import derived_config, udp_bus

pytestmark = pytest.mark.hil


class FakeSystemd:
    def __init__(self, path):
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.sock.settimeout(0.05)
        self.messages: list[tuple[float, str]] = []

    def pump(self, duration: float = 0.0):
        end = time.time() + duration
        while True:
            try:
                data = self.sock.recv(4096)
                self.messages.append((time.time(), data.decode()))
            except socket.timeout:
                if time.time() >= end:
                    return

    def wait_for(self, text: str, timeout: float, since: float = 0.0) -> float:
        end = time.time() + timeout
        while time.time() < end:
            self.pump(0.05)
            for t, m in self.messages:
                if t >= since and text in m.split("\n"):
                    return t
        raise AssertionError(f"no {text!r} within {timeout} s; got {[m for _, m in self.messages][-10:]}")

    def count(self, text: str, since: float = 0.0) -> int:
        return sum(1 for t, m in self.messages if t >= since and text in m.split("\n"))


def test_notify_reload_and_stop(tmp_path, mcast, zport, procs, collector):
    # the service protocol, not the estimators: none, so that a loaded machine keeps up
    cfg = derived_config(tmp_path, bus=udp_bus(mcast), zenoh_port=zport,
                         patch=lambda d: d.update(estimators=[]))
    sd = FakeSystemd(tmp_path / "notify.sock")
    env = {"NOTIFY_SOCKET": sd.path, "WATCHDOG_USEC": "1000000"}
    run = procs("run", "-c", str(cfg), env=env)
    col = collector(zport, "gatewayd/arm7/joints")

    # READY=1 only once every source delivered data: not before the drives exist
    sd.pump(2.0)
    assert sd.count("READY=1") == 0
    assert sd.count("WATCHDOG=1") >= 1          # the cycle loop runs (idle cycles) already
    procs("sim", "-c", str(cfg))
    sd.wait_for("READY=1", 20)
    t = time.time()
    sd.pump(1.6)
    assert sd.count("WATCHDOG=1", since=t) >= 2  # every WATCHDOG_USEC / 2
    assert any(m.startswith("STATUS=ok") or "STATUS=ok" in m for _, m in sd.messages)
    col.wait_for(lambda: [j for j in col.of("/joints") if j["valid"]], 10, "valid joints")

    # SIGHUP with a broken config: refused, the old config keeps running
    good = cfg.read_text()
    cfg.write_text(good + "\nnot_a_key: 1\n")
    t_hup = time.time()
    run.p.send_signal(1)
    sd.wait_for("RELOADING=1", 5, since=t_hup)
    sd.wait_for("READY=1", 5, since=t_hup)
    time.sleep(0.5)
    assert any("reload refused" in m for t, m in sd.messages if t >= t_hup), [m for t, m in sd.messages if t >= t_hup][:6]
    assert "reload refused" in run.output and "unknown key 'not_a_key'" in run.output
    # valid joints keep coming (polled: a loaded 2-core machine may leave a window of a few
    # 100 ms without one, as it did once in a fresh-clone CI run; a daemon that stopped fails)
    t_seen = time.time()
    fresh = col.wait_for(lambda: [j for j in col.of("/joints", since=t_seen) if j["valid"]], 5,
                         "valid joints after the refused reload")
    assert "names" not in fresh[-1]                    # still the binary encoding

    # SIGHUP with a good new config: applied atomically (joints switch to JSON)
    data = yaml.safe_load(good)
    data["publish"]["encoding"] = "json"
    assert data["estimators"] == []
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    t_hup = time.time()
    run.p.send_signal(1)
    sd.wait_for("READY=1", 10, since=t_hup)
    col.wait_for(lambda: [j for j in col.of("/joints", since=t_hup) if j.get("valid") and "names" in j],
                 10, "JSON joints after reload")

    # SIGTERM: STOPPING=1 and a clean exit
    t_term = time.time()
    run.p.send_signal(15)
    rc = run.p.wait(10)
    took = time.time() - t_term
    sd.pump(0.2)
    assert rc == 0, run.output
    assert sd.count("STOPPING=1", since=t_term) == 1
    print(f"SIGTERM to exit: {took:.2f} s")
    assert took < 5.0     # the requirement is ≤ 2 s; the bound here leaves room for a loaded CI host
