#!/usr/bin/env python3
"""PDO decode throughput: gatewayd's receive path vs the ``canopen`` library's PDO-map path.

Side by side, in one process, round-robin per repetition (so machine noise hits every path
alike), on one pinned core. The frames are the 7 synchronous TPDO1s of ``config/arm7.yaml``
(EPOS4 joints 1–4: position i32 + current 0x30D1:02 i32; Elmo joints 5–7: position i32 +
current 0x6078 i16 + statusword u16), encoded by gatewayd's own drive emulator from a smooth
joint trajectory, pre-built as ``can.Message`` objects and fed in a cycle.

Paths (all per frame, figures in µs/frame and frames/s; best and median of the repetitions):

gatewayd
  handlers      dict lookup by arbitration_id + the driver's registered TPDO handler
                (what BusRunner.dispatch does, minus its counters); ``mark`` is a no-op
  dispatch      BusRunner.dispatch itself (counters, error/extended checks, try/except)
  +trigger      handlers with the real CycleTrigger.mark (its cycle callback is a no-op)
  update()      Cia402Driver.update per cycle (raw registers → SI for all 7 joints), timed
                per call; also shown amortised per frame (÷ 7)
canopen
  on_message    dict lookup + PdoMap.on_message(can_id, data, timestamp) (no value read)
  +.raw         … then ``.raw`` of every mapped variable (what an application reads)
  +.phys        … then ``.phys`` of every mapped variable instead (factor = gatewayd's SI
                scale of that object, so it yields SI like update() does)
  notify+.raw   canopen's own dispatch, Network.notify(can_id, data, timestamp), + ``.raw``
reference
  struct        bare ``Struct.unpack_from`` of the frame's data (the floor)

Targets (SPEC §6): gatewayd ≥ 100 000 frames/s on one core and ≥ 20× canopen's PDO-map path
(``canopen +.raw`` vs ``gatewayd handlers``). Benchmarks print; they never assert.

    .venv/bin/python bench/decode.py [--reps 15] [--cycles 2000] [--cpu N] [--json FILE]
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "config" / "arm7.yaml"


# --------------------------------------------------------------------------------------------
# set-up
# --------------------------------------------------------------------------------------------

def pin_to_one_core(cpu: int | None) -> str:
    if not hasattr(os, "sched_setaffinity"):
        return "not pinned (no sched_setaffinity)"
    try:
        allowed = sorted(os.sched_getaffinity(0))
        target = cpu if cpu is not None else allowed[-1]
        os.sched_setaffinity(0, {target})
        return f"pinned to CPU {target} (of {allowed})"
    except OSError as e:
        return f"not pinned ({e})"


class FakeBusPort:
    """A BusPort that only records the handlers a driver registers."""

    def __init__(self, name: str):
        self.name = name
        self.handlers: dict[int, object] = {}
        self.sent: list[can.Message] = []

    def register(self, arbitration_id: int, handler) -> None:
        if arbitration_id in self.handlers:
            raise ValueError(f"0x{arbitration_id:03X} registered twice")
        self.handlers[arbitration_id] = handler

    def send(self, msg: can.Message) -> None:
        self.sent.append(msg)


def load_drives_source(config: Path):
    from gatewayd.settings import load_settings
    s = load_settings(config)
    src = next((x for x in s.sources if x.driver == "cia402"), None)
    if src is None:
        raise SystemExit(f"{config}: no cia402 source")
    return s, src


def build_driver(settings, src, mark):
    """The source's driver as the runtime wires it (gatewayd/wiring.py), on a fake bus port."""
    from gatewayd.wiring import build_sources
    port = FakeBusPort(src.params.bus)
    wired = build_sources(settings, lambda name: port, sources=[src])
    wired.bind(mark)
    return wired.drivers[0], port, wired.blocks[0]


