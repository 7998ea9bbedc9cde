"""The ``gatewayd`` command line (SPEC §3)."""
from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import threading
import time
from typing import Any
from importlib.resources import files
from pathlib import Path

from . import __version__

SETUPS = ("arm7", "soft_arm", "fbg_tendon")


def setup_path(name: str) -> Path:
    """The shipped reference config of a setup (package data)."""
    return Path(str(files("gatewayd.setups") / f"{name}.yaml"))


def _zenoh_opts(sub: bool = False) -> argparse.ArgumentParser:
    """Global options, accepted before and after the command (after wins)."""
    p = argparse.ArgumentParser(add_help=False, argument_default=argparse.SUPPRESS if sub else None)
    g = p.add_argument_group("Zenoh")
    g.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="Zenoh listen endpoint (repeatable); overrides the config")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh connect endpoint (repeatable); overrides the config")
    g.add_argument("--zenoh-config", metavar="FILE",
                   help="sim, echo: this tool's own Zenoh JSON5 (its TLS identity, mode and "
                        "endpoints) instead of the daemon's settings, e.g. config/zenoh-operator.json5")
    p.add_argument("--bus", action="append", metavar="NAME=IFACE[:CHANNEL]",
                   help="override a configured bus, e.g. can0=socketcan:vcan0 or "
                        "can0=udp_multicast:239.74.163.2")
    p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS if sub else 0,
                   help="more log output")
    return p


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="gatewayd", parents=[_zenoh_opts()],
                                 description="Hardware gateway daemon for force-sensitive robots")
    ap.add_argument("--version", action="version", version=f"gatewayd {__version__}")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")
    z = _zenoh_opts(sub=True)

    p = sub.add_parser("run", parents=[z], help="run the daemon (what the systemd unit runs)")
    p.add_argument("-c", "--config", required=True)
    p.add_argument("--record", metavar="LOG", help="record every received CAN frame (.log/.asc/.blf)")

    p = sub.add_parser("check-config", parents=[z], help="validate config files and exit (0 ok, 2 invalid)")
    p.add_argument("configs", nargs="+", metavar="CONFIG")

    p = sub.add_parser("demo", parents=[z], help="daemon + simulator (a second process) over virtual CAN on loopback")
    p.add_argument("setup", nargs="?", default="arm7", choices=SETUPS)
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("-c", "--config", help="use this config instead of the shipped one")

    p = sub.add_parser("sim", parents=[z], help="only the hardware emulators of CONFIG, on its transports")
    p.add_argument("-c", "--config", required=True)
    p.add_argument("--duration", type=float, default=None, metavar="S")

    p = sub.add_parser("echo", parents=[z], help="subscribe and print decoded samples")
    p.add_argument("keyexpr")
    p.add_argument("-n", "--count", type=int, default=None, help="stop after N samples")
    p.add_argument("--duration", type=float, default=None, metavar="S")
    p.add_argument("--verify", action="store_true",
                   help="print only samples whose provenance attachment names the daemon that "
                        "answers <prefix>/meta (others are counted on stderr)")

    p = sub.add_parser("replay", parents=[z], help="feed a CAN log (candump/.asc/.blf) through the drivers")
    p.add_argument("log")
    p.add_argument("-c", "--config", required=True)
    p.add_argument("--realtime", action="store_true", help="keep the log's timing (default: as fast as possible)")
    p.add_argument("--out", metavar="FILE.jsonl", help="write every published sample, decoded, as JSON lines")
    p.add_argument("--no-zenoh", action="store_true", help="do not open a Zenoh session")

    p = sub.add_parser("calibrate", parents=[z],
                       help="identify a momentum estimator's dynamic model and noise from free-motion CAN logs")
    p.add_argument("log", nargs="+", help="CAN log(s) of free motion (e.g. from `gatewayd run --record`)")
    p.add_argument("-c", "--config", required=True)
    p.add_argument("--estimator", help="name of the estimator to calibrate (default: the first)")
    p.add_argument("--no-identify", action="store_true",
                   help="keep the configured model (URDF, armature, friction); calibrate the noise only")
    p.add_argument("--refit-friction", action="store_true",
                   help="with --no-identify: still fit the eq. 15 friction (alone); identification fits it anyway")
    p.add_argument("-o", "--out", help="write the config fragment here (default: stdout)")

    p = sub.add_parser("fbg-calibrate", parents=[z],
                       help="FBG calibration: fibre radii (slots of known curvature) or stiffness (load experiments)")
    p.add_argument("what", choices=("radii", "stiffness"))
    p.add_argument("data", help="recorded data, JSON (see docs/estimators.md)")
    p.add_argument("-c", "--config", required=True)
    p.add_argument("-o", "--out", help="write the config fragment here (default: stdout)")
    return ap


