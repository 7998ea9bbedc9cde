#!/usr/bin/env python3
"""End-to-end latency at the cycle rate, across processes, plus the daemon's CPU and RSS.

Three processes on one host, as in production minus the CAN wire:

    gatewayd sim ──udp_multicast (private 239.74.x.y group, random port)──▶ gatewayd run
    gatewayd run ──Zenoh tcp/127.0.0.1:<free port>──▶ this process (subscriber)

``gatewayd sim`` emulates the config's drives and produces SYNC at the cycle rate (1 kHz for
arm7); ``gatewayd run`` is the daemon, exactly as the systemd unit runs it. The config is a temp
copy of ``--config`` with every bus moved to udp_multicast and Zenoh moved to a free loopback
port (its directory holds symlinks to the source config's siblings, so relative paths such as
``robots/*.urdf`` still resolve).

Latency of a sample = subscriber receive wall time − the sample's ``t`` (the source time: kernel
receive timestamp of the newest TPDO frame of the cycle, in the daemon). So it covers the
daemon's python-can receive, dispatch, cycle, update, estimators, encode and the Zenoh hop, but
not the CAN wire. Both clocks are the same host clock. Subscriber callbacks only append
``(time.time_ns(), payload bytes)``; decoding happens after the window.

Keys: ``joints`` and ``wrench/<name>`` for every estimator in the config (``--keys`` overrides;
SPEC's latency target is for the wrench stream: p50 ≤ 0.4 ms, p99 ≤ 1.5 ms). Also reported: the
daemon's CPU (% of one core, /proc/<pid>/stat utime+stime over the window), its RSS at the start
and end of the window (/proc/<pid>/status VmRSS) with its open descriptors and threads, the
simulator's and this process's CPU, and the daemon's own cycle counters (health stream) over
the window. Benchmarks print; they never
assert.

    .venv/bin/python bench/latency.py [--duration 20] [--warmup 3] [--config config/arm7.yaml]
                                      [--keys joints,wrench/kf] [--json FILE]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import resource
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "config" / "arm7.yaml"
TARGET_P50_MS, TARGET_P99_MS = 0.4, 1.5


# --------------------------------------------------------------------------------------------
# processes and /proc
# --------------------------------------------------------------------------------------------

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


from gatewayd.realtime import die_with_parent as _die_with_parent  # noqa: E402


def subscriber_config(endpoint: str, *, retry: bool = False):
    """The benchmarks' Zenoh subscriber: a peer that connects to ``endpoint`` only (no listen,
    no scouting); ``retry`` keeps trying until the peer there listens."""
    import zenoh
    zc = zenoh.Config()
    zc.insert_json5("mode", '"peer"')
    zc.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if retry:
        zc.insert_json5("connect/timeout_ms", "-1")
    zc.insert_json5("listen/endpoints", "[]")
    zc.insert_json5("scouting/multicast/enabled", "false")
    return zc


def set_fifo(prio: int | None) -> str | None:
    """SCHED_FIFO for the calling thread (threads it creates later inherit it); None: leave."""
    if prio is None:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        return None
    except (OSError, AttributeError) as e:
        return f"SCHED_FIFO {prio} refused: {e}"


class Child:
    """A gatewayd subprocess in its own session, output to a log file, stopped with SIGTERM."""

    def __init__(self, name: str, args: list[str], log: Path, fifo: int | None = None):
        self.name = name
        self.log_path = log
        self._log = open(log, "wb")

        def pre() -> None:
            _die_with_parent()
            set_fifo(fifo)
        self.p = subprocess.Popen([sys.executable, "-m", "gatewayd.cli", *args], cwd=ROOT,
                                  stdout=self._log, stderr=subprocess.STDOUT,
                                  start_new_session=True, preexec_fn=pre)
        self.pid = self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def stop(self, timeout: float = 5.0) -> int | None:
        if self.p.poll() is None:
            try:
                self.p.send_signal(signal.SIGTERM)
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(2.0)
        self._log.close()
        return self.p.returncode

    def tail(self, n: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""


_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def cpu_times(pid: int) -> tuple[float, float] | None:
    """(utime, stime) of a process (all its threads), seconds."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()        # after "pid (comm) "
    return int(fields[11]) / _TCK, int(fields[12]) / _TCK  # fields 14 and 15 of stat(5)


