"""The data path of one configuration: buses → drivers → state → cycle → estimators → Zenoh.

:class:`Runtime` is built from validated settings without touching any device (so a reload can
build the new one before stopping the old), then :meth:`Runtime.start` opens the buses and runs
the receive, cycle-deadline and health threads. Cycles run in the thread that delivered the last
cycle input; the deadline thread fires late and idle cycles. The same runtime runs under the
daemon (``gatewayd run``), the demo, and log replay (``live=False``: no threads, log time).
"""
from __future__ import annotations

import logging
import math
import sys
import threading
import time
from typing import Any, Callable

import can

from . import codec, plugins
from .cycle import CycleTrigger, TimerThread
from .drivers.base import Driver
from .canbus import BusRunner, ReceiveLoop, open_bus
from .canio import SYNC_ID
from .estimators.base import SetupContext
from .notify import LoopHeartbeat
from .settings import BusConfig, Settings
from .health import HealthReporter
from .publisher import Publisher
from .supervision import Ticker
from .wiring import build_sources, located

log = logging.getLogger("gatewayd.runtime")


class _SlowStep:
    """Logs a step of the shutdown that took longer than ``limit_s`` (``check(name)`` after each
    step): systemd's stop timeout or a supervisor's SIGKILL then comes with the reason."""

    def __init__(self, limit_s: float = 0.5):
        self.limit_s = limit_s
        self.t = time.monotonic()

    def check(self, name: str) -> None:
        now = time.monotonic()
        if now - self.t > self.limit_s:
            log.warning("stop: %s took %.1f s", name, now - self.t)
        self.t = now


BusFactory = Callable[[str, BusConfig], can.BusABC]


def default_bus_factory(name: str, cfg: BusConfig) -> can.BusABC:
    return open_bus(cfg.interface, cfg.channel, bitrate=cfg.bitrate, loopback_only=cfg.loopback_only,
                    receive_buffer=cfg.receive_buffer, options=cfg.options)


#: signal groups published as streams: group → (stream, codec class, fields, has valid_mask)
GROUP_CODECS = {
    "joints": ("joints", codec.JointsCodec, ("q", "dq", "tau", "current"), True),
    "pressures": ("pressures", codec.PressuresCodec, ("p",), False),
}


class GroupView(dict):
    """A signal group's field arrays, by key or attribute (``v["q"]`` or ``v.q``); ``names``."""

    def __init__(self, values: dict, names: list[str] | None = None):
        super().__init__(values)
        self.names = names or []

    def __getattr__(self, k: str) -> Any:
        try:
            return self[k]
        except KeyError:
            raise AttributeError(k) from None