def _logging(verbose: int) -> None:
    level = logging.WARNING - 10 * verbose
    logging.basicConfig(level=max(level, logging.DEBUG), stream=sys.stderr,
                        format="%(levelname)s %(name)s: %(message)s")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _logging(args.verbose + (1 if args.cmd in ("run",) else 0))
    return {"run": cmd_run, "check-config": cmd_check, "demo": cmd_demo, "sim": cmd_sim,
            "echo": cmd_echo, "replay": cmd_replay, "calibrate": cmd_calibrate, "fbg-calibrate": cmd_fbg_calibrate}[args.cmd](args)


def cmd_run(args) -> int:
    from .daemon import Daemon
    return Daemon(args.config, listen=args.listen, connect=args.connect, record=args.record,
                  bus_overrides=args.bus).run()


def cmd_check(args) -> int:
    """Validate, then build what a start builds short of opening devices (drivers, robot models,
    estimators): exit 0 means `run` starts."""
    from .runtime import Runtime
    from .settings import load_settings
    from .yamlconf import ConfigError
    bad = False
    for path in args.configs:
        try:
            s = load_settings(path)
            Runtime(s, session=None, live=False)      # opens nothing: no bus, no session
        except ConfigError as e:
            print(str(e))
            bad = True
            continue
        n_est = len(s.estimators)
        print(f"{path}: ok ({s.robot}: {len(s.sources)} source(s), {n_est} estimator(s), "
              f"{s.cycle.rate_hz:g} Hz)")
    return 2 if bad else 0


def _load_or_exit(path: str, bus_overrides: list[str] | None = None):
    from .settings import apply_bus_overrides, load_settings
    from .yamlconf import ConfigError
    try:
        return apply_bus_overrides(load_settings(path), bus_overrides)
    except ConfigError as e:
        print(str(e))
        raise SystemExit(2) from None


class _StopOn:
    """Stop on SIGINT/SIGTERM or after ``duration`` seconds."""

    def __init__(self, duration: float | None):
        self.event = threading.Event()
        self.deadline = None if duration is None else time.monotonic() + duration
        signal.signal(signal.SIGINT, lambda *_: self.event.set())
        signal.signal(signal.SIGTERM, lambda *_: self.event.set())

    def wait(self, timeout: float) -> bool:
        if self.deadline is not None:
            timeout = min(timeout, max(0.0, self.deadline - time.monotonic()))
        stopped = self.event.wait(timeout)
        return stopped or (self.deadline is not None and time.monotonic() >= self.deadline)


def _truth_publisher(session, settings):
    """Publishes the simulator's ground truth under ``<prefix>/sim/truth/...``."""
    from .simtruth import TruthPublisher
    return TruthPublisher(session, settings)