def ctx_switches(pid: int) -> int | None:
    """Voluntary + involuntary context switches of all threads of a process."""
    total = 0
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            for line in (task / "status").read_text().splitlines():
                if line.startswith(("voluntary_ctxt_switches:", "nonvoluntary_ctxt_switches:")):
                    total += int(line.split()[1])
    except OSError:
        return None
    return total


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def fds_threads(pid: int) -> tuple[int | None, int | None]:
    """(open file descriptors, threads) of a process, from /proc (a leak shows as growth)."""
    try:
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        fds = None
    threads = None
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("Threads:"):
                threads = int(line.split()[1])
    except OSError:
        pass
    return fds, threads


def machine_cpu() -> tuple[float, float] | None:
    """(busy, total) jiffies of all CPUs, from /proc/stat."""
    try:
        v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    except (OSError, ValueError, IndexError):
        return None
    idle = v[3] + (v[4] if len(v) > 4 else 0)          # idle + iowait
    return float(sum(v) - idle), float(sum(v))


def loadavg() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "n/a"


def self_cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# --------------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------------

def derive_config(src: Path, tmp: Path, zport: int, *, realtime_priority: int | None = None,
                  cpu_affinity: list[int] | None = None, add_estimators: list[str] | None = None,
                  ros2: bool | None = None) -> tuple[Path, list[str], dict]:
    """Temp copy of ``src``: every bus on its own udp_multicast group/port, Zenoh on ``zport``
    (and optionally the daemon's ``runtime`` scheduling keys, extra estimators given as
    ``TYPE[:NAME]`` with default parameters, and ``publish.ros2.enabled``). Returns the path, the
    matching ``--bus`` overrides, and the raw config data."""
    import yaml
    data = yaml.safe_load(src.read_text())
    for spec in add_estimators or []:
        etype, _, ename = spec.partition(":")
        ests = data.get("estimators") or []
        ename = ename or etype
        if any(e.get("name") == ename for e in ests):
            print(f"note: {src.name} already has an estimator named {ename!r}; not adding {spec}",
                  file=sys.stderr)
            continue
        data["estimators"] = ests + [{"name": ename, "type": etype}]
    if realtime_priority is not None:
        data.setdefault("runtime", {})["realtime_priority"] = realtime_priority
    if cpu_affinity is not None:
        data.setdefault("runtime", {})["cpu_affinity"] = cpu_affinity
    if ros2 is not None:
        pub = data.get("publish") or {}
        pub["ros2"] = {**(pub.get("ros2") or {}), "enabled": bool(ros2)}
        data["publish"] = pub
    overrides = []
    for name, bus in (data.get("buses") or {}).items():
        group = f"239.74.{random.randint(1, 254)}.{random.randint(1, 254)}"
        port = random.randint(20000, 60000)
        bus.clear()
        bus.update({"interface": "udp_multicast", "channel": group, "options": {"port": port}})
        overrides.append(f"{name}=udp_multicast:{group}")
    data.setdefault("zenoh", {})["listen"] = [f"tcp/127.0.0.1:{zport}"]
    # relative paths in the config (URDF, zenoh config_file, calibration) resolve from its dir
    for entry in src.resolve().parent.iterdir():
        if entry.name != src.name and not entry.name.startswith(".") and entry.name != "__pycache__":
            try:
                (tmp / entry.name).symlink_to(entry)
            except OSError:
                pass
    path = tmp / f"bench-{src.stem}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path, overrides, data


def encoding_for(settings, key: str) -> str:
    from gatewayd import codec
    kind = key.split("/")[0]
    if settings.encoding_of(kind) == "json":
        return codec.JSON_ENCODING
    return codec.encoding_string(kind)


# --------------------------------------------------------------------------------------------
# statistics
# --------------------------------------------------------------------------------------------

def _t_ns(t: float) -> int:
    s = math.floor(t)
    return s * 1_000_000_000 + round((t - s) * 1e9)