class Runtime:
    def __init__(self, settings: Settings, *, session: Any = None, clock: Callable[[], float] = time.time,
                 live: bool = True, bus_factory: BusFactory = default_bus_factory,
                 sink: Callable[[str, str, bytes], None] | None = None):
        self.settings = s = settings
        self.clock = clock
        self.live = live
        self.session = session
        self.heartbeat = LoopHeartbeat()
        self.started_at = clock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.on_ready: Callable[[], None] | None = None
        self.on_health: Callable[[dict], None] | None = None
        self.ready = False
        # buses ---------------------------------------------------------------------------
        sync_bus = s.cycle.sync_bus or next((Driver.bus_of(src.params) for src in s.sources
                                             if Driver.bus_of(src.params)), None)
        self.buses: dict[str, BusRunner] = {}
        for name, cfg in s.buses.items():
            if name == sync_bus and s.cycle.sync_producer and cfg.interface in ("socketcan", "virtual"):
                # hear our own SYNC (with its kernel timestamp) like any other node's
                cfg = cfg.model_copy(update={"options": {**cfg.options, "receive_own_messages": True}})
            self.buses[name] = BusRunner(name, (lambda n=name, c=cfg: bus_factory(n, c)), own_loop=live,
                                         rt_priority=s.runtime.realtime_priority)
        self._sync_task = None
        self.receiver: ReceiveLoop | None = None
        # drivers and their state blocks (gatewayd/wiring.py) ---------------------------------
        wired = build_sources(s, self.buses.__getitem__, clock=clock)
        self.drivers, self.blocks, self.state = wired.drivers, wired.blocks, wired.state
        # cycle ---------------------------------------------------------------------------
        n_inputs = len(wired.input_names)
        self.trigger = CycleTrigger(max(n_inputs, 1), self._run_cycle,
                                    period_s=s.cycle.period_s, deadline_s=s.cycle.deadline_s,
                                    idle_rate_hz=s.cycle.idle_rate_hz, clock=clock)
        wired.bind(self.trigger.mark)         # input k of the set is bit k of the trigger
        self.cycle_input_names = wired.input_names
        if sync_bus in self.buses:
            self.buses[sync_bus].register(SYNC_ID, self._on_sync)
            if s.cycle.sync_producer and live:
                self.buses[sync_bus].on_open.append(self._start_sync)
        # estimators ----------------------------------------------------------------------
        joints = self.state.groups.get("joints")
        setup = SetupContext(robot=s.robot, config_dir=s.config_dir,
                             joint_names=tuple(joints.names) if joints else (),
                             cycle_period_s=s.cycle.period_s, shared={})
        self.estimators = []
        for i, e in enumerate(s.estimators):       # robot models, estimator set-up: FILE:LINE
            with located(s, ("estimators", i), f"estimator {e.name!r}"):
                self.estimators.append(plugins.estimator(e.type).from_config(e.name, e.params, setup))
        # each estimator's input views, built once: they hold the state's arrays, updated in place
        self._est_inputs = [{g: GroupView(self.state.groups[g].values, names=self.state.groups[g].names)
                             for g in e.inputs if g in self.state.groups} for e in self.estimators]
        self.est_stats = {e.name: {"steps": 0, "invalid": 0, "errors": 0, "step_us": 0.0}
                          for e in self.estimators}
        # publishing ----------------------------------------------------------------------
        self.prefix = s.prefix
        self.publisher = pub = Publisher(s, sink=sink)
        for gname, g in self.state.groups.items():
            if gname in GROUP_CODECS:
                pub.add(GROUP_CODECS[gname][0], GROUP_CODECS[gname][1](len(g), g.names))
        self._driver_streams: list[list[str]] = []
        for d in self.drivers:
            names = []
            for sname, spec in d.streams().items():
                pub.add(sname, codec.codec_for(spec))
                names.append(sname)
            self._driver_streams.append(names)
        for e in self.estimators:
            pub.add(f"wrench/{e.name}", codec.WrenchCodec(e.name, e.frame, e.convention), "wrench")
            pub.add(f"contact/{e.name}", codec.ContactCodec(e.name), "contact")
            for sname, spec in e.extra_streams().items():
                pub.add(sname, codec.codec_for(spec))
        pub.finish()                         # (publish.encodings checked against these: FILE:LINE)
        self.codecs, self.encodings = pub.codecs, pub.encodings
        self.meta_server = None
        self.token = None
        self.tokens: list[Any] = []                   # <prefix>/alive and the discovery token
        self.cycle_errors = 0
        self.last_cycle_t = -math.inf
        self._plan_cycle()
        self.reporter = HealthReporter(self)

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        from .zenohio import MetaServer
        if self.live:
            sys.setswitchinterval(self.settings.runtime.gil_switch_interval_ms * 1e-3)
        if self.session is not None:
            self.publisher.open(self.session, [e.name for e in self.estimators])
            self.meta_server = MetaServer(self.session, f"{self.prefix}/meta",
                                          lambda: codec.encode_json(self.meta()))
            from .zenohio import discovery_key
            lv = self.session.liveliness()
            self.token = lv.declare_token(f"{self.prefix}/alive")
            self.tokens = [self.token, lv.declare_token(discovery_key(self.prefix))]
        if self.live:
            for b in self.buses.values():
                try:
                    b.open()
                except Exception as e:   # the receive loop keeps retrying with backoff
                    b.state = "reconnecting"
                    b.last_error = str(e)
                    log.error("bus %s: %s", b.name, e)
        for d in self.drivers:
            d.start()
        if self.live:
            # every bus that opened with a pollable descriptor is received in one thread; the
            # others (closed at start, or without a descriptor) run their own receive loop
            pollable = [b for b in self.buses.values() if b.fileno() is not None]
            if pollable:
                self.receiver = ReceiveLoop(pollable, rt_priority=self.settings.runtime.realtime_priority)
                self.receiver.start()
            for b in self.buses.values():
                if b not in pollable:
                    b.start()
            self.timer = TimerThread(self.trigger, self.clock, self.heartbeat.tick,
                                     rt_priority=self.settings.runtime.realtime_priority)
            self.timer.start()
            t = threading.Thread(target=self._health_loop, name="gatewayd-health", daemon=True)
            t.start()
            self._threads.append(t)

    def _start_sync(self, bus: can.BusABC) -> None:
        """SYNC producer: python-can periodic send (the kernel's BCM on SocketCAN)."""
        if self._sync_task is not None:
            try:
                self._sync_task.stop()
            except Exception:
                pass
        msg = can.Message(arbitration_id=SYNC_ID, data=b"", is_extended_id=False)
        self._sync_task = bus.send_periodic(msg, self.settings.cycle.period_s)

    def stop(self) -> None:
        self._stop.set()
        slow = _SlowStep()                     # a step of the shutdown that takes long is logged
        if self._sync_task is not None:
            try:
                self._sync_task.stop()
            except Exception:
                pass
        if self.live and hasattr(self, "timer"):
            self.timer.stop()
        for d in self.drivers:
            try:
                d.stop()
            except Exception as e:
                log.warning("driver %s stop: %s", d.name, e)
            slow.check(f"driver {d.name}")
        if self.receiver is not None:
            self.receiver.stop()
            slow.check("receive loop")
        for b in self.buses.values():
            b.stop()
            slow.check(f"bus {b.name}")
        for t in self._threads:
            t.join(timeout=1.0)
            slow.check(f"thread {t.name}")
        if self.meta_server is not None:
            self.meta_server.close()
        for tok in self.tokens:
            try:
                tok.undeclare()
            except Exception:
                pass
        slow.check("meta and liveliness tokens")
        self.publisher.close()
        slow.check("publisher")

    # -- receive-side hooks --------------------------------------------------------------------
    def _on_sync(self, msg: can.Message) -> None:
        t = msg.timestamp
        self.trigger.sync(t)
        n = self.trigger.sync_count
        for d in self.drivers:
            d.on_sync(t, n)

    # -- the cycle ------------------------------------------------------------------------------
    def _run_cycle(self, t_input: float, complete: bool) -> None:
        now = self.clock()
        try:
            for d, blocks in zip(self.drivers, self.blocks):
                d.update(blocks, now)
            self._publish_cycle(now)
        except Exception:
            self.cycle_errors += 1
            log.exception("cycle failed")
        self.last_cycle_t = now
        self.heartbeat.tick()

    def _publish_cycle(self, now: float) -> None:
        """Validity, estimators and every cycle-rate stream of one cycle (the hot path: the
        per-stream encoders, keyword sets and input lists are built once, in _plan_cycle). The
        payloads are put in one burst at the end (Publisher.put_cycle)."""
        pub = self.publisher
        batch: list[tuple[str, bytes]] = []
        try:
            self._encode_cycle(now, batch)
        finally:                  # what a failing cycle had encoded still goes out
            pub.put_cycle(batch)

    def _encode_cycle(self, now: float, batch: list[tuple[str, bytes]]) -> None:
        pub = self.publisher
        nseq, hold = pub.next_seq, batch.append
        mirror = pub.mirror_ros2 if pub.mirrors else None
        fresh_all, newest = self._fresh_all, self._newest
        for gname, g, stream, enc, kw, has_mask in self._group_plan:
            valid, t, mask = g.summary(now)
            fresh_all[gname] = valid
            if not math.isfinite(t):
                t = now                    # never measured: the sample is invalid and says so
            newest[gname] = t
            if stream is None:
                continue
            if has_mask:                        # valid_mask: bit i = signal i fresh
                hold((stream, enc(seq=nseq(stream), t=t, valid=valid, valid_mask=mask, **kw)))
            else:
                hold((stream, enc(seq=nseq(stream), t=t, valid=valid, **kw)))
        for d, names in self._driver_plan:
            values = d.stream_values(now)
            for sname in names:
                kw = values.get(sname)
                if kw is not None:
                    hold((sname, self.codecs[sname](seq=nseq(sname), **kw)))
        clock = time.perf_counter
        for e, inputs, groups, st, w_name, w_enc, c_name, c_enc in self._est_plan:
            if groups is None:                  # an input group this setup does not have
                valid, t = False, now
            elif len(groups) == 1:
                valid, t = fresh_all[groups[0]], newest[groups[0]]
            else:
                valid, t = all([fresh_all[g] for g in groups]), max([newest[g] for g in groups])
            t0 = clock()
            try:
                out = e.step(t, inputs, valid)
            except Exception:
                st["errors"] += 1
                log.exception("estimator %s failed", e.name)
                continue
            st["step_us"] = 0.98 * st["step_us"] + 0.02e6 * (clock() - t0)
            st["steps"] += 1
            w_, c_ = out.wrench, out.contact
            ok = bool(w_.valid and valid)
            if not ok:
                st["invalid"] += 1
            st["valid"] = ok
            self._last_out[e.name] = out        # health reads p_contact, contact, |F| from it
            hold((w_name, w_enc(seq=nseq(w_name), t=w_.t, force=w_.force, torque=w_.torque, cov=w_.cov,
                                p_contact=c_.p_contact, contact=c_.contact, valid=ok)))
            if mirror is not None:
                mirror(e.name, w_)
            hold((c_name, c_enc(seq=nseq(c_name), t=w_.t, p_contact=c_.p_contact, contact=c_.contact,
                                threshold=c_.threshold, direction=c_.direction, valid=ok and c_.valid)))
            extra = out.extra.get("streams") if out.extra else None
            if extra:
                for sname, kw in extra.items():
                    enc = self.codecs.get(sname)
                    if enc is not None:
                        hold((sname, enc(seq=nseq(sname), **kw)))

    def _plan_cycle(self) -> None:
        """What _publish_cycle walks each cycle, resolved once."""
        self._fresh_all: dict[str, bool] = {}
        self._newest: dict[str, float] = {}
        self._group_plan = []
        for gname, g in self.state.groups.items():
            spec = GROUP_CODECS.get(gname)
            if spec is None:
                self._group_plan.append((gname, g, None, None, None, False))
                continue
            kw = {f: g.values[f] for f in spec[2]}          # the state's arrays, updated in place
            self._group_plan.append((gname, g, spec[0], self.codecs[spec[0]], kw, spec[3]))
        self._driver_plan = [(d, names) for d, names in zip(self.drivers, self._driver_streams) if names]
        self._last_out: dict[str, Any] = {}
        self._est_plan = []
        for e, inputs in zip(self.estimators, self._est_inputs):
            w_name, c_name = f"wrench/{e.name}", f"contact/{e.name}"
            groups = tuple(e.inputs) if len(inputs) == len(e.inputs) else None
            self._est_plan.append((e, inputs, groups, self.est_stats[e.name],
                                   w_name, self.codecs[w_name], c_name, self.codecs[c_name]))

    def publish(self, name: str, payload_of_seq: Callable[[int], bytes]) -> None:
        """Put one sample on ``<prefix>/<name>`` (health, replay): :meth:`Publisher.publish`."""
        self.publisher.publish(name, payload_of_seq)

    # -- health and meta (gatewayd/health.py) ---------------------------------------------------
    def health(self, now: float | None = None) -> dict[str, Any]:
        return self.reporter.health(self.clock() if now is None else now)

    def meta(self) -> dict[str, Any]:
        return self.reporter.meta()

    def _health_loop(self) -> None:
        ticker = Ticker(1.0 / self.settings.publish.health_rate_hz)
        while not self._stop.is_set():
            try:
                h = self.health()
                self.publish("health", lambda seq, h=h: codec.encode_json({**h, "seq": seq}))
                if not self.ready and all(d.has_data() for d in self.drivers):
                    self.ready = True
                    if self.on_ready:
                        self.on_ready()
                if self.on_health:
                    self.on_health(h)
            except Exception:
                log.exception("health report failed")
            ticker.wait(self._stop)

