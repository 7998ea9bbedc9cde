#!/usr/bin/env python3
"""`gatewayd demo <setup>` as a user sees it: health and wrench validity for an outside subscriber.

Starts ``gatewayd demo SETUP --duration D`` (daemon + simulator, the one command a newcomer types)
on a free loopback Zenoh port and subscribes from this process to ``<prefix>/health`` and every
``<prefix>/wrench/*``. From the first health sample whose state is ``ok`` on, it counts the health
samples per state and the share of wrench samples with the valid flag, per estimator, against
the number expected (estimator rate × window). It also reports the demo's status lines (the
share that read ``ok``) and the machine's load. SPEC §6: health ``ok`` on every line and ≥ 99 %
of wrench samples valid after start-up. Benchmarks print; they never assert.

    .venv/bin/python bench/demo_health.py [--setup arm7] [--duration 60] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from latency import _die_with_parent, free_port, loadavg, subscriber_config  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--setup", default="arm7", choices=["arm7", "soft_arm", "fbg_tendon"])
    ap.add_argument("--duration", type=float, default=60.0, help="window after the first ok health, s")
    ap.add_argument("--startup-timeout", type=float, default=45.0)
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)

    import zenoh

    from gatewayd import codec
    from gatewayd.cli import setup_path
    from gatewayd.settings import load_settings
    s = load_settings(str(setup_path(a.setup)))
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    load0 = loadavg()
    demo = subprocess.Popen([sys.executable, "-m", "gatewayd.cli", "demo", a.setup, "--listen", ep,
                             "--duration", str(a.duration + a.startup_timeout + 5)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=_die_with_parent)
    lines: list[tuple[float, str]] = []
    threading.Thread(target=lambda: [lines.append((time.monotonic(), ln.rstrip())) for ln in demo.stdout],
                     daemon=True).start()
    cfg = subscriber_config(ep, retry=True)
    health: list[tuple[float, bytes]] = []
    wrench: dict[str, list[tuple[float, bytes]]] = {e.name: [] for e in s.estimators}
    session = zenoh.open(cfg)
    subs = [session.declare_subscriber(f"{s.prefix}/health",
                                       lambda smp: health.append((time.monotonic(), bytes(smp.payload))))]
    for name, buf in wrench.items():
        subs.append(session.declare_subscriber(
            f"{s.prefix}/wrench/{name}", lambda smp, b=buf: b.append((time.monotonic(), bytes(smp.payload)))))
    t_ok = None
    deadline = time.monotonic() + a.startup_timeout
    while t_ok is None and time.monotonic() < deadline and demo.poll() is None:
        for t, p in list(health):
            if json.loads(p)["state"] == "ok":
                t_ok = t
                break
        time.sleep(0.05)
    if t_ok is None:
        demo.terminate()
        print(f"demo {a.setup}: no ok health within {a.startup_timeout:g} s; output:\n"
              + "\n".join(ln for _, ln in lines[-10:]))
        return 1
    time.sleep(max(0.0, t_ok + a.duration - time.monotonic()))
    t_end = t_ok + a.duration
    load1 = loadavg()
    demo.terminate()
    demo.wait(10)
    for sub in subs:
        sub.undeclare()
    session.close()

    states: dict[str, int] = {}
    for t, p in health:
        if t_ok <= t <= t_end:
            st = json.loads(p)["state"]
            states[st] = states.get(st, 0) + 1
    rate = s.cycle.rate_hz
    res = {"setup": a.setup, "window_s": a.duration, "load_before": load0, "load_after": load1,
           "health_states": states, "estimators": {}}
    print(f"gatewayd demo {a.setup}: window {a.duration:g} s from the first ok health; "
          f"load {load0} → {load1}")
    print("  health samples: " + ", ".join(f"{k} {v}" for k, v in sorted(states.items())))
    for name, buf in wrench.items():
        win = [codec.decode_wrench(p) for t, p in buf if t_ok <= t <= t_end]
        valid = sum(1 for w in win if w["valid"])
        expected = rate * a.duration
        share = valid / expected if expected else float("nan")
        res["estimators"][name] = {"samples": len(win), "valid": valid, "expected": expected,
                                   "valid_share": share}
        print(f"  wrench/{name}: {len(win)} samples, {valid} valid of {expected:.0f} expected "
              f"({100 * share:.2f} %; SPEC ≥ 99 %)")
    status = [ln for t, ln in lines if t_ok <= t <= t_end and not ln.startswith("gatewayd demo")]
    ok_lines = sum(1 for ln in status if ln.startswith("ok"))
    res["status_lines"] = {"total": len(status), "ok": ok_lines}
    print(f"  demo status lines: {ok_lines} of {len(status)} read 'ok'")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