def analyse(samples: list[tuple[int, bytes]], encoding: str, window_s: float) -> dict:
    import numpy as np

    from gatewayd import codec
    lat_ms, lat_all, valid, seqs, errors = [], [], 0, [], 0
    for rx_ns, payload in samples:
        try:
            d = codec.decode(encoding, payload)
        except codec.DecodeError:
            errors += 1
            continue
        t = d.get("t")
        if t is None or not math.isfinite(t):
            continue
        ms = (rx_ns - _t_ns(t)) / 1e6
        lat_all.append(ms)
        if d.get("valid"):
            valid += 1
            lat_ms.append(ms)
        if "seq" in d:
            seqs.append(d["seq"])
    n = len(samples)
    out = {"samples": n, "rate_hz": n / window_s if window_s > 0 else 0.0,
           "valid_fraction": valid / n if n else 0.0, "decode_errors": errors}
    if seqs:
        gaps = 0
        for a, b in zip(seqs, seqs[1:]):
            d = (b - a) % (1 << 32)
            if d > 1:
                gaps += d - 1
        out["lost"] = gaps
        out["lost_fraction"] = gaps / (gaps + n) if n else 0.0
    for name, arr in (("valid", lat_ms), ("all", lat_all)):
        if arr:
            a = np.asarray(arr)
            out[name] = {"p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
                         "p99_ms": float(np.percentile(a, 99)), "p999_ms": float(np.percentile(a, 99.9)),
                         "max_ms": float(a.max()), "min_ms": float(a.min()), "mean_ms": float(a.mean()),
                         "over_1ms": float((a > 1.0).mean())}
    return out


