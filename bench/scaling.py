#!/usr/bin/env python3
"""How the daemon's cost grows: CPU per cycle and p99 latency against drives and estimators.

Two sweeps, each point one ``bench/latency.py`` run (``gatewayd sim`` → ``gatewayd run`` over
udp_multicast, a subscriber in this process) on a config generated from ``config/arm7.yaml``:

* **drives** 1, 7, 14, 28 — 7 CiA 402 drives per bus on 1–4 buses (the arm7 node list, one
  ``cia402`` source per bus), no estimators, the synthetic ``joints`` plant; the key is ``joints``.
* **estimators** 0–6 on the 7 arm7 drives — kf, gmo, gmo_weighted, then the same three again
  under other names; the key is the first estimator's wrench (``joints`` with none).

It prints one table per sweep (CPU per cycle in µs and % of a core at the nominal 1 kHz, the
key's p50/p99 over all samples and valid share, the simulator's CPU) and the cost added per
drive / per estimator between neighbouring points, so a cliff shows as a jump. Benchmarks print;
they never assert.

    .venv/bin/python bench/scaling.py [--duration 15] [--drives 1,7,14,28] [--estimators 0,1,2,3,4,5,6]
                                      [--json FILE]
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

import latency  # noqa: E402

BASE = ROOT / "config" / "arm7.yaml"
PER_BUS = 7


def drives_config(n: int) -> dict:
    """arm7 with ``n`` drives, 7 per bus, no estimators, the synthetic joints plant."""
    base = yaml.safe_load(BASE.read_text())
    nodes = base["sources"][0]["nodes"]
    template = {k: v for k, v in base["sources"][0].items() if k not in ("nodes", "name", "bus")}
    cfg = copy.deepcopy(base)
    cfg["buses"], cfg["sources"] = {}, []
    n_bus = math.ceil(n / PER_BUS)
    for b in range(n_bus):
        bus = f"can{b}"
        cfg["buses"][bus] = copy.deepcopy(base["buses"]["can0"])
        count = min(PER_BUS, n - b * PER_BUS)
        src = {"name": f"drives{b}", **copy.deepcopy(template), "bus": bus,
               "nodes": [{**nodes[k], "name": f"b{b}_{nodes[k]['name']}"} for k in range(count)]}
        cfg["sources"].append(src)
    cfg["cycle"]["sync_bus"] = "can0"
    cfg["estimators"] = []
    cfg["sim"] = {"plant": "joints", "params": {"joints": n}}
    return cfg


def estimators_config(k: int) -> dict:
    """arm7 with its first ``k`` of (kf, gmo, gmo_weighted, kf2, gmo2, gmo_weighted2)."""
    base = yaml.safe_load(BASE.read_text())
    ests = base["estimators"]
    more = [{**copy.deepcopy(e), "name": f"{e['name']}2"} for e in ests]
    cfg = copy.deepcopy(base)
    cfg["estimators"] = (ests + more)[:k]
    return cfg


def run_point(cfg: dict, key: str, duration: float, tmp: Path, tag: str) -> dict:
    path = tmp / f"{tag}.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    out = tmp / f"{tag}.json"
    # each point in a fresh interpreter (no scheduling or Zenoh state carried between points)
    rc = subprocess.run([sys.executable, str(HERE / "latency.py"), "--config", str(path),
                         "--duration", str(duration), "--warmup", "2", "--keys", key,
                         "--json", str(out)]).returncode
    if rc != 0 or not out.exists():
        return {"error": f"latency.py exited {rc}"}
    r = json.loads(out.read_text())
    k = r["keys"].get(key, {})
    allk = k.get("all", {})
    return {"cpu_pct": r["daemon_cpu_pct"], "cpu_us_per_cycle": latency._cpu_per_cycle_us(r),
            "p50_ms": allk.get("p50_ms"), "p99_ms": allk.get("p99_ms"),
            "valid": k.get("valid_fraction"), "sim_cpu_pct": r["sim_cpu_pct"],
            "loadavg": r["loadavg"], "key": key}


def _f(v: float | None, w: int, q: int) -> str:
    return f"{v:>{w}.{q}f}" if v is not None else f"{'–':>{w}}"


def table(title: str, unit: str, points: dict[int, dict]) -> list[str]:
    lines = [f"{title}", f"{unit:>10} {'µs/cycle':>9} {'% core':>7} {'Δµs/' + unit[:-1]:>10} "
             f"{'p50 ms':>7} {'p99 ms':>7} {'valid':>7} {'sim %':>6}  key"]
    prev = None
    for n, p in sorted(points.items()):
        if "error" in p:
            lines.append(f"{n:>10} {p['error']}")
            continue
        us = p["cpu_us_per_cycle"]
        d = "" if prev is None or us is None or prev[1] is None or n == prev[0] else \
            f"{(us - prev[1]) / (n - prev[0]):.0f}"
        lines.append(f"{n:>10} {_f(us, 9, 0)} {_f(p['cpu_pct'], 7, 1)} {d:>10} {_f(p['p50_ms'], 7, 3)} "
                     f"{_f(p['p99_ms'], 7, 3)} {_f(100 * p['valid'] if p['valid'] is not None else None, 6, 1)}% "
                     f"{_f(p['sim_cpu_pct'], 6, 0)}  {p['key']}")
        prev = (n, us)
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=15.0, help="window per point, s (default 15)")
    ap.add_argument("--drives", default="1,7,14,28")
    ap.add_argument("--estimators", default="0,1,2,3,4,5,6")
    ap.add_argument("--json", metavar="FILE")
    a = ap.parse_args(argv)
    drives = [int(x) for x in a.drives.split(",") if x]
    ests = [int(x) for x in a.estimators.split(",") if x]
    res: dict[str, dict[int, dict]] = {"drives": {}, "estimators": {}}
    names = ["kf", "gmo", "gmo_weighted", "kf2", "gmo2", "gmo_weighted2"]
    with tempfile.TemporaryDirectory(prefix="gatewayd-scaling-") as d:
        tmp = Path(d)
        for n in drives:
            print(f"--- drives {n}", flush=True)
            res["drives"][n] = run_point(drives_config(n), "joints", a.duration, tmp, f"drives{n}")
        for k in ests:
            print(f"--- estimators {k}", flush=True)
            key = f"wrench/{names[0]}" if k else "joints"
            res["estimators"][k] = run_point(estimators_config(k), key, a.duration, tmp, f"est{k}")
    print()
    for line in table("daemon cost vs drives (7 per bus, no estimators)", "drives", res["drives"]):
        print(line)
    print()
    for line in table("daemon cost vs estimators (7 drives; key: the first estimator's wrench)",
                      "estimators", res["estimators"]):
        print(line)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
