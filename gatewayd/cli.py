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
    p.add_argument("--record", metavar="FILE",
                   help="record every source's raw input: FILE.mcap (CAN frames, serial replies, "
                        "interrogator scans), or for a CAN-only config a CAN log (.log/.asc/.blf/.csv/.trc)")

    p = sub.add_parser("check-config", parents=[z], help="validate config files and exit (0 ok, 2 invalid)")
    p.add_argument("configs", nargs="+", metavar="CONFIG")

    p = sub.add_parser("demo", parents=[z], help="daemon + simulator (a second process) over virtual CAN on loopback")
    p.add_argument("setup", nargs="?", default="arm7", choices=SETUPS)
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("-c", "--config", help="use this config instead of the shipped one")

    p = sub.add_parser("sim", parents=[z], help="only the hardware emulators of CONFIG, on its transports")
    p.add_argument("-c", "--config", required=True)
    p.add_argument("--duration", type=float, default=None, metavar="S")

    p = sub.add_parser("echo", parents=[z], help="subscribe and print decoded samples (a <prefix>/meta key: query it)")
    p.add_argument("keyexpr")
    p.add_argument("-n", "--count", type=int, default=None, help="stop after N samples")
    p.add_argument("--duration", type=float, default=None, metavar="S")
    p.add_argument("--timeout", type=float, default=None, metavar="S",
                   help="exit 1 with a message when nothing matched within S seconds (default: wait, "
                        "saying so on stderr after 5 s)")
    p.add_argument("--verify", action="store_true",
                   help="print only samples whose provenance attachment names the daemon that "
                        "answers <prefix>/meta (others are counted on stderr)")

    p = sub.add_parser("list", parents=[z], help="the live daemons: robot, host, version, state, streams")
    p.add_argument("--json", action="store_true", help="their meta replies as JSON lines")
    p.add_argument("--timeout", type=float, default=1.5, metavar="S", help="how long to wait for answers")

    p = sub.add_parser("top", parents=[z], help="live health of one or all daemons, refreshing in place")
    p.add_argument("prefix", nargs="*", help="daemon prefixes (default: every daemon found)")
    p.add_argument("--once", action="store_true", help="print one table (after the first health) and exit")
    p.add_argument("--duration", type=float, default=None, metavar="S")

    p = sub.add_parser("view", parents=[z], help="a live Foxglove view of a daemon (Foxglove WebSocket server)")
    p.add_argument("robot", nargs="?", help="the daemon's robot name (default: the first daemon that publishes)")
    p.add_argument("--prefix", help="the daemon's key prefix, e.g. gatewayd/arm7 (default gatewayd/<robot>)")
    p.add_argument("--host", default="127.0.0.1", help="address the WebSocket server binds (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="its port (default 8765, Foxglove's)")
    p.add_argument("--rate", type=float, default=50.0, metavar="HZ",
                   help="newest sample of each stream this often (default 50; 0: every sample)")
    p.add_argument("--arrow-scale", type=float, default=0.01, metavar="M_PER_N",
                   help="3-D wrench arrow length per newton (default 0.01 m/N)")
    p.add_argument("--layout-out", metavar="FILE.json",
                   help="write a Foxglove layout for this daemon's estimators and joints (from its meta)")
    p.add_argument("--duration", type=float, default=None, metavar="S")

    p = sub.add_parser("record", parents=[z],
                       help="record published streams to MCAP (ROS 2 CDR for wrenches and joints)")
    p.add_argument("out", metavar="OUT.mcap")
    p.add_argument("keyexpr", nargs="*", default=[],
                   help="key expressions to record (default: gatewayd/** and <prefix>/** of every "
                        "daemon found under another prefix)")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--native", action="store_true",
                   help="keep every stream in the daemon's own encoding (no ROS 2 conversion)")

    p = sub.add_parser("replay", parents=[z], help="feed a recording (CAN log, or run --record MCAP) through the drivers")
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
                       help="FBG calibration: fibre radii (slots of known curvature), stiffness (load "
                            "experiments) or radii from free tendon motion (free)")
    p.add_argument("what", choices=("radii", "stiffness", "free"))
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
    handler = {"run": cmd_run, "check-config": cmd_check, "demo": cmd_demo, "sim": cmd_sim,
               "echo": cmd_echo, "list": cmd_list, "top": cmd_top, "replay": cmd_replay,
               "calibrate": cmd_calibrate, "fbg-calibrate": cmd_fbg_calibrate}
    try:
        return COMMANDS.get(args.cmd, handler.get(args.cmd))(args)
    except KeyboardInterrupt:              # Ctrl-C in any command: no traceback
        print(file=sys.stderr)
        return 130
    except FileNotFoundError as e:         # a log, data or output path that does not exist
        print(f"gatewayd {args.cmd}: {e.filename or e}: no such file or directory", file=sys.stderr)
        return 2
    except BrokenPipeError:                # `gatewayd echo … | head`
        return 0