# --------------------------------------------------------------------------------------------
# main
# --------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(DEFAULT_CONFIG), help="daemon config (default arm7)")
    ap.add_argument("--duration", type=float, default=20.0, help="measurement window, s (default 20)")
    ap.add_argument("--warmup", type=float, default=3.0, help="discarded after the first valid sample, s")
    ap.add_argument("--keys", default=None,
                    help="comma-separated keys under the prefix (default: joints + wrench/<name> "
                         "of every estimator)")
    ap.add_argument("--startup-timeout", type=float, default=45.0, help="s to wait for the first sample")
    ap.add_argument("--realtime-priority", type=int, default=None, metavar="PRIO",
                    help="set runtime.realtime_priority (SCHED_FIFO) for the daemon in the temp config")
    ap.add_argument("--add-estimator", action="append", default=[], metavar="TYPE[:NAME]",
                    help="add an estimator with default parameters to the temp config (repeatable), "
                         "e.g. kalman:kf, so that its wrench/<NAME> stream is measured")
    ap.add_argument("--rt-all", type=int, default=None, metavar="PRIO",
                    help="SCHED_FIFO PRIO for the simulator and this subscriber too (and the daemon, "
                         "unless --realtime-priority is given): shields the measurement from other "
                         "load on a shared machine")
    ap.add_argument("--cpu-affinity", default=None, metavar="CPUS",
                    help="set runtime.cpu_affinity for the daemon, e.g. 1 or 0,1")
    ap.add_argument("--ros2", choices=("on", "off"), default=None,
                    help="set publish.ros2.enabled in the temp config (the rmw_zenoh mirror: "
                         "WrenchStamped and JointState samples beside the native ones)")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    ap.add_argument("--keep", action="store_true", help="keep the temp directory (config, logs)")
    args = ap.parse_args(argv)

    from gatewayd.settings import load_settings
    from gatewayd.yamlconf import ConfigError
    src_cfg = Path(args.config).resolve()
    try:
        load_settings(src_cfg)                           # validate the source config first
    except (ConfigError, OSError) as e:
        print(f"{args.config}: {e}", file=sys.stderr)
        return 2

    tmpdir = tempfile.TemporaryDirectory(prefix="gatewayd-bench-")
    tmp = Path(tmpdir.name)
    zport = free_port()
    if args.rt_all is not None and args.realtime_priority is None:
        args.realtime_priority = args.rt_all
    affinity = ([int(c) for c in args.cpu_affinity.split(",")] if args.cpu_affinity else None)
    cfg, bus_overrides, _ = derive_config(src_cfg, tmp, zport, realtime_priority=args.realtime_priority,
                                          cpu_affinity=affinity, add_estimators=args.add_estimator,
                                          ros2=None if args.ros2 is None else args.ros2 == "on")
    try:
        base = load_settings(cfg)                        # what the daemon will run
    except ConfigError as e:
        print(f"derived config is invalid:\n{e}", file=sys.stderr)
        tmpdir.cleanup()
        return 2
    prefix = base.prefix
    keys = ([k.strip() for k in args.keys.split(",") if k.strip()] if args.keys else
            ["joints"] + [f"wrench/{e.name}" for e in base.estimators])
    endpoint = f"tcp/127.0.0.1:{zport}"
    bus_args = [a for o in bus_overrides for a in ("--bus", o)]

    # SIGTERM to the benchmark: unwind through finally (children are stopped there)
    def _term(*_):
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, _term)

    children: list[Child] = []
    session = None
    subs = []
    interrupted = False
    result: dict = {}
    try:
        # children first, before any Zenoh session exists in this process (fork safety)
        daemon = Child("daemon", ["run", "-c", str(cfg), *bus_args, "--listen", endpoint],
                       tmp / "daemon.log")
        children.append(daemon)
        sim_limit = args.startup_timeout + args.warmup + args.duration + 30
        sim = Child("sim", ["sim", "-c", str(cfg), *bus_args, "--connect", endpoint,
                            "--duration", f"{sim_limit:.0f}"], tmp / "sim.log", fifo=args.rt_all)
        children.append(sim)

        import zenoh
        rt_note = set_fifo(args.rt_all)        # before zenoh.open: its threads inherit it
        if rt_note:
            print(f"note: {rt_note}", file=sys.stderr)
        _wait_listening(zport, args.startup_timeout, daemon)
        session = zenoh.open(subscriber_config(endpoint))
        buffers: dict[str, list] = {}
        for k in keys + ["health"]:
            buf: list = []
            buffers[k] = buf
            subs.append(session.declare_subscriber(
                f"{prefix}/{k}",
                lambda s, _a=buf.append, _now=time.time_ns: _a((_now(), s.payload.to_bytes()))))

        # wait for the first valid joints (or first-key) sample, then warm up
        first_key = "joints" if "joints" in keys else keys[0]
        enc_first = encoding_for(base, first_key)
        deadline = time.monotonic() + args.startup_timeout
        started = False
        from gatewayd import codec
        while time.monotonic() < deadline and not started:
            for c in children:
                if not c.alive():
                    raise RuntimeError(f"{c.name} exited (rc {c.p.returncode}):\n{c.tail()}")
            for _, payload in buffers[first_key][-5:]:
                try:
                    if codec.decode(enc_first, payload).get("valid"):
                        started = True
                except codec.DecodeError:
                    pass
            time.sleep(0.1)
        if not started:
            raise RuntimeError(f"no valid {prefix}/{first_key} sample within {args.startup_timeout:g} s\n"
                               f"daemon log:\n{daemon.tail()}\nsim log:\n{sim.tail()}")
        time.sleep(args.warmup)

        # measurement window
        n0 = {k: len(b) for k, b in buffers.items()}
        c0 = {c.name: cpu_times(c.pid) for c in children}
        x0 = ctx_switches(daemon.pid)
        r0 = rss_kb(daemon.pid)
        ft0 = fds_threads(daemon.pid)
        s0 = self_cpu_seconds()
        m0, la0 = machine_cpu(), loadavg()
        t0 = time.monotonic()
        end = t0 + args.duration
        try:
            while time.monotonic() < end:
                time.sleep(min(0.25, max(0.0, end - time.monotonic())))
                dead = [c for c in children if not c.alive()]
                if dead:
                    raise RuntimeError(f"{dead[0].name} exited during the window (rc "
                                       f"{dead[0].p.returncode}):\n{dead[0].tail()}")
        except KeyboardInterrupt:
            interrupted = True
        t1 = time.monotonic()
        n1 = {k: len(b) for k, b in buffers.items()}
        c1 = {c.name: cpu_times(c.pid) for c in children}
        x1 = ctx_switches(daemon.pid)
        r1 = rss_kb(daemon.pid)
        ft1 = fds_threads(daemon.pid)
        s1 = self_cpu_seconds()
        m1, la1 = machine_cpu(), loadavg()
        if args.rt_all is not None:
            try:                                # analysis at normal priority
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass
        window = t1 - t0

        # stop receiving before analysing (the callbacks keep appending otherwise)
        for s in subs:
            try:
                s.undeclare()
            except Exception:
                pass
        subs.clear()

        per_key = {}
        for k in keys:
            per_key[k] = analyse(buffers[k][n0[k]:n1[k]], encoding_for(base, k), window)
        health = _health_delta(buffers["health"], n0["health"], n1["health"])

        def pct(name, part=None):
            a, b = c0.get(name), c1.get(name)
            if a is None or b is None:
                return None
            if part is None:
                return 100.0 * (sum(b) - sum(a)) / window
            return 100.0 * (b[part] - a[part]) / window
        result = {"config": str(src_cfg), "added_estimators": args.add_estimator, "ros2": args.ros2,
                  "window_s": window,
                  "nominal_rate_hz": base.cycle.rate_hz, "interrupted": interrupted,
                  "daemon_sched": _sched_of(daemon.pid), "sim_sched": _sched_of(sim.pid),
                  "bench_sched": _sched_of(os.getpid()), "daemon_log_warnings": _warnings(daemon),
                  "keys": per_key, "daemon_cpu_pct": pct("daemon"),
                  "daemon_cpu_user_pct": pct("daemon", 0), "daemon_cpu_sys_pct": pct("daemon", 1),
                  "daemon_ctx_switches_per_s": None if x0 is None or x1 is None else (x1 - x0) / window,
                  "sim_cpu_pct": pct("sim"),
                  "bench_cpu_pct": 100.0 * (s1 - s0) / window,
                  "machine_busy_pct": (None if m0 is None or m1 is None or m1[1] == m0[1] else
                                       100.0 * (m1[0] - m0[0]) / (m1[1] - m0[1])),
                  "loadavg": [la0, la1],
                  "daemon_rss_kb": {"start": r0, "end": r1,
                                    "growth": None if r0 is None or r1 is None else r1 - r0},
                  "daemon_fds": {"start": ft0[0], "end": ft1[0]},
                  "daemon_threads": {"start": ft0[1], "end": ft1[1]},
                  "health": health, "cpus": os.cpu_count()}
        _report(result, prefix)
        if args.json:
            Path(args.json).write_text(json.dumps({"summary": _summary(result), **result}, indent=2))
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except RuntimeError as e:
        print(f"latency benchmark failed: {e}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        for s in subs:
            try:
                s.undeclare()
            except Exception:
                pass
        if session is not None:
            t = threading.Thread(target=session.close, daemon=True)
            t.start()
            t.join(2.0)
        for c in reversed(children):          # sim first, then the daemon
            rc = c.stop()
            if rc not in (0, None, -signal.SIGTERM):
                print(f"note: {c.name} exited with rc {rc}; last log lines:\n{c.tail()}",
                      file=sys.stderr)
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
            tmpdir._finalizer.detach()        # noqa: SLF001 - keep the directory
        else:
            tmpdir.cleanup()
    return 130 if interrupted else 0


def _sched_of(pid: int) -> str:
    """Scheduling policy/priority of the daemon's threads (e.g. "SCHED_OTHER" or "SCHED_FIFO 50")."""
    names = {getattr(os, n): n for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH",
                                         "SCHED_IDLE") if hasattr(os, n)}
    seen = set()
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            tid = int(task.name)
            pol = os.sched_getscheduler(tid)
            prio = os.sched_getparam(tid).sched_priority
            seen.add(names.get(pol, str(pol)) + (f" {prio}" if prio else ""))
    except (OSError, ValueError):
        pass
    return ", ".join(sorted(seen)) or "n/a"


