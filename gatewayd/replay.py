"""``gatewayd replay``: a recording through the configured drivers, in log time.

Two kinds of recording: a CAN log — python-can's ``LogReader`` (candump .log, .asc, .blf,
.csv, …) — or the MCAP file of ``gatewayd run --record X.mcap`` (gatewayd.mcaplog: CAN frames
and the byte traffic of the serial and interrogator sources), as fast as possible or paced by
``MessageSync``. The runtime runs without threads; its clock is the log's timestamp, so cycle
deadlines, validity and health ages are those of the recording.
Frames are routed to a bus by the log's channel name (bus name or configured channel); with one
bus configured, every frame goes to it. A serial or interrogator record goes to the source of
its name (``replay_raw``); those drivers run ``offline``: they open no link during a replay.
"""
from __future__ import annotations

import json
import struct
import sys
from typing import Any

import can

from . import codec
from .runtime import Runtime

try:
    from mcap.exceptions import McapError
except ImportError:                       # pragma: no cover - mcap is a dependency
    McapError = ValueError                # type: ignore[misc,assignment]


class _OneLine(tuple):
    def close(self) -> None:      # the parser "closes" its file after the last line
        pass


class TolerantCandumpReader(can.CanutilsLogReader):
    """candump .log reader that counts and skips records it cannot parse (SPEC §5).

    python-can's parser stays the one parser: each line is handed to it on its own.
    """

    def __init__(self, file: Any, **kw: Any):
        super().__init__(file, **kw)
        self.bad_records = 0

    def __iter__(self):
        lines = self.file
        try:
            for line in lines:
                self.file = _OneLine((line,))
                try:
                    yield from super().__iter__()
                except (ValueError, IndexError, TypeError):
                    self.bad_records += 1
        finally:
            self.file = lines
            lines.close()


def open_log(path: str) -> Any:
    """A reader for ``path``: a raw-input MCAP (gatewayd.mcaplog.RawReader) or python-can's
    (candump logs tolerate bad records)."""
    from .mcaplog import RawReader, is_mcap
    if is_mcap(path):
        return RawReader(path)
    if str(path).endswith(".log"):
        return TolerantCandumpReader(path)
    return can.LogReader(path)


#: a record more than this far in time from the previous good one is implausible (a corrupt stamp)
MAX_TIME_JUMP_S = 86400.0
_T_MAX = 2**63 / 1e9                  # the latest source time the wire formats carry (int64 ns)


class _PlausibleTimes:
    """The records of a reader whose timestamps can be log time: finite, 0 ≤ t < 2⁶³ ns, and
    within MAX_TIME_JUMP_S of the previous good record. The others are counted and skipped,
    before they can move the log clock (a NaN or 1e30 would stall or fire every cycle)."""

    def __init__(self, reader: Any):
        self.reader = reader
        self.bad = 0

    def __iter__(self):
        last = None
        for msg in self.reader:
            t = msg.timestamp
            if not (0.0 <= t < _T_MAX) or (last is not None and abs(t - last) > MAX_TIME_JUMP_S):
                self.bad += 1
                continue
            last = t
            yield msg


