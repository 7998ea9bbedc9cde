#!/usr/bin/env python3
"""The daemon's CPU per cycle against a floor loop, in one run: a ratio the machine does not set.

The floor is the cheapest Python loop that does the daemon's I/O on the same HIL pair: python-can
``recv`` on the same udp_multicast bus of the same frames (``gatewayd sim`` of the same config),
``struct`` unpack of each, and once per cycle (all synchronous TPDOs after a SYNC) one Zenoh put
per stream the daemon publishes per cycle, with the daemon's payload sizes (joints, and
wrench + contact per estimator) and its publisher options (REAL_TIME, DROP, ``publish.express``
of the config), to a subscriber in this process. No conversion, no estimator,
no health.

One invocation measures both, back to back on the same machine: first ``bench/latency.py`` on
the config (the daemon's CPU per cycle), then the floor child for the same window, and prints
the ratio daemon ÷ floor (SPEC §6 / the hot-path issue: ≤ 1.5×). Benchmarks print; they never
assert.

    .venv/bin/python bench/floor.py [--config config/arm7.yaml] [--duration 20] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import latency  # noqa: E402

SYNC_ID = 0x080
KEY = "gatewayd-floor"


def stream_sizes(settings) -> list[int]:
    """Payload sizes of the binary streams the daemon puts every cycle, in its order."""
    from gatewayd import codec
    n = sum(len(src.params.nodes) for src in settings.sources if src.driver == "cia402")
    sizes = [codec.JointsCodec(n).size]
    for _ in settings.estimators:
        sizes += [codec.WrenchCodec.size, codec.ContactCodec.size]
    return sizes


def child(a: argparse.Namespace) -> int:
    """The floor loop itself (a subprocess of the benchmark)."""
    import zenoh

    from gatewayd.canbus import open_bus
    bus = open_bus("udp_multicast", a.group, options={"port": a.port})
    zc = zenoh.Config()
    zc.insert_json5("mode", '"peer"')
    zc.insert_json5("listen/endpoints", json.dumps([a.listen]))
    zc.insert_json5("connect/endpoints", "[]")
    zc.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(zc)
    sizes = [int(x) for x in a.sizes.split(",")]
    pubs = [session.declare_publisher(f"{KEY}/{i}", congestion_control=zenoh.CongestionControl.DROP,
                                      priority=zenoh.Priority.REAL_TIME, express=a.express == "1")
            for i in range(len(sizes))]
    payloads = [bytes(s) for s in sizes]
    structs: dict[int, struct.Struct] = {}
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    n = cycles = 0
    tpdos = a.tpdos
    while not stop:
        m = bus.recv(0.05)
        if m is None:
            continue
        aid = m.arbitration_id
        if aid == SYNC_ID:
            n = 0
            continue
        if 0x181 <= aid <= 0x1FF:                    # TPDO1 of a node: the cycle's inputs
            data = m.data
            st = structs.get(len(data))
            if st is None:
                st = structs[len(data)] = struct.Struct(f"<{len(data)}B")
            st.unpack_from(data)
            n += 1
            if n == tpdos:
                for p, pl in zip(pubs, payloads):
                    p.put(pl)
                cycles += 1
    Path(a.out).write_text(json.dumps({"cycles": cycles}))
    session.close()
    bus.shutdown()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(latency.DEFAULT_CONFIG))
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    for k in ("--group", "--listen", "--sizes", "--out"):
        ap.add_argument(k, help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--tpdos", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--express", default="0", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        return child(a)

    from gatewayd.settings import load_settings
    src = Path(a.config)
    settings = load_settings(src)
    if len(settings.buses) != 1:
        print("floor.py: configs with one CAN bus only", file=sys.stderr)
        return 2
    tpdos = sum(1 for s in settings.sources if s.driver == "cia402" for _ in s.params.nodes)
    sizes = stream_sizes(settings)
    with tempfile.TemporaryDirectory(prefix="gatewayd-floor-") as d:
        tmp = Path(d)
        # 1. the daemon, as bench/latency.py measures it
        lat = tmp / "latency.json"
        subprocess.run([sys.executable, str(HERE / "latency.py"), "--config", str(src), "--duration",
                        str(a.duration), "--warmup", str(a.warmup), "--json", str(lat)], check=False)
        if not lat.exists():
            print("floor.py: latency.py produced no result", file=sys.stderr)
            return 1
        r = json.loads(lat.read_text())
        daemon_us = latency._cpu_per_cycle_us(r)
        # 2. the floor on the same kind of pair: gatewayd sim → the floor child → this subscriber
        zport = latency.free_port()
        cfg, overrides, _ = latency.derive_config(src, tmp, zport)
        group = overrides[0].split(":", 1)[1]
        import yaml
        port = next(iter(yaml.safe_load(cfg.read_text())["buses"].values()))["options"]["port"]
        out = tmp / "floor.json"
        endpoint = f"tcp/127.0.0.1:{zport}"
        floor = subprocess.Popen([sys.executable, str(HERE / "floor.py"), "--child", "--group", group,
                                  "--port", str(port), "--listen", endpoint, "--sizes",
                                  ",".join(map(str, sizes)), "--tpdos", str(tpdos), "--out", str(out),
                                  "--express", "1" if settings.publish.express else "0"],
                                 preexec_fn=latency._die_with_parent)
        sim = latency.Child("sim", ["sim", "-c", str(cfg), "--bus", overrides[0], "--connect", endpoint,
                                    "--duration", f"{a.duration + a.warmup + 60:.0f}"], tmp / "sim.log")
        import zenoh
        session = zenoh.open(latency.subscriber_config(endpoint, retry=True))
        got: list[int] = []
        sub = session.declare_subscriber(f"{KEY}/**", lambda s, _a=got.append, _n=time.time_ns: _a(_n()))
        deadline = time.monotonic() + 45
        while not got and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(a.warmup)
        c0, n0, t0 = latency.cpu_times(floor.pid), len(got), time.monotonic()
        time.sleep(a.duration)
        c1, n1, t1 = latency.cpu_times(floor.pid), len(got), time.monotonic()
        sub.undeclare()
        floor.send_signal(signal.SIGTERM)
        floor.wait(10)
        sim.stop()
        session.close()
        cycles = (n1 - n0) / max(1, len(sizes))
        floor_us = (sum(c1) - sum(c0)) / cycles * 1e6 if c0 and c1 and cycles else None
        floor_pct = 100.0 * (sum(c1) - sum(c0)) / (t1 - t0) if c0 and c1 else None
    ratio = daemon_us / floor_us if daemon_us and floor_us else None
    print()
    print(f"floor loop ({tpdos} TPDOs recv + unpack per cycle, {len(sizes)} puts of "
          f"{', '.join(map(str, sizes))} B): {floor_us:.0f} µs per cycle ({floor_pct:.1f} % of a core, "
          f"{cycles / a.duration:.0f} cycles/s)" if floor_us else "floor loop: no cycles measured")
    print(f"daemon: {daemon_us:.0f} µs per cycle" if daemon_us else "daemon: no figure")
    if ratio:
        print(f"ratio daemon / floor: {ratio:.2f}×  (target ≤ 1.5×: {'met' if ratio <= 1.5 else 'NOT met'})")
    if a.json:
        Path(a.json).write_text(json.dumps({"daemon_us_per_cycle": daemon_us, "floor_us_per_cycle": floor_us,
                                            "floor_cpu_pct": floor_pct, "ratio": ratio, "sizes": sizes,
                                            "tpdos": tpdos}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
