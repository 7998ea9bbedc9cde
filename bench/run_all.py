#!/usr/bin/env python3
"""Run every benchmark (short settings by default) and print one summary table (`make bench`).

Each benchmark is a script in this directory run as its own process (so one's CPU pinning or
subprocesses never affect another), with ``--json FILE``; the script writes a ``summary`` list
of rows ``{"metric", "value", "unit", "target", "met"}`` there and prints its own detailed
report to stdout, which is passed through. Benchmarks print; they never assert: the exit status
is non-zero only if a script failed to run.

Adding a benchmark (e.g. an estimator step benchmark): append a :class:`Bench` to ``BENCHES``
(or call :func:`register` from a module listed in ``EXTRA_MODULES``); the script must accept
``--json FILE`` and write the ``summary`` rows.

    .venv/bin/python bench/run_all.py [--only decode,latency] [--latency-duration 15]
                                      [--decode-reps 9] [--config CONFIG] [--out DIR]
                                      [--latency-args '--add-estimator kalman:kf']
"""
from __future__ import annotations

import argparse
import importlib
import json
import shlex
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


@dataclass
class Bench:
    name: str
    script: str                                   # path relative to bench/
    args: Callable[[argparse.Namespace], list[str]] = field(default=lambda a: [])
    timeout_s: float = 600.0


BENCHES: list[Bench] = [
    Bench("decode", "decode.py", lambda a: ["--reps", str(a.decode_reps)], timeout_s=300),
    Bench("latency", "latency.py",
          lambda a: ["--duration", str(a.latency_duration)]
          + (["--config", a.config] if a.config else []) + shlex.split(a.latency_args or ""),
          timeout_s=300),
    # Kalman vs momentum observer on simulated arm7 data (SPEC §6 accuracy, step and
    # discretization timing); --quick ≈ 1 min; --no-write keeps config/arm7_estimators.generated.yaml
    Bench("kalman_vs_gmo", "kalman_vs_gmo.py", lambda a: ["--quick", "--no-write"], timeout_s=600),
    Bench("fbg", "fbg.py", lambda a: ["--quick"], timeout_s=600),   # FBG tip force + shape (≈ 30 s)
    Bench("soft_arm", "soft_arm.py", lambda a: ["--quick"], timeout_s=600),   # quasi-static (≈ 1.5 min)
    Bench("estimator_step", "estimator_step.py", lambda a: [], timeout_s=600),  # Kalman/GMO step, expm ratio
]

#: modules (importable from bench/) that call register() to add benchmarks
EXTRA_MODULES: list[str] = []


def register(b: Bench) -> None:
    if any(x.name == b.name for x in BENCHES):
        raise ValueError(f"benchmark {b.name!r} registered twice")
    BENCHES.append(b)


def _fmt(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        if abs(v) >= 10000:
            return f"{v:,.0f}"
        if abs(v) >= 100:
            return f"{v:.1f}"
        return f"{v:.3g}" if abs(v) < 1 else f"{v:.2f}"
    return str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", help="comma-separated benchmark names")
    ap.add_argument("--latency-duration", type=float, default=15.0, help="s (default 15)")
    ap.add_argument("--decode-reps", type=int, default=9, help="repetitions (default 9)")
    ap.add_argument("--config", help="daemon config for the latency benchmark (default arm7)")
    ap.add_argument("--latency-args", metavar="ARGS",
                    help="extra arguments for latency.py, e.g. '--add-estimator kalman:kf --rt-all 50'")
    ap.add_argument("--out", help="directory for each benchmark's JSON (default: a temp dir)")
    args = ap.parse_args(argv)

    for mod in EXTRA_MODULES:
        sys.path.insert(0, str(HERE))
        importlib.import_module(mod)
    selected = BENCHES
    if args.only:
        names = {n.strip() for n in args.only.split(",") if n.strip()}
        unknown = names - {b.name for b in BENCHES}
        if unknown:
            print(f"unknown benchmark(s): {', '.join(sorted(unknown))}; "
                  f"have: {', '.join(b.name for b in BENCHES)}")
            return 2
        selected = [b for b in BENCHES if b.name in names]

    tmp = None
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="gatewayd-bench-")
        out = Path(tmp.name)

    results: list[tuple[Bench, str, float, list[dict]]] = []
    failed = 0
    for b in selected:
        js = out / f"{b.name}.json"
        cmd = [sys.executable, str(HERE / b.script), *b.args(args), "--json", str(js)]
        print(f"\n=== {b.name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.monotonic()
        try:
            rc = subprocess.run(cmd, cwd=ROOT, timeout=b.timeout_s).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
        except KeyboardInterrupt:
            print("interrupted")
            return 130
        dt = time.monotonic() - t0
        rows: list[dict] = []
        if rc == 0:
            try:
                rows = json.loads(js.read_text()).get("summary", [])
                status = "ok"
            except (OSError, ValueError) as e:
                status = f"no JSON ({e})"
                failed += 1
        else:
            status = f"failed (rc {rc})"
            failed += 1
        results.append((b, status, dt, rows))

    print("\n=== summary (targets: SPEC §6, on the 2-core development machine; "
          "figures are noisy on a shared machine)")
    w = max([len(f"{b.name}: {r['metric']}") for b, _, _, rows in results for r in rows] + [30])
    print(f"{'benchmark: metric':{w}s} {'value':>12s}  {'unit':22s} {'target':36s} verdict")
    for b, status, dt, rows in results:
        if status != "ok":
            print(f"{b.name + ': ' + status:{w}s}")
            continue
        for r in rows:
            met = r.get("met")
            verdict = "" if met is None else ("met" if met else "NOT met")
            print(f"{b.name + ': ' + r['metric']:{w}s} {_fmt(r.get('value')):>12s}  "
                  f"{r.get('unit') or '':22s} {r.get('target') or '':36s} {verdict}")
    print(f"({', '.join(f'{b.name} {dt:.0f} s' for b, _, dt, _ in results)})")
    if args.out:
        print(f"JSON results in {out}")
    if tmp is not None:
        tmp.cleanup()
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