class _LogClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def replay(settings: Any, path: str, *, realtime: bool = False, out: str | None = None,
           zenoh_enabled: bool = True, listen=None, connect=None) -> int:
    session = None
    if zenoh_enabled:
        import zenoh

        from .zenohio import build_config
        session = zenoh.open(build_config(settings.zenoh, listen=listen, connect=connect,
                                          config_dir=settings.config_dir))
    fh = open(out, "w") if out else None

    def sink(key: str, encoding: str, payload: bytes) -> None:
        if fh is not None:
            fh.write(codec.encode_json({"key": key, **codec.decode(encoding, payload)}).decode() + "\n")

    clock = _LogClock()
    rt = Runtime(settings, session=session, clock=clock, live=False, sink=sink if fh else None)
    try:
        stats = feed_log(rt, clock, path, realtime=realtime)
    except (ValueError, OSError, can.CanError, McapError) as e:
        print(f"{path}: cannot read log: {e}", file=sys.stderr)
        return 1
    finally:
        rt.stop()
        if fh is not None:
            fh.close()
        if session is not None:
            from .zenohio import close_session
            close_session(session)
    h = stats.pop("health")
    if stats["records"] == 0 and stats.get("other_messages"):
        print(f"{path}: no raw input in this MCAP ({stats['other_messages']} message(s) of other "
              f"channels: a `gatewayd record` file of published streams?); record the input with "
              f"`gatewayd run --record FILE.mcap`", file=sys.stderr)
        return 1
    counters = {n: src["counters"] for n, src in h["sources"].items()}
    print(json.dumps({**stats, "cycles": h["cycle"]["cycles"], "missed": h["cycle"]["missed"],
                      "sources": counters}), flush=True)
    return 0


def feed_log(rt: Runtime, clock: _LogClock, path: str, *, realtime: bool = False) -> dict[str, Any]:
    """Dispatch every record of a recording to the runtime's buses and drivers, in log time."""
    settings = rt.settings
    by_channel: dict[str, str] = {}
    for name, cfg in settings.buses.items():
        by_channel[name] = name
        if cfg.channel is not None:
            by_channel[str(cfg.channel)] = name
    only = next(iter(rt.buses.values())) if len(rt.buses) == 1 else None
    raw_sinks = {d.name: d for d in rt.drivers if hasattr(d, "replay_raw")}
    for d in raw_sinks.values():
        d.offline = True              # start() below opens no link: the input is the recording
    unmapped = records = bad_raw = 0
    health_period = 1.0 / settings.publish.health_rate_hz
    next_health = None
    reader = open_log(path)
    rt.start()
    from .mcaplog import RawReader
    raw = isinstance(reader, RawReader)
    good = _PlausibleTimes(reader)
    source = can.MessageSync(good) if realtime else good
    for msg in source:
        records += 1
        t = msg.timestamp
        clock.now = t
        rt.trigger.poll(t)
        if raw and records == 1:
            _check_recorded_robot(reader.metadata, settings)
        if raw and msg.kind == "raw":            # a serial / interrogator event (gatewayd.mcaplog)
            d = raw_sinks.get(msg.source)
            if d is None:
                unmapped += 1
                continue
            try:
                d.replay_raw(msg.event, t, msg.payload)
            except (ValueError, KeyError, TypeError, struct.error):   # a record the writer never wrote
                bad_raw += 1
                continue
        else:
            if raw:                              # a CAN frame of an MCAP recording, on its bus
                name, msg = msg.bus, msg.frame
                bus = rt.buses.get(name) or (only if only is not None else
                                              rt.buses.get(by_channel.get(name, "")))
            else:
                bus = only if only is not None else rt.buses.get(by_channel.get(str(msg.channel), ""))
            if bus is None:
                unmapped += 1
                continue
            bus.dispatch(msg)
        if next_health is None:
            next_health = t + health_period
        elif t >= next_health:
            next_health += health_period
            h = rt.health(t)
            rt.publish("health", lambda seq, h=h: codec.encode_json({**h, "seq": seq}))
    clock.now += settings.cycle.deadline_s
    rt.trigger.poll(clock.now)           # flush the last incomplete cycle
    out = {"records": records, "unmapped": unmapped,
           "bad_records": getattr(reader, "bad_records", 0) + getattr(reader, "bad", 0) + good.bad + bad_raw,
           "health": rt.health(clock.now)}
    if getattr(reader, "other", 0):
        out["other_messages"] = reader.other
    return out


def _check_recorded_robot(meta: dict[str, str], settings: Any) -> None:
    robot = meta.get("robot")
    if robot and robot != settings.robot:
        print(f"warning: the recording is of robot {robot!r} ({meta.get('config', '?')}), the config "
              f"of {settings.robot!r}", file=sys.stderr)