def build_frames(src, n_cycles: int, t0: float, period: float) -> list[list[can.Message]]:
    """n_cycles × the synchronous TPDOs of every node, from a smooth joint trajectory."""
    from gatewayd.drivers.cia402.emulator import EmulatedDrive
    drives = [EmulatedDrive(nd) for nd in src.params.nodes]
    sync_cobs = {lay.cob_id for d in drives for t, lay in d.tpdos if t.synchronous}
    cycles = []
    for k in range(n_cycles):
        t = t0 + k * period
        frames = []
        for j, d in enumerate(drives):
            ph = 0.7 * j
            q = 0.8 * math.sin(2 * math.pi * 0.25 * t + ph)
            dq = 0.8 * 2 * math.pi * 0.25 * math.cos(2 * math.pi * 0.25 * t + ph)
            tau = (12.0 if j < 4 else 3.0) * math.sin(2 * math.pi * 0.5 * t + ph) + 0.3
            for m in d.frames(q, dq, tau, t, sync=True):
                if m.arbitration_id in sync_cobs:
                    m.timestamp = t + 50e-6 * (len(frames) + 1)
                    frames.append(m)
        cycles.append(frames)
    return cycles


# canopen --------------------------------------------------------------------------------------

_CO_TYPES = {"b": "INTEGER8", "B": "UNSIGNED8", "h": "INTEGER16", "H": "UNSIGNED16",
             "i": "INTEGER32", "I": "UNSIGNED32"}


def build_canopen(src, scale_of):
    """A RemoteNode per drive with a programmatic object dictionary holding 0x1800/0x1A00 and
    the mapped objects; TPDO1 mapped like gatewayd's layout; all nodes on one Network."""
    import canopen
    from canopen import objectdictionary as od
    from gatewayd.drivers.cia402.frames import compile_layout, lookup_object, tpdo_cob_id

    net = canopen.Network()
    maps = {}
    for j, nd in enumerate(src.params.nodes):
        tp = [t for t in nd.effective_tpdos() if t.synchronous][0]
        objs = [lookup_object(nd.profile, o) for o in tp.objects]
        lay = compile_layout(tp.cob_id or tpdo_cob_id(tp.number, nd.node_id), objs)
        d = od.ObjectDictionary()
        d.node_id = nd.node_id
        com = od.ODRecord("TPDO1 communication parameter", 0x1800)
        for sub, name, dt in ((0, "highest sub-index", od.UNSIGNED8), (1, "COB-ID", od.UNSIGNED32),
                              (2, "transmission type", od.UNSIGNED8), (3, "inhibit time", od.UNSIGNED16),
                              (5, "event timer", od.UNSIGNED16)):
            v = od.ODVariable(name, 0x1800, sub)
            v.data_type = dt
            com.add_member(v)
        d.add_object(com)
        mp = od.ODRecord("TPDO1 mapping parameter", 0x1A00)
        for sub in range(0, 9):
            v = od.ODVariable("number of entries" if sub == 0 else f"mapped object {sub}", 0x1A00, sub)
            v.data_type = od.UNSIGNED8 if sub == 0 else od.UNSIGNED32
            mp.add_member(v)
        d.add_object(mp)
        for o in objs:
            dt = getattr(od, _CO_TYPES[o.fmt])
            if o.sub == 0:
                v = od.ODVariable(o.name, o.index, 0)
                v.data_type = dt
                v.factor = scale_of(j, o.quantity)
                d.add_object(v)
            else:
                rec = d.get(o.index) if o.index in d else None
                if rec is None:
                    rec = od.ODRecord(o.name, o.index)
                    s0 = od.ODVariable("highest sub-index", o.index, 0)
                    s0.data_type = od.UNSIGNED8
                    rec.add_member(s0)
                    d.add_object(rec)
                v = od.ODVariable(o.name, o.index, o.sub)
                v.data_type = dt
                v.factor = scale_of(j, o.quantity)
                rec.add_member(v)
        node = canopen.RemoteNode(nd.node_id, d)
        net.add_node(node)
        m = node.tpdo[1]
        m.clear()
        for o in objs:
            m.add_variable(o.index, o.sub)
        m.cob_id = lay.cob_id
        m.trans_type = tp.transmission
        m.enabled = True
        m.subscribe()              # registers m.on_message on the Network (no SDO traffic)
        maps[lay.cob_id] = m
    return net, maps


# --------------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------------