def _tool_zenoh(args, zs, config_dir: str, role: str):
    """The Zenoh config of a tool: its own ``--zenoh-config`` file, else derived from the
    daemon's settings (it connects to the daemon's listen endpoints)."""
    from .zenohio import build_config, tool_config
    try:
        if getattr(args, "zenoh_config", None):
            return tool_config(args.zenoh_config, listen=args.listen, connect=args.connect)
        return build_config(zs, listen=args.listen, connect=args.connect, config_dir=config_dir, role=role)
    except ValueError as e:
        print(f"gatewayd: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def cmd_sim(args) -> int:
    import zenoh

    from .runtime import default_bus_factory
    from .sim import Simulator
    from .zenohio import close_session
    s = _load_or_exit(args.config, args.bus)
    if s.sim is None:
        print(f"{s.path}:1: no `sim` section: nothing to emulate")
        return 2
    session = zenoh.open(_tool_zenoh(args, s.zenoh, s.config_dir, "sim"))
    truth = _truth_publisher(session, s)
    sim = Simulator(s, default_bus_factory, on_step=truth.on_step)
    stop = _StopOn(args.duration)
    sim.start()
    print(f"gatewayd sim: emulating {s.robot} ({', '.join(src.name for src in s.sources)}) "
          f"at {s.cycle.rate_hz:g} Hz", flush=True)
    while not stop.wait(0.2):
        pass
    sim.stop()
    truth.close()
    close_session(session)
    return 0


def demo_buses(settings, rng=None) -> list[str]:
    """``--bus`` overrides that move every CAN bus of ``settings`` to its own private
    udp_multicast group on loopback (239.74.x.y, drawn at random), for one demo's HIL pair."""
    import random
    rng = rng or random.SystemRandom()
    out, used = [], set()
    for name in settings.buses:
        while True:
            group = f"239.74.{rng.randrange(1, 255)}.{rng.randrange(1, 255)}"
            if group not in used:
                used.add(group)
                break
        out.append(f"{name}=udp_multicast:{group}")
    return out


def _spawn_sim(config: str, buses: list[str], args) -> Any:
    """``gatewayd sim`` for the demo, in its own interpreter: it dies with this process
    (PR_SET_PDEATHSIG) and connects to the demo daemon's Zenoh endpoints (retrying until the
    daemon listens). Started before this process opens its Zenoh session (SPEC §4: never fork
    after opening one)."""
    import subprocess

    from .realtime import die_with_parent
    cmd = [sys.executable, "-m", "gatewayd.cli", "sim", "-c", config]
    for b in buses:
        cmd += ["--bus", b]
    for ep in args.listen or []:
        cmd += ["--listen", ep]
    for ep in args.connect or []:
        cmd += ["--connect", ep]
    return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            preexec_fn=die_with_parent)


def cmd_demo(args) -> int:
    """The embedded default: the daemon in this process, the setup's simulator (emulators,
    plant, ground truth) in a second one, over the same virtual transports as the HIL pair
    (CAN on private udp_multicast groups on loopback). Two interpreters, because one cannot
    hold emulators, plant and daemon at 1 kHz; the user still types one command, and Ctrl-C
    (or ``--duration``) stops both."""
    import zenoh

    from .daemon import status_line
    from .runtime import Runtime
    from .zenohio import build_config, close_session
    config = args.config or str(setup_path(args.setup))
    s = _load_or_exit(config)
    if s.sim is None:
        print(f"{s.path}: no `sim` section: the demo needs a simulator")
        return 2
    buses = demo_buses(s)
    s = _load_or_exit(config, buses)
    from .yamlconf import ConfigError
    try:
        Runtime(s, session=None, live=False)         # refuse a config that cannot be built first
    except ConfigError as e:
        print(str(e))
        return 2
    sim = _spawn_sim(config, buses, args)      # before any Zenoh session: never fork after one
    try:
        session = zenoh.open(build_config(s.zenoh, listen=args.listen, connect=args.connect,
                                          config_dir=s.config_dir))
        rt = Runtime(s, session=session)
    except BaseException:
        sim.terminate()
        sim.wait(3.0)
        raise
    stop = _StopOn(args.duration)
    rt.start()
    if s.runtime.gc_freeze:                # as the daemon does: start-up objects out of the GC's way
        import gc
        gc.collect()
        gc.freeze()
    endpoints = args.listen or s.zenoh.listen or ["tcp/127.0.0.1:7447"]
    print(f"gatewayd demo {s.robot}: publishing on {s.prefix}/** at {', '.join(endpoints)}; "
          f"try: gatewayd echo '{s.prefix}/joints'  (Ctrl-C to stop)", flush=True)
    tty = sys.stdout.isatty()
    rc = 0
    try:
        while not stop.wait(0.5 if tty else 1.0):
            if sim.poll() is not None:
                print(f"\ngatewayd demo: the simulator exited ({sim.returncode})", flush=True)
                rc = 1
                break
            line = status_line(rt.health())
            if tty:
                print("\r\x1b[2K" + line[:os.get_terminal_size().columns - 1], end="", flush=True)
            else:
                print(line, flush=True)
    finally:
        if tty:
            print()
        final = status_line(rt.health())
        if sim.poll() is None:
            sim.terminate()
            try:
                sim.wait(3.0)
            except Exception:
                sim.kill()
        rt.stop()
        close_session(session)
    print(f"final: {final}", flush=True)
    return rc


