#!/usr/bin/env python3
"""Detection and recovery of source faults: the HIL pair's simulator stopped (SIGSTOP) and
resumed, killed and restarted, or one drive NMT-stopped and started.

The hot path and the trust-boundary issues' stall figure: `gatewayd run` + `gatewayd sim` of a
config (default arm7) as `bench/latency.py` runs them; once the daemon is healthy the
simulator is stopped for ``--stop`` s (default 2) and continued, ``--repeat`` times. For each
stall, from an independent subscriber: the time from SIGSTOP to the first non-ok health
(detection), from SIGCONT to the first ``ok`` health that stays ok for 1 s (recovery; target
≤ 2 s), the oldest sample age published after the resume (age = subscriber rx − sample t),
and the count of samples published as valid whose inputs were older than the source's
max_age (must be 0: SPEC §5). Prints; never asserts.

    .venv/bin/python bench/stall.py [--config config/arm7.yaml] [--fault stop|kill|node] [--stop 2]
                                    [--repeat 3] [--json FILE]
"""
from __future__ import annotations

import argparse
import json

import can
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import latency  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(latency.DEFAULT_CONFIG))
    ap.add_argument("--fault", choices=("stop", "kill", "node"), default="stop",
                    help="stop: SIGSTOP/SIGCONT of the simulator; kill: SIGKILL and a new simulator; "
                         "node: NMT stop/start of node 3 (default stop)")
    ap.add_argument("--stop", type=float, default=2.0, help="s the fault lasts")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)

    from gatewayd import codec
    from gatewayd.settings import load_settings
    results = []
    with tempfile.TemporaryDirectory(prefix="gatewayd-stall-") as d:
        tmp = Path(d)
        zport = latency.free_port()
        cfg, overrides, _ = latency.derive_config(Path(a.config), tmp, zport)
        s = load_settings(cfg)
        max_age = min(src.max_age_ms for src in s.sources if getattr(src, "max_age_ms", None)) * 1e-3
        endpoint = f"tcp/127.0.0.1:{zport}"
        bus_args = [x for o in overrides for x in ("--bus", o)]
        daemon = latency.Child("daemon", ["run", "-c", str(cfg), *bus_args, "--listen", endpoint],
                               tmp / "daemon.log")
        sim = latency.Child("sim", ["sim", "-c", str(cfg), *bus_args, "--connect", endpoint,
                                    "--duration", "3600"], tmp / "sim.log")
        import zenoh
        try:
            latency._wait_listening(zport, 45, daemon)
            session = zenoh.open(latency.subscriber_config(endpoint))
            health: list[tuple[float, str]] = []
            joints: list[tuple[float, float, bool]] = []      # (rx, t, valid)
            enc = latency.encoding_for(s, "joints")
            sub_h = session.declare_subscriber(
                f"{s.prefix}/health",
                lambda x: health.append((time.time(), json.loads(x.payload.to_bytes())["state"])))

            def on_joints(x, _enc=enc):
                b = codec.decode(_enc, x.payload.to_bytes())
                joints.append((time.time(), b["t"], bool(b["valid"])))
            sub_j = session.declare_subscriber(f"{s.prefix}/joints", on_joints)

            def first(pred, since, timeout):
                t_end = time.time() + timeout
                while time.time() < t_end:
                    for rx, st in list(health):
                        if rx >= since and pred(st):
                            return rx
                    time.sleep(0.02)
                return None

            def stays_ok(since, timeout, hold=1.0):
                t_end = time.time() + timeout
                while time.time() < t_end:
                    h = [(rx, st) for rx, st in list(health) if rx >= since]
                    for i, (rx, st) in enumerate(h):
                        if st == "ok" and all(x == "ok" for r2, x in h[i:] if r2 <= rx + hold) \
                                and h[-1][0] >= rx + hold:
                            return rx
                    time.sleep(0.05)
                return None

            if first(lambda st: st == "ok", 0, 60) is None:
                print("the daemon never reported ok:\n" + daemon.tail())
                return 1
            time.sleep(3.0)
            ctl = None
            if a.fault == "node":
                from gatewayd.canbus import open_bus
                group = overrides[0].split(":", 1)[1]
                port = next(iter(s.buses.values())).options["port"]
                ctl = open_bus("udp_multicast", group, options={"port": port})
            for k in range(a.repeat):
                t_stop = time.time()
                if a.fault == "stop":
                    os.kill(sim.pid, signal.SIGSTOP)
                elif a.fault == "kill":
                    sim.p.kill()
                    sim.p.wait(5)
                else:                                # NMT stop of node 3
                    ctl.send(can.Message(arbitration_id=0, data=[0x02, 3], is_extended_id=False))
                det = first(lambda st: st != "ok", t_stop, a.stop + 5)
                time.sleep(max(0.0, t_stop + a.stop - time.time()))
                t_cont = time.time()
                if a.fault == "stop":
                    os.kill(sim.pid, signal.SIGCONT)
                elif a.fault == "kill":
                    sim = latency.Child("sim", ["sim", "-c", str(cfg), *bus_args, "--connect", endpoint,
                                                "--duration", "3600"], tmp / f"sim{k}.log")
                else:
                    ctl.send(can.Message(arbitration_id=0, data=[0x01, 3], is_extended_id=False))
                rec = stays_ok(t_cont, 30.0)
                time.sleep(1.0)
                after = [(rx, t, v) for rx, t, v in list(joints) if rx >= t_cont]
                stale_valid = sum(1 for rx, t, v in after if v and rx - t > max_age + 0.05)
                ages = [rx - t for rx, t, v in after]
                r = {"fault": a.fault, "n": k + 1, "detect_s": None if det is None else det - t_stop,
                     "recover_s": None if rec is None else rec - t_cont,
                     "max_age_after_resume_s": max(ages) if ages else None,
                     "stale_published_valid": stale_valid, "load": latency.loadavg()}
                results.append(r)
                print(f"{a.fault} {k + 1}: {a.stop:.1f} s; non-ok after "
                      f"{'—' if det is None else f'{det - t_stop:.2f} s'}; ok again "
                      f"{'never (30 s)' if rec is None else f'{rec - t_cont:.2f} s'} after the resume "
                      f"(target ≤ 2 s); oldest sample after the resume "
                      f"{max(ages) * 1e3 if ages else float('nan'):.0f} ms; valid samples older than "
                      f"max_age + 50 ms: {stale_valid}; load {latency.loadavg()}")
                time.sleep(3.0)
            if ctl is not None:
                ctl.shutdown()
            sub_h.undeclare()
            sub_j.undeclare()
            session.close()
        finally:
            try:
                os.kill(sim.pid, signal.SIGCONT)
            except OSError:
                pass
            sim.stop()
            daemon.stop()
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
