"""``gatewayd run``: the daemon process — signals, reload, systemd notification, recording."""
from __future__ import annotations

import gc
import logging
import os
import queue
import signal
import threading
import time
from typing import Any

import can

from .canio import as_message

from .notify import Notifier, Watchdog, watchdog_interval
from .runtime import Runtime
from .settings import Settings, apply_bus_overrides, load_settings
from .status import status_line
from .yamlconf import ConfigError

log = logging.getLogger("gatewayd")


#: CAN-log formats ``run --record`` writes (python-can's writers that its readers read back, so
#: that ``replay`` takes them), each also gzip-compressed (``.log.gz``)
CAN_LOG_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc")


def record_problem(path: str, settings: Settings) -> str | None:
    """Why ``run --record PATH`` cannot record this config (one line), or None.

    ``.mcap`` takes every source kind's input; a CAN log only CAN frames, so a config with
    serial or interrogator sources must record to MCAP; any other suffix is refused."""
    from .drivers.base import Driver
    from .mcaplog import is_mcap
    if is_mcap(path):
        return None
    low = str(path).lower()
    base = low[:-3] if low.endswith(".gz") else low
    if not base.endswith(CAN_LOG_SUFFIXES):
        return (f"--record {path}: unsupported format; use .mcap (every input) or a CAN log "
                f"({', '.join(CAN_LOG_SUFFIXES)}, optionally .gz)")
    other = [f"{s.name} ({s.driver})" for s in settings.sources if Driver.bus_of(s.params) is None]
    if other:
        return (f"--record {path}: a CAN log holds CAN frames only, and this config also reads "
                f"{', '.join(other)}: record to a .mcap file")
    return None


def open_recorder(path: str, settings: Settings, config_path: str) -> Any:
    """The recorder of ``run --record PATH``: MCAP (every input) or a python-can CAN log."""
    from .mcaplog import RawRecorder, is_mcap, recording_meta
    if is_mcap(path):
        return RawRecorder(path, meta=recording_meta(settings, config_path))
    return Recorder(path)


class Recorder:
    """Writes every received CAN frame to a log file (candump .log, .asc, .blf: python-can)."""

    def __init__(self, path: str):
        self._writer = can.Logger(path)
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._t = threading.Thread(target=self._loop, name="gatewayd-record", daemon=True)
        self._t.start()

    def __call__(self, msg: can.Message) -> None:
        self._q.put(msg)

    def _loop(self) -> None:
        while True:
            msg = self._q.get()
            if msg is None:
                break
            self._writer.on_message_received(as_message(msg))

    def attach(self, rt: Runtime) -> None:
        for b in rt.buses.values():
            b.tap = self

    def close(self) -> None:
        self._q.put(None)
        self._t.join(timeout=2.0)
        self._writer.stop()