def cmd_echo(args) -> int:
    import zenoh

    from . import codec
    from .settings import ZenohSettings
    from .zenohio import build_config, close_session
    if getattr(args, "zenoh_config", None):
        session = zenoh.open(_tool_zenoh(args, ZenohSettings(), ".", "client"))
    else:
        session = zenoh.open(build_config(ZenohSettings(), listen=None, connect=args.connect or
                                          (args.listen or ["tcp/127.0.0.1:7447"]), role="client"))
    sub = session.declare_subscriber(args.keyexpr, zenoh.handlers.FifoChannel(4096))
    verifier = _SourceCheck(session)
    stop = _StopOn(args.duration)
    n = 0
    out = sys.stdout
    try:
        while args.count is None or n < args.count:
            sample = sub.try_recv()
            if sample is None:
                if stop.wait(0.002):
                    break
                continue
            key = str(sample.key_expr)
            source = codec.provenance_of(sample.attachment)
            if args.verify and source != verifier.daemon_of(key):
                verifier.foreign(key, source)
                continue
            try:
                body = codec.decode(sample.encoding, sample.payload.to_bytes())
            except codec.DecodeError as e:
                body = {"error": str(e), "encoding": str(sample.encoding)}
            out.write(codec.encode_json({"key": key, **(body if isinstance(body, dict) else {"value": body}),
                                         "source": source}).decode() + "\n")
            out.flush()
            n += 1
    except BrokenPipeError:
        pass
    finally:
        sub.undeclare()
        close_session(session)
    return 0


class _SourceCheck:
    """``echo --verify``: the Zenoh id of the daemon behind each ``gatewayd/<robot>`` prefix,
    from its ``meta`` reply (asked at its first sample, again every second while no daemon has
    answered; samples seen meanwhile are dropped)."""

    RETRY_S = 1.0

    def __init__(self, session):
        self.session = session
        self.zid: dict[str, tuple[str | None, float]] = {}     # prefix → (zid, when asked)
        self.dropped = 0

    def daemon_of(self, key: str) -> str | None:
        prefix = "/".join(key.split("/")[:2])
        zid, asked = self.zid.get(prefix, (None, -math.inf))
        now = time.monotonic()
        if zid is None and now - asked >= self.RETRY_S:
            from . import codec
            for reply in self.session.get(f"{prefix}/meta", timeout=1.0):
                if reply.ok is not None:
                    try:
                        zid = codec.decode(reply.ok.encoding, reply.ok.payload.to_bytes()).get("zid")
                    except Exception:
                        zid = None
            if zid is None and asked == -math.inf:
                print(f"gatewayd echo: no meta from {prefix} yet: its samples are dropped until "
                      f"its daemon answers", file=sys.stderr)
            self.zid[prefix] = (zid, now)
        return zid or "?"

    def foreign(self, key: str, source: str | None) -> None:
        self.dropped += 1
        if self.dropped == 1 or self.dropped % 100 == 0:
            print(f"gatewayd echo: {self.dropped} sample(s) not from the daemon dropped (last: {key} "
                  f"from {source or 'a publisher without provenance'})", file=sys.stderr, flush=True)


def cmd_replay(args) -> int:
    from .replay import replay
    s = _load_or_exit(args.config, args.bus)
    return replay(s, args.log, realtime=args.realtime, out=args.out, zenoh_enabled=not args.no_zenoh,
                  listen=args.listen, connect=args.connect)


def cmd_calibrate(args) -> int:
    from .calibrate import cmd_calibrate as run
    s = _load_or_exit(args.config, args.bus)
    return run(s, args.log, args.estimator, args.out, refit=args.refit_friction, identify=not args.no_identify)


def cmd_fbg_calibrate(args) -> int:
    from .fbg_calibrate import cmd_fbg_calibrate as run
    return run(_load_or_exit(args.config, args.bus), args.what, args.data, args.out)


if __name__ == "__main__":
    sys.exit(main())