def summarize(ns_per_frame: list[float]) -> dict:
    best = min(ns_per_frame)
    med = statistics.median(ns_per_frame)
    return {"best_us": best / 1e3, "median_us": med / 1e3,
            "best_fps": 1e9 / best, "median_fps": 1e9 / med, "reps": len(ns_per_frame)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(DEFAULT_CONFIG), help="config with a cia402 source")
    ap.add_argument("--reps", type=int, default=15, help="repetitions per path (default 15)")
    ap.add_argument("--cycles", type=int, default=2000,
                    help="cycles (× 7 frames) per repetition (default 2000)")
    ap.add_argument("--distinct", type=int, default=64, help="distinct pre-built cycles (default 64)")
    ap.add_argument("--cpu", type=int, default=None, help="CPU to pin to (default: the last allowed)")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = ap.parse_args(argv)

    pin = pin_to_one_core(args.cpu)
    import numpy as np

    from gatewayd.cycle import CycleTrigger
    from gatewayd.canbus import BusRunner
    from gatewayd.drivers.cia402.frames import HEARTBEAT_BASE

    settings, src = load_drives_source(Path(args.config))
    period = settings.cycle.period_s
    t0 = time.time()

    def noop_mark(bit: int, t: float) -> None:
        pass

    drv, port, blocks = build_driver(settings, src, noop_mark)
    cycles = build_frames(src, args.distinct, t0, period)
    per_cycle = len(cycles[0])
    stream = [m for c in cycles for m in c]
    n_frames = args.cycles * per_cycle
    reps_of_stream = max(1, n_frames // len(stream))
    feed = stream * reps_of_stream
    n_frames = len(feed)

    # a driver whose handlers mark a real CycleTrigger (cycle callback: no-op)
    trig = CycleTrigger(per_cycle, lambda t, complete: None, period_s=period,
                        deadline_s=settings.cycle.deadline_s, idle_rate_hz=settings.cycle.idle_rate_hz)
    _, port_t, _ = build_driver(settings, src, trig.mark)

    runner = BusRunner(src.params.bus, opener=lambda: None, own_loop=False)
    runner.handlers.update(port.handlers)

    # canopen: scale factors = gatewayd's SI scale of each object, so .phys is SI like update()
    def scale_of(j: int, quantity: str) -> float:
        return {"position": float(drv.k_pos[j]), "velocity": float(drv.k_vel[j]),
                "current": float(drv.k_cur[j]), "torque": float(drv.k_tq[j]) if np.isfinite(drv.k_tq[j]) else 1.0
                }.get(quantity, 1)
    net, co_maps = build_canopen(src, scale_of)
    co_vars = {cob: tuple(m.map) for cob, m in co_maps.items()}
    co_on = {cob: m.on_message for cob, m in co_maps.items()}
    structs = {lay.cob_id: lay.struct.unpack_from for lay in drv.layouts}

    # ---- the paths: each runs the whole feed once and returns nothing ---------------------
    def p_handlers(feed=feed, get=port.handlers.get):
        for m in feed:
            h = get(m.arbitration_id)
            if h is not None:
                h(m)

    def p_dispatch(feed=feed, dispatch=runner.dispatch):
        for m in feed:
            dispatch(m)

    def p_trigger(feed=feed, get=port_t.handlers.get):
        for m in feed:
            h = get(m.arbitration_id)
            if h is not None:
                h(m)

    def p_struct(feed=feed, get=structs.get):
        for m in feed:
            u = get(m.arbitration_id)
            if u is not None:
                u(m.data)

    def p_co_msg(feed=feed, get=co_on.get):
        for m in feed:
            h = get(m.arbitration_id)
            if h is not None:
                h(m.arbitration_id, m.data, m.timestamp)

    def p_co_raw(feed=feed, get=co_on.get, vars_=co_vars):
        for m in feed:
            cob = m.arbitration_id
            h = get(cob)
            if h is not None:
                h(cob, m.data, m.timestamp)
                for v in vars_[cob]:
                    v.raw  # noqa: B018  (the property decodes: what is timed)

    def p_co_phys(feed=feed, get=co_on.get, vars_=co_vars):
        for m in feed:
            cob = m.arbitration_id
            h = get(cob)
            if h is not None:
                h(cob, m.data, m.timestamp)
                for v in vars_[cob]:
                    v.phys  # noqa: B018  (the property decodes: what is timed)

    def p_co_notify(feed=feed, notify=net.notify, vars_=co_vars):
        for m in feed:
            cob = m.arbitration_id
            notify(cob, m.data, m.timestamp)
            vs = vars_.get(cob)
            if vs is not None:
                for v in vs:
                    v.raw  # noqa: B018  (the property decodes: what is timed)

    # update(): feed one cycle (untimed), time update() alone; timestamps advance each cycle
    hb = [can.Message(arbitration_id=HEARTBEAT_BASE + nd.node_id, data=[0x05], is_extended_id=False)
          for nd in src.params.nodes]
    upd_cycles = min(args.cycles, 2000)

    clock = [time.time()]          # source time, monotonic across calls (so every cycle is new)
    sync_n = [0]

    def p_update():
        get = port.handlers.get
        tk = max(clock[0], time.time())
        total = 0
        pc = time.perf_counter_ns
        upd = drv.update
        for k in range(upd_cycles):
            c = cycles[k % len(cycles)]
            tk += period
            sync_n[0] += 1
            drv.on_sync(tk, sync_n[0])
            if k % 100 == 0:
                for m in hb:
                    m.timestamp = tk
                    get(m.arbitration_id)(m)
            for i, m in enumerate(c):
                m.timestamp = tk + 50e-6 * (i + 1)
                get(m.arbitration_id)(m)
            now = tk + 0.0004
            a = pc()
            upd(blocks, now)
            total += pc() - a
        clock[0] = tk
        return total / upd_cycles

    # timer overhead, for reading update() figures
    pc = time.perf_counter_ns
    ov = min(-pc() + pc() for _ in range(2000))

    paths = [
        ("gatewayd", "handlers", p_handlers),
        ("gatewayd", "dispatch", p_dispatch),
        ("gatewayd", "+trigger", p_trigger),
        ("canopen", "on_message", p_co_msg),
        ("canopen", "+.raw", p_co_raw),
        ("canopen", "+.phys", p_co_phys),
        ("canopen", "notify+.raw", p_co_notify),
        ("reference", "struct", p_struct),
    ]
    # warm-up (and a check that each path decodes what gatewayd decodes)
    for _, _, fn in paths:
        fn()
    p_update()
    check = _sanity(drv, co_maps, cycles)

    gc.collect()
    gc.freeze()
    results: dict[str, list[float]] = {f"{a} {b}": [] for a, b, _ in paths}
    upd_ns: list[float] = []
    for r in range(args.reps):
        order = paths if r % 2 == 0 else paths[::-1]
        for a, b, fn in order:
            t = time.perf_counter_ns()
            fn()
            results[f"{a} {b}"].append((time.perf_counter_ns() - t) / n_frames)
        upd_ns.append(p_update())

    summ = {k: summarize(v) for k, v in results.items()}
    upd_best, upd_med = min(upd_ns), statistics.median(upd_ns)

    # ---- report --------------------------------------------------------------------------
    print(f"PDO decode — {Path(args.config).name}: {len(src.params.nodes)} drives, {per_cycle} "
          f"TPDOs per cycle; {n_frames} frames × {args.reps} reps per path; {pin}; "
          f"Python {sys.version.split()[0]}")
    print(f"{'path':24s} {'best µs/fr':>10s} {'med µs/fr':>10s} {'best fr/s':>12s} {'med fr/s':>12s}")
    for k, s in summ.items():
        print(f"{k:24s} {s['best_us']:10.3f} {s['median_us']:10.3f} {s['best_fps']:12,.0f} "
              f"{s['median_fps']:12,.0f}")
    print(f"{'gatewayd update()':24s} {upd_best / 1e3:10.2f} {upd_med / 1e3:10.2f}   µs per cycle "
          f"({per_cycle} joints; timer overhead {ov} ns included)")
    h, d = summ["gatewayd handlers"], summ["gatewayd dispatch"]
    amort_b = h["best_us"] + upd_best / 1e3 / per_cycle
    amort_m = h["median_us"] + upd_med / 1e3 / per_cycle
    print(f"{'gatewayd handlers+upd/7':24s} {amort_b:10.3f} {amort_m:10.3f} {1e6 / amort_b:12,.0f} "
          f"{1e6 / amort_m:12,.0f}")
    # ratios: best/best (least noise-sensitive), and the median of per-repetition ratios
    # (both paths of a ratio ran back to back in the same repetition)
    R = results
    amort = [hv + u / per_cycle for hv, u in zip(R["gatewayd handlers"], upd_ns)]

    def ratio(num: list[float], den: list[float]) -> dict:
        return {"best": min(num) / min(den),
                "median": statistics.median(a / b for a, b in zip(num, den))}

    rat = {"canopen +.raw / gatewayd handlers": ratio(R["canopen +.raw"], R["gatewayd handlers"]),
           "canopen +.raw / gatewayd dispatch": ratio(R["canopen +.raw"], R["gatewayd dispatch"]),
           "canopen notify+.raw / gatewayd dispatch": ratio(R["canopen notify+.raw"],
                                                            R["gatewayd dispatch"]),
           "canopen +.phys / gatewayd handlers+upd/7": ratio(R["canopen +.phys"], amort)}
    print()
    print(f"gatewayd handlers: {h['best_fps']:,.0f} frames/s best, {h['median_fps']:,.0f} median; "
          f"target ≥ 100,000 frames/s: {'met' if h['median_fps'] >= 1e5 else 'NOT met'}")
    print(f"{'ratio (SPEC: ≥ 20×)':42s} {'best/best':>10s} {'median':>8s}")
    for k, v in rat.items():
        print(f"{k:42s} {v['best']:9.1f}× {v['median']:7.1f}×")
    main_r = rat["canopen +.raw / gatewayd handlers"]
    print(f"target ≥ 20× (canopen +.raw vs gatewayd handlers, best/best): "
          f"{'met' if main_r['best'] >= 20 else 'NOT met'} ({main_r['best']:.1f}×)")
    print(f"sanity: {check}")
    if args.json:
        co = summ["canopen +.raw"]
        summary = [
            _row("gatewayd decode (handlers), median", h["median_fps"], "frames/s", "≥ 100000",
                 h["median_fps"] >= 1e5),
            _row("gatewayd decode (BusRunner.dispatch), median", d["median_fps"], "frames/s"),
            _row("canopen PDO map + .raw, median", co["median_fps"], "frames/s"),
            _row("ratio canopen/gatewayd handlers, best/best", main_r["best"], "×", "≥ 20",
                 main_r["best"] >= 20),
            _row("ratio canopen/gatewayd handlers, median of reps", main_r["median"], "×", "≥ 20",
                 main_r["median"] >= 20),
            _row("gatewayd update() per cycle, median", upd_med / 1e3, "µs"),
        ]
        Path(args.json).write_text(json.dumps({
            "summary": summary, "paths": summ,
            "update_us": {"best": upd_best / 1e3, "median": upd_med / 1e3},
            "ratios": rat, "pin": pin, "frames_per_rep": n_frames, "sanity": check}, indent=2))
    return 0


def _row(metric: str, value: float, unit: str, target: str | None = None,
         met: bool | None = None) -> dict:
    """A summary row for bench/run_all.py."""
    return {"metric": metric, "value": value, "unit": unit, "target": target, "met": met}


def _sanity(drv, co_maps, cycles) -> str:
    """Feed the last cycle and compare gatewayd's raw tuples with canopen's .raw values."""
    bad = []
    for m in cycles[-1]:
        slot = next(s for s, lay in enumerate(drv.layouts) if lay.cob_id == m.arbitration_id)
        drv.ctx.bus(drv.params.bus).handlers[m.arbitration_id](m)
        co = co_maps[m.arbitration_id]
        co.on_message(m.arbitration_id, m.data, m.timestamp)
        if tuple(v.raw for v in co.map) != drv.raw[slot]:
            bad.append(f"0x{m.arbitration_id:03X}: {drv.raw[slot]} vs {[v.raw for v in co.map]}")
    if drv.malformed:
        bad.append(f"{drv.malformed} frames counted malformed")
    return "gatewayd and canopen decode identical raw values" if not bad else "MISMATCH " + "; ".join(bad)


if __name__ == "__main__":
    sys.exit(main())