class Daemon:
    def __init__(self, path: str, *, listen: list[str] | None, connect: list[str] | None,
                 record: str | None = None, bus_overrides: list[str] | None = None):
        self.path = path
        self.bus_overrides = bus_overrides
        self.listen, self.connect = listen, connect
        self.record = record
        self.wd_interval = watchdog_interval()       # read before the variables are unset
        self.notifier = Notifier.from_env(unset=True)
        self._stop = threading.Event()
        self._reload = threading.Event()
        self.session = None
        self.runtime: Runtime | None = None
        self.recorder: Any = None            # Recorder (CAN log) or mcaplog.RawRecorder

    def _load(self) -> Settings:
        return apply_bus_overrides(load_settings(self.path), self.bus_overrides)

    # -- session ---------------------------------------------------------------------------
    def _open_session(self, s: Settings):
        from .zenohio import endpoints, build_config, lease_s, open_session
        cfg = build_config(s.zenoh, listen=self.listen, connect=self.connect, config_dir=s.config_dir)
        self._lease_s = lease_s(cfg)
        self._connects = bool(endpoints(cfg, "connect"))   # a router's tokens may come late
        return open_session(cfg)

    def _prefix_free(self, s: Settings) -> bool:
        """No other daemon publishes under this prefix (two would interleave their streams).
        A live one refuses the start at once; a token left by a daemon that died is waited out
        (it lasts one Zenoh lease), within the unit's start time-out."""
        from .zenohio import prefix_in_use
        attempts = 3 if getattr(self, "_connects", False) else 1
        state = prefix_in_use(self.session, s.prefix, attempts=attempts)
        deadline = time.monotonic() + self._lease_s + 2.0
        if state == "lingering":
            log.warning("%s/alive is held by a daemon that does not answer (it died?): waiting up "
                        "to %.0f s for its Zenoh lease to expire", s.prefix, self._lease_s + 2.0)
        while state == "lingering" and time.monotonic() < deadline and not self._stop.is_set():
            time.sleep(0.5)
            state = prefix_in_use(self.session, s.prefix)
        if state is None:
            return True
        print(f"{self.path}: another gatewayd already publishes under {s.prefix!r} "
              f"({'it answers ' + s.prefix + '/meta' if state == 'live' else 'its token did not expire'});"
              f" not starting a second one (give this robot another `robot:` name or "
              f"`publish.prefix`)", flush=True)
        return False

    def _make_runtime(self, s: Settings, session) -> Runtime:
        rt = Runtime(s, session=session)
        rt.on_ready = self._on_ready
        rt.on_health = lambda h: self.notifier.status(status_line(h))
        if self.recorder is not None:
            self.recorder.attach(rt)
        return rt

    def _on_ready(self) -> None:
        log.info("every source delivered data: ready")
        self.notifier.ready(status="ready")

    # -- main --------------------------------------------------------------------------------
    def run(self) -> int:
        try:
            settings = self._load()
        except ConfigError as e:
            print(str(e), flush=True)
            return 2
        if self.record:
            problem = record_problem(self.record, settings)
            if problem is not None:
                print(problem, flush=True)
                return 2
        _apply_runtime_settings(settings)
        try:
            self.session = self._open_session(settings)
        except ValueError as e:                    # e.g. an endpoint the JSON5 profile forbids
            print(f"{self.path}: {e}", flush=True)
            return 2
        except RuntimeError as e:                  # zenohio.SessionError: e.g. the port is taken
            print(f"gatewayd: {e}", flush=True)
            return 1
        if not self._prefix_free(settings):
            from .zenohio import close_session
            close_session(self.session)
            return 2
        if self.record:
            try:
                self.recorder = open_recorder(self.record, settings, self.path)
            except OSError as e:
                print(f"--record {self.record}: {e.strerror or e}", flush=True)
                from .zenohio import close_session
                close_session(self.session)
                return 2
        try:
            self.runtime = self._make_runtime(settings, self.session)
        except Exception as e:
            if self.recorder is not None:
                self.recorder.close()
            if isinstance(e, ConfigError):         # a plugin could not be built: FILE:LINE
                print(str(e), flush=True)
                return 2
            log.error("%s: cannot start: %s", self.path, e)
            return 1
        self.runtime.start()
        if settings.runtime.gc_freeze:
            gc.collect()
            gc.freeze()
        wd = None
        interval = self.wd_interval
        if interval and self.notifier.enabled:
            wd = Watchdog(self.notifier, interval, self._alive)
            wd.start()
        signal.signal(signal.SIGTERM, lambda *_: self._stop.set())
        signal.signal(signal.SIGINT, lambda *_: self._stop.set())
        signal.signal(signal.SIGHUP, lambda *_: self._reload.set())
        log.info("gatewayd running %s (prefix %s)", self.path, settings.prefix)
        while not self._stop.wait(0.1):
            if self._reload.is_set():
                self._reload.clear()
                self._do_reload()
        self.notifier.stopping()
        t0 = time.monotonic()
        if wd is not None:
            wd.stop(timeout=0.5)
        self.runtime.stop()
        if self.recorder is not None:
            self.recorder.close()
        from .zenohio import close_session
        close_session(self.session, timeout_s=max(0.2, 1.5 - (time.monotonic() - t0)))
        log.info("stopped in %.2f s", time.monotonic() - t0)
        return 0

    def _alive(self) -> bool:
        rt = self.runtime
        return rt is not None and rt.heartbeat.alive(max(1.0, 4 * rt.trigger.idle_period_s))

    def _do_reload(self) -> None:
        """Apply a new config atomically: build it fully, then swap; a bad config changes nothing."""
        self.notifier.reloading()
        try:
            new = self._load()
        except ConfigError as e:
            log.error("reload refused, keeping the running config:\n%s", e)
            self.notifier.send(READY=1, STATUS="reload refused: bad config (see journal)")
            return
        old = self.runtime
        assert old is not None
        session = self.session
        new_session = new.zenoh != old.settings.zenoh
        try:
            if new_session:
                session = self._open_session(new)
            rt = self._make_runtime(new, session)
        except Exception as e:
            log.error("reload refused, keeping the running config: %s", e)
            self.notifier.send(READY=1, STATUS=f"reload refused: {e}")
            return
        old.stop()
        if new_session:
            from .zenohio import close_session
            close_session(self.session)
            self.session = session
        _apply_runtime_settings(new)
        rt.start()
        self.runtime = rt
        log.info("reloaded %s", self.path)
        self.notifier.send(READY=1, STATUS="reloaded")


def _apply_runtime_settings(s: Settings) -> None:
    r = s.runtime
    if r.cpu_affinity:
        try:
            os.sched_setaffinity(0, r.cpu_affinity)
        except OSError as e:
            log.warning("cpu_affinity: %s", e)
    if r.lock_memory:
        try:
            import ctypes
            libc = ctypes.CDLL("libc.so.6", use_errno=True)
            if libc.mlockall(3) != 0:   # MCL_CURRENT | MCL_FUTURE
                log.warning("mlockall failed: errno %d (needs LimitMEMLOCK=)", ctypes.get_errno())
        except OSError as e:
            log.warning("lock_memory: %s", e)
