"""``gatewayd replay``: a CAN log through the configured drivers, in log time.

Frames come from python-can's ``LogReader`` (candump .log, .asc, .blf, .csv, …), as fast as
possible or paced by ``MessageSync``. The runtime runs without threads; its clock is the log's
timestamp, so cycle deadlines, validity and health ages are those of the recording.
Frames are routed to a bus by the log's channel name (bus name or configured channel); with one
bus configured, every frame goes to it.
"""
from __future__ import annotations

import json
import sys
from typing import Any

import can

from . import codec
from .runtime import Runtime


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
    """A python-can reader for ``path`` (candump logs tolerate bad records)."""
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
    except (ValueError, OSError, can.CanError) as e:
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
    counters = {n: src["counters"] for n, src in h["sources"].items()}
    print(json.dumps({**stats, "cycles": h["cycle"]["cycles"], "missed": h["cycle"]["missed"],
                      "sources": counters}), flush=True)
    return 0


def feed_log(rt: Runtime, clock: _LogClock, path: str, *, realtime: bool = False) -> dict[str, Any]:
    """Dispatch every record of a CAN log to the runtime's buses, in log time."""
    settings = rt.settings
    rt.start()
    by_channel: dict[str, str] = {}
    for name, cfg in settings.buses.items():
        by_channel[name] = name
        if cfg.channel is not None:
            by_channel[str(cfg.channel)] = name
    only = next(iter(rt.buses.values())) if len(rt.buses) == 1 else None
    unmapped = records = 0
    health_period = 1.0 / settings.publish.health_rate_hz
    next_health = None
    reader = open_log(path)
    good = _PlausibleTimes(reader)
    source = can.MessageSync(good) if realtime else good
    for msg in source:
        records += 1
        t = msg.timestamp
        clock.now = t
        rt.trigger.poll(t)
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
    return {"records": records, "unmapped": unmapped,
            "bad_records": getattr(reader, "bad_records", 0) + good.bad, "health": rt.health(clock.now)}