def _warnings(c: Child) -> list[str]:
    try:
        return [ln for ln in c.log_path.read_text(errors="replace").splitlines()
                if ln.startswith(("WARNING", "ERROR", "CRITICAL"))][:20]
    except OSError:
        return []


def _cpu_per_cycle_us(r: dict) -> float | None:
    h, cpu = r.get("health"), r.get("daemon_cpu_pct")
    if not h or not h.get("cycles") or cpu is None:
        return None
    return cpu / 100.0 * r["window_s"] / h["cycles"] * 1e6


def _summary(r: dict) -> list[dict]:
    """Rows for bench/run_all.py: metric, value, unit, target, met."""
    def row(metric, value, unit, target=None, met=None):
        return {"metric": metric, "value": value, "unit": unit, "target": target, "met": met}
    rows = []
    for k, v in r["keys"].items():
        lat = v.get("all")
        if lat is None:
            rows.append(row(f"{k}: samples", v["samples"], ""))
            continue
        spec = k.startswith("wrench/")
        rows += [row(f"{k} latency p50", lat["p50_ms"], "ms", f"≤ {TARGET_P50_MS}" if spec else None,
                     lat["p50_ms"] <= TARGET_P50_MS if spec else None),
                 row(f"{k} latency p99", lat["p99_ms"], "ms", f"≤ {TARGET_P99_MS}" if spec else None,
                     lat["p99_ms"] <= TARGET_P99_MS if spec else None),
                 row(f"{k} latency max", lat["max_ms"], "ms"),
                 row(f"{k} rate / valid", v["rate_hz"], f"Hz, {100 * v['valid_fraction']:.1f} % valid")]
    cpu = r["daemon_cpu_pct"]
    h = r.get("health") or {}
    nominal = bool(h.get("cycles")) and h["cycles"] / r["window_s"] >= 0.95 * r["nominal_rate_hz"]
    rows.append(row("daemon CPU", cpu, "% of a core", "≤ 35 (whole daemon, all estimators)",
                    None if cpu is None or not nominal else cpu <= 35))
    per = _cpu_per_cycle_us(r)
    rows.append(row("daemon CPU per cycle", per, f"µs ({h.get('cycles', 0) / r['window_s']:.0f} Hz run)"))
    g = r["daemon_rss_kb"]["growth"]
    rows.append(row(f"daemon RSS growth over {r['window_s']:.0f} s", None if g is None else g / 1024,
                    "MiB", "< 2 MB over 10 min"))
    rows.append(row("machine busy (all CPUs)", r["machine_busy_pct"], "%"))
    return rows