#: commands added by their own modules (``COMMANDS[name] = fn(args) -> int``)
COMMANDS: dict[str, Any] = {}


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

    def done(self) -> bool:
        """Stopped already (no wait): for loops that may never find their input empty."""
        return self.event.is_set() or (self.deadline is not None and time.monotonic() >= self.deadline)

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
    from .runtime import default_bus_factory
    from .sim import Simulator
    from .zenohio import SessionError, close_session, open_session
    s = _load_or_exit(args.config, args.bus)
    if s.sim is None:
        print(f"{s.path}:1: no `sim` section: nothing to emulate")
        return 2
    try:
        session = open_session(_tool_zenoh(args, s.zenoh, s.config_dir, "sim"))
    except SessionError as e:
        print(f"gatewayd sim: {e}", file=sys.stderr)
        return 1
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
    from .runtime import Runtime
    from .status import status_line
    from .zenohio import DEFAULT_ENDPOINT, SessionError, build_config, close_session, open_session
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
        session = open_session(build_config(s.zenoh, listen=args.listen, connect=args.connect,
                                            config_dir=s.config_dir))
        rt = Runtime(s, session=session)
    except BaseException as e:
        sim.terminate()
        sim.wait(3.0)
        if isinstance(e, SessionError):
            print(f"gatewayd demo: {e}", file=sys.stderr)
            return 1
        raise
    stop = _StopOn(args.duration)
    rt.start()
    if s.runtime.gc_freeze:                # as the daemon does: start-up objects out of the GC's way
        import gc
        gc.collect()
        gc.freeze()
    endpoints = args.listen or s.zenoh.listen or [DEFAULT_ENDPOINT]
    hint = "" if endpoints[0] == DEFAULT_ENDPOINT else f" --connect {endpoints[0].replace('0.0.0.0', '127.0.0.1')}"
    print(f"gatewayd demo {s.robot}: publishing on {s.prefix}/** at {', '.join(endpoints)}; "
          f"try: gatewayd echo '{s.prefix}/joints'{hint}  (Ctrl-C to stop)", flush=True)
    tty = sys.stdout.isatty()
    rc = 0
    try:
        while not stop.wait(0.5 if tty else 1.0):
            if sim.poll() is not None:
                print(f"\ngatewayd demo: the simulator exited ({sim.returncode})", flush=True)
                rc = 1
                break
            if tty:
                line = status_line(rt.health(), os.get_terminal_size().columns - 1)
                print("\r\x1b[2K" + line, end="", flush=True)
            else:
                print(status_line(rt.health()), flush=True)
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


