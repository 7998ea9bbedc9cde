"""A fleet behind a Zenoh router, as docs/service.md sets it up: three daemons (one under a custom
`publish.prefix`) connect to a python-zenoh router, and the tools connected only to the router
find them all — `gatewayd list`, `top`, `echo` of meta and of a stream, and a fourth daemon
with a robot name that is taken is refused instead of interleaving with the first."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import pytest

from conftest import ROOT, derived_config, free_port, udp_bus, wait_until, zenoh_session

pytestmark = pytest.mark.slow          # make test-slow (outside make test's budget)


def cli(*args, timeout=30):
    t0 = time.monotonic()
    try:
        return _cli(*args, timeout=timeout)
    finally:
        print(f"{time.monotonic() - t0:5.1f} s  gatewayd {' '.join(args)}")


def _cli(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "gatewayd.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture
def router():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    s = zenoh_session("router", listen=[endpoint])
    yield endpoint
    s.close()


def daemon_cfg(tmp_path, router, robot, mcast_group, *, prefix=None, name=None):
    def patch(d):
        d["robot"] = robot
        d["zenoh"]["connect"] = [router]
        if prefix:
            d.setdefault("publish", {})["prefix"] = prefix
    return derived_config(tmp_path, zenoh_port=free_port(), bus=udp_bus(mcast_group), patch=patch,
                          name=name or f"{robot}.yaml")


def test_three_daemons_behind_a_router(tmp_path, router, procs):
    groups = [(f"239.74.201.{i}", 30000 + i) for i in (11, 12, 13)]
    cfgs = [daemon_cfg(tmp_path, router, "arm7_a", groups[0]),
            daemon_cfg(tmp_path, router, "arm7_b", groups[1]),
            daemon_cfg(tmp_path, router, "arm7_c", groups[2], prefix="plant3/line2/arm7_c")]
    ds = [procs("run", "-c", str(c)) for c in cfgs]
    # a simulator for one of them, so that it has streams flowing (the others have no hardware)
    procs("sim", "-c", str(cfgs[0]), "--connect", router)

    def listed():
        r = cli("list", "--json", "--connect", router)
        if r.returncode != 0:
            return None
        rows = [json.loads(ln) for ln in r.stdout.splitlines()]
        return rows if len(rows) == 3 and all(x["meta"] for x in rows) else None
    rows = wait_until(listed, "three daemons listed through the router", 40.0,
                      info=lambda: "\n".join(d.output for d in ds))
    by = {x["prefix"]: x["meta"] for x in rows}
    assert set(by) == {"gatewayd/arm7_a", "gatewayd/arm7_b", "plant3/line2/arm7_c"}    # the custom one too
    for prefix, m in by.items():
        assert m["host"] == socket.gethostname() and m["version"] and m["prefix"] == prefix
        assert f"{prefix}/joints" in m["streams"]
    # the human table
    r = cli("list", "--connect", router)
    assert r.returncode == 0 and "plant3/line2/arm7_c" in r.stdout and "PREFIX" in r.stdout.splitlines()[0]

    # top: one table of all three; the daemons without hardware say why they are not ok
    r = cli("top", "--once", "--connect", router, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    for prefix in by:
        assert prefix in r.stdout
    assert "ERROR — drives:" in r.stdout, r.stdout

    # echo: a stream and a meta query through the router
    r = cli("echo", "plant3/line2/arm7_c/meta", "--connect", router)
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[0])["robot"] == "arm7_c"
    r = cli("echo", "gatewayd/arm7_a/joints", "-n", "3", "--timeout", "15", "--connect", router)
    assert r.returncode == 0 and len(r.stdout.splitlines()) == 3, r.stderr
    # a key nobody publishes: exit 1, and the message says what is there
    r = cli("echo", "gatewayd/arm7_x/joints", "--timeout", "2", "--connect", router)
    assert r.returncode == 1 and "reachable: gatewayd/arm7_a, gatewayd/arm7_b, plant3/line2/arm7_c" in r.stderr, \
        (r.stderr, [(d.p.poll(), d.output[-2000:]) for d in ds])

    # record, connected to the router only: every daemon's streams, the custom prefix's too
    out = tmp_path / "fleet.mcap"
    r = cli("record", str(out), "--duration", "4", "--connect", router, timeout=60)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    from mcap.reader import make_reader
    with open(out, "rb") as f:
        topics = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    for prefix in by:
        assert f"/{prefix}/health" in topics, (prefix, sorted(topics))
    assert "/gatewayd/arm7_a/joints" in topics

    # a second daemon named arm7_a elsewhere in the fleet: refused (exit 2), not interleaved
    dup = daemon_cfg(tmp_path, router, "arm7_a", ("239.74.201.14", 30014), name="dup.yaml")
    r = cli("run", "-c", str(dup), timeout=60)
    assert r.returncode == 2 and "another gatewayd already publishes under 'gatewayd/arm7_a'" in r.stdout
    for d in ds:
        assert d.p.poll() is None, d.output


def test_tools_say_so_when_nothing_is_reachable():
    port = free_port()
    t0 = time.monotonic()
    r = cli("echo", "gatewayd/**", "--timeout", "1", "--connect", f"tcp/127.0.0.1:{port}")
    assert r.returncode == 1
    assert f"no gatewayd is reachable at tcp/127.0.0.1:{port}" in r.stderr and "Traceback" not in r.stderr
    assert time.monotonic() - t0 < 15
    r = cli("list", "--connect", f"tcp/127.0.0.1:{port}")
    assert r.returncode == 1 and "no gatewayd reachable" in r.stderr
    r = cli("echo", "gatewayd/arm7/meta", "--connect", f"tcp/127.0.0.1:{port}")
    assert r.returncode == 1 and "no reply from 'gatewayd/arm7/meta'" in r.stderr