def _wait_listening(port: int, timeout: float, daemon: Child) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not daemon.alive():
            raise RuntimeError(f"daemon exited (rc {daemon.p.returncode}):\n{daemon.tail()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"daemon not listening on port {port} after {timeout:g} s:\n{daemon.tail()}")


def _health_delta(buf: list, i0: int, i1: int) -> dict | None:
    """The daemon's cycle counters over the window, from its JSON health stream."""
    def at(i):
        for _, payload in reversed(buf[:max(i, 0)]):
            try:
                return json.loads(payload)
            except ValueError:
                continue
        return None
    a, b = at(i0), at(i1)
    if a is None or b is None:
        return None
    ca, cb = a.get("cycle", {}), b.get("cycle", {})
    out = {k: cb.get(k, 0) - ca.get(k, 0) for k in ("cycles", "missed", "idle", "errors")}
    out["state_end"] = b.get("state")
    ea, eb = a.get("estimators", {}) or {}, b.get("estimators", {}) or {}
    out["estimators"] = {n: {"step_us": e.get("step_us"),
                             "steps": e.get("steps", 0) - (ea.get(n, {}) or {}).get("steps", 0),
                             "invalid": e.get("invalid", 0) - (ea.get(n, {}) or {}).get("invalid", 0),
                             "errors": e.get("errors", 0) - (ea.get(n, {}) or {}).get("errors", 0)}
                         for n, e in eb.items()}
    return out


def _report(r: dict, prefix: str) -> None:
    added = f" + estimators {', '.join(r['added_estimators'])}" if r.get("added_estimators") else ""
    if r.get("ros2"):
        added += f", publish.ros2 {r['ros2']}"
    print(f"end-to-end latency — {Path(r['config']).name}{added}, window {r['window_s']:.1f} s"
          f"{' (interrupted)' if r['interrupted'] else ''}, {r['cpus']} CPUs; "
          f"latency = subscriber rx − sample t")
    print(f"{'key':22s} {'samples':>7s} {'rate Hz':>7s} {'valid':>6s} {'lost':>6s}  {'over':5s} "
          f"{'p50 ms':>7s} {'p90 ms':>7s} {'p99 ms':>7s} {'p99.9':>7s} {'max ms':>7s} {'>1ms':>6s}")
    for k, v in r["keys"].items():
        name = f"{prefix}/{k}"
        if not v["samples"]:
            print(f"{name:22s} no samples")
            continue
        lost = f"{100 * v.get('lost_fraction', 0):5.2f}%"
        head = f"{name:22s} {v['samples']:7d} {v['rate_hz']:7.1f} {100 * v['valid_fraction']:5.1f}% {lost}"
        for which in ("all", "valid"):
            lat = v.get(which)
            if lat is None:
                print(f"{head}  {which:5s} (none)")
            else:
                print(f"{head}  {which:5s} {lat['p50_ms']:7.3f} {lat['p90_ms']:7.3f} {lat['p99_ms']:7.3f} "
                      f"{lat['p999_ms']:7.3f} {lat['max_ms']:7.2f} {100 * lat['over_1ms']:5.2f}%")
            head = " " * len(head)
    for k, v in r["keys"].items():
        lat = v.get("all")
        if lat:
            ok = lat["p50_ms"] <= TARGET_P50_MS and lat["p99_ms"] <= TARGET_P99_MS
            note = "" if k.startswith("wrench/") else "  [SPEC's target is for wrench; for reference]"
            print(f"  {k} (all samples): p50 {lat['p50_ms']:.3f} ms (≤ {TARGET_P50_MS}), p99 "
                  f"{lat['p99_ms']:.3f} ms (≤ {TARGET_P99_MS}): {'met' if ok else 'NOT met'}{note}")
    if not any(k.startswith("wrench/") for k in r["keys"]):
        print("  (no wrench key: the config has no estimators; joints is the whole cycle path "
              "minus estimation)")
    print(f"scheduling: daemon threads {r['daemon_sched']}; sim {r['sim_sched']}; "
          f"subscriber {r['bench_sched']}")
    for w in r["daemon_log_warnings"]:
        print(f"  daemon log: {w}")
    rss = r["daemon_rss_kb"]
    fmt = lambda x: "n/a" if x is None else f"{x:.1f}"   # noqa: E731
    print(f"daemon CPU {fmt(r['daemon_cpu_pct'])} % of one core (user {fmt(r['daemon_cpu_user_pct'])}, "
          f"sys {fmt(r['daemon_cpu_sys_pct'])}; {fmt(r['daemon_ctx_switches_per_s'])} context "
          f"switches/s; SPEC whole-daemon budget ≤ 35 %)")
    print(f"other CPU: sim {fmt(r['sim_cpu_pct'])} %, this subscriber {fmt(r['bench_cpu_pct'])} % "
          f"(all on {r['cpus']} CPUs); whole machine {fmt(r['machine_busy_pct'])} % busy of all CPUs, "
          f"load average {r['loadavg'][0]} → {r['loadavg'][1]}")
    mine = sum(x or 0 for x in (r["daemon_cpu_pct"], r["sim_cpu_pct"], r["bench_cpu_pct"]))
    if r["machine_busy_pct"] is not None:
        others = r["machine_busy_pct"] * r["cpus"] - mine
        print(f"  other processes on the machine: ≈ {max(others, 0):.0f} % of one core"
              f"{'  (noisy: figures above are pessimistic)' if others > 30 else ''}")
    if rss["start"] is not None and rss["end"] is not None:
        print(f"daemon RSS {rss['start'] / 1024:.1f} → {rss['end'] / 1024:.1f} MiB "
              f"(growth {rss['growth'] / 1024:+.2f} MiB over {r['window_s']:.0f} s; SPEC: < 2 MB over 10 min)")
    fds, thr = r.get("daemon_fds", {}), r.get("daemon_threads", {})
    if fds.get("start") is not None and thr.get("start") is not None:
        print(f"daemon open fds {fds['start']} → {fds['end']}, threads {thr['start']} → {thr['end']}")
    h = r["health"]
    per = _cpu_per_cycle_us(r)
    if per is not None:
        rate = h["cycles"] / r["window_s"]
        print(f"daemon CPU per cycle {per:.0f} µs → {per * r['nominal_rate_hz'] / 1e4:.1f} % of a core "
              f"at the nominal {r['nominal_rate_hz']:g} Hz"
              f"{'' if rate >= 0.95 * r['nominal_rate_hz'] else f'  (the simulator only reached {rate:.0f} Hz: the machine is overloaded)'}")
    if h:
        print(f"daemon cycles in window: {h['cycles']} ({h['cycles'] / r['window_s']:.1f} Hz), "
              f"missed {h['missed']}, idle {h['idle']}, errors {h['errors']}; state {h['state_end']}")
        for n, e in h.get("estimators", {}).items():
            su = e.get("step_us")
            print(f"  estimator {n}: step {'n/a' if su is None else f'{su:.0f} µs'} (daemon's moving "
                  f"average), {e['steps']} steps, {e['invalid']} invalid, {e['errors']} errors")


if __name__ == "__main__":
    sys.exit(main())