def tool_session(args) -> tuple[Any, list[str]]:
    """The Zenoh session of a tool that looks at daemons (echo, list, top, record, view): its own
    ``--zenoh-config``, else a peer that connects to ``--connect`` (or ``--listen``) endpoints,
    by default to a local daemon (tcp/127.0.0.1:7450) and a local router (tcp/127.0.0.1:7447).
    Returns (session, the endpoints it connects to); a session that cannot open is one line on
    stderr and exit 2."""
    import json

    from .settings import ZenohSettings
    from .zenohio import SessionError, build_config, open_session
    if getattr(args, "zenoh_config", None):
        cfg = _tool_zenoh(args, ZenohSettings(), ".", "client")
    else:
        cfg = build_config(ZenohSettings(), listen=None, connect=args.connect or args.listen, role="client")
    try:
        endpoints = json.loads(cfg.get_json("connect/endpoints"))
    except Exception:
        endpoints = []
    try:
        return open_session(cfg), list(endpoints or [])
    except SessionError as e:
        print(f"gatewayd {args.cmd}: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def cmd_echo(args) -> int:
    import zenoh

    from . import codec
    from .zenohio import close_session
    session, endpoints = tool_session(args)
    if args.keyexpr.rstrip("/").endswith("/meta"):
        try:
            return _query_meta(session, args.keyexpr, endpoints, args.timeout or 3.0)
        finally:
            close_session(session)
    sub = session.declare_subscriber(args.keyexpr, zenoh.handlers.FifoChannel(4096))
    verifier = _SourceCheck(session)
    stop = _StopOn(args.duration)
    n = 0
    out = sys.stdout
    t0 = time.monotonic()
    told = False
    try:
        while (args.count is None or n < args.count) and not stop.done():
            sample = sub.try_recv()     # a 1 kHz stream may never leave it empty: stop is checked above
            if sample is None:
                if stop.wait(0.002):
                    break
                waited = time.monotonic() - t0
                if n == 0 and args.timeout is not None and waited >= args.timeout:
                    break
                if n == 0 and not told and args.timeout is None and waited >= 5.0:
                    from .discover import nothing_came
                    print(nothing_came(session, args.keyexpr, endpoints, waited) + "; still waiting "
                          "(--timeout S to give up)", file=sys.stderr, flush=True)
                    told = True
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
        if n == 0:
            from .discover import nothing_came
            print(nothing_came(session, args.keyexpr, endpoints, time.monotonic() - t0), file=sys.stderr)
            return 1
    except BrokenPipeError:
        pass
    finally:
        close_session(session)          # bounded; undeclares the subscriber too
    return 0


def _query_meta(session, keyexpr: str, endpoints: list[str], timeout: float) -> int:
    """``echo <prefix>/meta``: meta is a queryable, not a stream — ask it and print the replies."""
    from . import codec
    n = 0
    deadline = time.monotonic() + timeout
    while n == 0 and time.monotonic() < deadline:   # asked again while routes come up
        for reply in session.get(keyexpr, timeout=min(0.5, max(deadline - time.monotonic(), 0.05))):
            if reply.ok is None:
                continue
            try:
                body = codec.decode(reply.ok.encoding, reply.ok.payload.to_bytes())
            except codec.DecodeError as e:
                body = {"error": str(e)}
            print(codec.encode_json({"key": str(reply.ok.key_expr), **body}).decode(), flush=True)
            n += 1
    if n == 0:
        from .discover import nothing_came
        print(nothing_came(session, keyexpr, endpoints, timeout).replace("nothing on", "no reply from"),
              file=sys.stderr)
        return 1
    return 0


def cmd_list(args) -> int:
    from .discover import daemons, list_table
    from .zenohio import close_session
    from . import codec
    session, endpoints = tool_session(args)
    try:
        time.sleep(min(0.3, args.timeout))          # let the connections come up
        found = daemons(session, timeout=args.timeout)
    finally:
        close_session(session)
    if not found:
        print(f"gatewayd list: no gatewayd reachable at {', '.join(endpoints)} (--connect ENDPOINT)",
              file=sys.stderr)
        return 1
    if args.json:
        for d in found:
            print(codec.encode_json({"prefix": d.prefix, "meta": d.meta}).decode())
    else:
        print("\n".join(list_table(found)))
    return 0


def cmd_top(args) -> int:
    import zenoh

    from . import codec
    from .discover import Screen, prefixes, top_rows
    from .zenohio import close_session
    session, endpoints = tool_session(args)
    stop = _StopOn(args.duration if args.duration is not None or not args.once else 6.0)
    health: dict[str, tuple[dict, float]] = {}
    subs: dict[str, Any] = {}
    screen = Screen()
    known: list[str] = list(args.prefix)
    next_scan = 0.0
    stable = bool(args.prefix)         # --once: the same daemons found twice in a row
    time.sleep(0.3)                    # let the connections come up (as list does)
    try:
        while True:
            now = time.monotonic()
            if not args.prefix and now >= next_scan:
                found = prefixes(session, timeout=1.0)
                stable, known = found == known, found
                next_scan = now + (1.0 if args.once else 3.0)
            for p in known:
                if p not in subs:
                    subs[p] = session.declare_subscriber(f"{p}/health", zenoh.handlers.FifoChannel(16))
            for p, sub in subs.items():
                while (smp := sub.try_recv()) is not None:
                    try:
                        health[p] = (codec.decode(smp.encoding, smp.payload.to_bytes()), time.monotonic())
                    except codec.DecodeError:
                        pass
            if args.once and stable and known and all(p in health for p in known):
                print("\n".join(top_rows(health, known, time.monotonic())[2:]).rstrip())
                return 0
            if not args.once:
                if known:
                    screen.show(top_rows(health, known, time.monotonic()))
                else:
                    screen.show([f"gatewayd top: no gatewayd reachable at {', '.join(endpoints)} yet "
                                 "(--connect ENDPOINT); looking again every 3 s"])
            if stop.wait(1.0 if not args.once else 0.1):
                break
        if args.once:
            print(f"gatewayd top: no health from {', '.join(known) or 'any gatewayd'} "
                  f"(reachable at {', '.join(endpoints)}?)", file=sys.stderr)
            return 1
        return 0
    finally:
        close_session(session)          # bounded; undeclares the subscribers too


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
        from .discover import prefix_of
        prefix = prefix_of(key)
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


def cmd_view(args) -> int:
    """``gatewayd view``: gatewayd/view.py (docs/foxglove.md); its Zenoh session is the tools' one."""
    from .view import run
    if args.robot and args.prefix:
        print("gatewayd view: give a robot name or --prefix, not both", file=sys.stderr)
        return 2
    return run(args, lambda: tool_session(args)[0], _StopOn(args.duration))


COMMANDS["view"] = cmd_view


def cmd_record(args) -> int:
    """``gatewayd record``: gatewayd/record.py; its Zenoh session is the tools' one."""
    import zenoh

    from .record import record
    from .zenohio import close_session
    if not args.out.lower().endswith(".mcap"):
        print(f"gatewayd record: {args.out}: the output is an MCAP file (OUT.mcap)", file=sys.stderr)
        return 2
    for k in args.keyexpr:
        try:
            zenoh.KeyExpr(k)
        except Exception:
            print(f"gatewayd record: {k!r} is not a Zenoh key expression", file=sys.stderr)
            return 2
    stop = _StopOn(args.duration)
    session, _ = tool_session(args)
    keys = list(args.keyexpr)
    if not keys:                     # a fleet: custom prefixes too (found now, at the start)
        from .discover import prefixes
        time.sleep(0.3)
        keys = ["gatewayd/**"] + [f"{p}/**" for p in prefixes(session) if not p.startswith("gatewayd/")]
    try:
        return record(session, args.out, keys, stop, native=args.native)
    finally:
        close_session(session)


COMMANDS["record"] = cmd_record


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


def entry() -> None:
    """The ``gatewayd`` script: :func:`main`, then exit with its status. When a Zenoh session's
    close has not finished within its bound (``zenohio.close_session``), the interpreter's exit
    could wait on it: then the output is flushed and the process leaves at once, with the same
    status (the command's work is done by then: files closed, samples printed)."""
    rc = main()
    from .zenohio import sessions_left_closing
    if sessions_left_closing():
        for f in (sys.stdout, sys.stderr):
            try:
                f.flush()
            except (OSError, ValueError):
                pass
        logging.shutdown()
        os._exit(rc)
    sys.exit(rc)


if __name__ == "__main__":
    entry()
