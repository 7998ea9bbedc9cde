"""FBG interrogator drivers against their emulators over real TCP sockets on 127.0.0.1.

Hyperion and sm130 each: wavelengths per grating, set-up queries, serial gaps, garbage,
disconnect / staleness / reconnection, pause, missing gratings, time source; config validation;
and the hyperion source inside a live Runtime publishing ``fbg/peaks``. No wall-time asserts:
every wait polls for a state with a generous deadline; staleness is checked at computed times.
"""
from __future__ import annotations

import math
import textwrap
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from conftest import wait_until
from gatewayd import codec
from gatewayd.drivers.base import DriverContext
from gatewayd.drivers.fbg.emulator import DEFAULT_GARBAGE, HyperionEmulator, Sm130Emulator
from gatewayd.drivers.fbg.frames import SM130_DEFAULT_GRANULARITY
from gatewayd.drivers.hyperion.driver import HyperionDriver, HyperionParams
from gatewayd.drivers.sm130.driver import Sm130Driver, Sm130Params
from gatewayd.state import StateStore

RATE = 200                     # scans/s of the emulators and the sm130 polling
T = 1.0 / RATE
GRATINGS = [{"name": f"f{fi + 1}_g{k + 1}", "channel": fi + 1, "nominal_nm": 1520.0 + 5.0 * k}
            for fi in range(3) for k in range(8)]                      # fbg_tendon: 3 fibres × 8
NOMINAL = np.array([g["nominal_nm"] for g in GRATINGS])
FAST = {"timeout_ms": 500, "reconnect_backoff_ms": {"min": 20, "max": 200}}


class FakePlant:
    """The emulator's plant contract: ``wavelengths_nm``, one per grating, in config order."""

    def __init__(self) -> None:
        self.wavelengths_nm = NOMINAL + np.linspace(-0.6, 0.6, len(NOMINAL))


@dataclass
class Pair:
    kind: str
    emu: Any
    drv: Any
    plant: FakePlant
    store: StateStore
    blk: Any
    marks: list = field(default_factory=list)

    @property
    def c(self) -> dict:
        return self.drv.counters

    @property
    def tol(self) -> float:
        return 0.0 if self.kind == "hyperion" else 0.5 / SM130_DEFAULT_GRANULARITY + 1e-9

    @property
    def group(self):
        return self.store.groups["gratings"]

    def scans_after(self, n: int, more: int = 3) -> None:
        wait_until(lambda: self.c["scans"] >= n + more, f"{more} more scans", info=self.health)

    def health(self, now: float | None = None) -> dict:
        return self.drv.health(time.time() if now is None else now)


def start_pair(kind: str, plant: FakePlant | None = None, emu_kw: dict | None = None, **params) -> Pair:
    plant = plant or FakePlant()
    channels = [g["channel"] for g in GRATINGS]
    kw = {"scan_rate_hz": RATE, **FAST, **params}
    if kind == "hyperion":
        emu = HyperionEmulator(channels, plant, command_port=0, stream_port=0, scan_rate_hz=RATE,
                               **(emu_kw or {}))
        emu.start()
        p = HyperionParams(gratings=GRATINGS, command_port=emu.command_port,
                           stream_port=emu.stream_port, **kw)
        cls = HyperionDriver
    else:
        emu = Sm130Emulator(channels, plant, port=0, scan_rate_hz=RATE, **(emu_kw or {}))
        emu.start()
        p = Sm130Params(gratings=GRATINGS, port=emu.port, **kw)
        cls = Sm130Driver
    drv = cls("fbg", p, DriverContext(bus=lambda name: None, cycle_period_s=0.001, clock=time.time))
    store = StateStore()
    (blk,) = store.blocks_for(drv.signals())
    store.freeze()
    pair = Pair(kind, emu, drv, plant, store, blk)
    drv.bind([lambda t: pair.marks.append((3, t))])
    drv.start()
    return pair


@pytest.fixture(params=["hyperion", "sm130"])
def kind(request) -> str:
    return request.param


@pytest.fixture
def pair(kind):
    p = start_pair(kind)
    yield p
    p.drv.stop()
    p.emu.stop()


def expected_peaks(wl: np.ndarray, channels: int) -> list[list[float]]:
    out = [[] for _ in range(channels)]
    for g, w in zip(GRATINGS, wl):
        if math.isfinite(w):
            out[g["channel"] - 1].append(float(w))
    return [sorted(c) for c in out]


# -------------------------------------------------------------------------------------------

def test_wavelengths_arrive_per_grating(pair):
    wait_until(pair.drv.has_data, "first scan", info=pair.health)
    pair.scans_after(0, 5)
    now = time.time()
    pair.drv.update([pair.blk], now)
    wl = pair.blk.field("wavelength")
    assert np.all(np.abs(wl - pair.plant.wavelengths_nm) <= pair.tol)
    lt = pair.drv._latest
    assert np.all(pair.blk.stamp == lt.stamp) and lt.stamp <= lt.t_rx
    assert pair.blk.ok.all()
    assert pair.group.fresh(lt.stamp).all()               # age 0: fresh
    assert pair.drv.time_source == "device"
    # the sample carries the interrogator's scan time: the emulator's time of that serial
    t_scan = dict(pair.emu.history)[lt.serial]
    assert lt.stamp == pytest.approx(t_scan, abs=1e-6)        # ns (Hyperion) / µs (sm130) fields
    # each scan marked cycle input bit 3 with its sample time
    bits = {b for b, _ in pair.marks}
    assert bits == {3}
    ts = [t for _, t in pair.marks]
    assert ts == sorted(ts) and len(ts) >= 5
    # the plant moves: the values follow
    pair.plant.wavelengths_nm = pair.plant.wavelengths_nm + 0.25
    target = pair.plant.wavelengths_nm

    def follows():
        pair.drv.update([pair.blk], time.time())
        return np.all(np.abs(pair.blk.field("wavelength") - target) <= pair.tol)
    wait_until(follows, "new wavelengths", info=pair.health)
    h = pair.health(pair.drv._latest.stamp)
    assert h["state"] == "ok", h
    c = h["counters"]
    assert c["dropped"] == c["malformed"] == c["missing_peaks"] == c["extra_peaks"] == 0
    assert c["reconnects"] == 0 and c["frames"] == c["scans"] > 0


def test_peaks_stream_values(pair):
    wait_until(pair.drv.has_data, "first scan", info=pair.health)
    assert list(pair.drv.streams()) == ["fbg/peaks"]
    lt = pair.drv._latest
    kw = pair.drv.stream_values(lt.stamp)["fbg/peaks"]
    assert kw["serial"] == lt.serial and kw["t"] == lt.stamp and kw["valid"] is True
    want = expected_peaks(pair.plant.wavelengths_nm, 4)
    assert [len(c) for c in kw["peaks"]] == [8, 8, 8, 0]
    for got, exp in zip(kw["peaks"], want):
        assert np.all(np.abs(np.asarray(got) - np.asarray(exp)) <= pair.tol)
    dec = codec.decode_peaks(codec.codec_for(pair.drv.streams()["fbg/peaks"]).binary(seq=7, **kw))
    assert dec["serial"] == lt.serial and dec["peaks"] == kw["peaks"] and dec["valid"]
    # peaks_stream: scan (default): each scan once
    if pair.drv._latest is lt:
        assert pair.drv.stream_values(lt.stamp) == {}
    wait_until(lambda: pair.drv._latest is not lt, "next scan")
    nxt = pair.drv.stream_values(time.time())["fbg/peaks"]
    assert nxt["serial"] > lt.serial


def test_peaks_stream_every_cycle():
    p = start_pair("hyperion", peaks_stream="cycle")
    try:
        wait_until(p.drv.has_data, "first scan", info=p.health)
        p.emu.pause()
        time.sleep(0.05)
        lt = p.drv._latest
        a = p.drv.stream_values(lt.stamp)["fbg/peaks"]
        b = p.drv.stream_values(lt.stamp + 3 * T)["fbg/peaks"]
        assert a["serial"] == b["serial"] == lt.serial      # repeated, same serial
        assert a["valid"] is True and b["valid"] is False   # and invalid once stale
    finally:
        p.drv.stop()
        p.emu.stop()


def test_setup_queries_answered(pair):
    wait_until(pair.drv.has_data, "first scan", info=pair.health)
    h = pair.health(pair.drv._latest.stamp)
    if pair.kind == "hyperion":
        cmds = [c for c, _ in pair.emu.commands]
        assert cmds[:4] == ["#GetDutChannelCount", "#GetMaximumPeakCountPerDutChannel",
                            "#SetLaserScanSpeed", "#GetLaserScanSpeed"]
        assert ("#SetLaserScanSpeed", str(RATE)) in pair.emu.commands
        assert h["device"] == {"channels": 4, "max_peaks_per_channel": 100, "scan_speed_hz": RATE}
    else:
        assert pair.emu.commands[0] == "#IDN?"
        assert set(pair.emu.commands[1:]) == {"#GET_DATA"}
        assert h["device"] == {"idn": Sm130Emulator.IDN}
    assert h["problems"] == []


def test_serial_gap_counted_as_dropped(pair):
    pair.scans_after(0, 3)
    assert pair.c["dropped"] == 0
    n = pair.c["scans"]
    pair.emu.drop_scans(2)
    wait_until(lambda: pair.c["dropped"] >= 2, "dropped scans", info=pair.health)
    pair.scans_after(n, 5)
    assert pair.c["dropped"] == 2
    assert pair.c["malformed"] == 0 and pair.c["reconnects"] == 0


def test_garbage_counted_and_stream_recovers(pair):
    pair.scans_after(0, 3)
    pair.emu.inject_garbage()
    wait_until(lambda: pair.c["malformed"] >= 1, "malformed", info=pair.health)
    n = pair.c["scans"]
    pair.scans_after(n, 5)
    assert pair.c["malformed"] == 1
    assert pair.c["garbage_bytes"] == len(DEFAULT_GARBAGE)
    assert pair.c["dropped"] == 0 and pair.c["reconnects"] == 0
    pair.drv.update([pair.blk], time.time())
    assert np.all(np.abs(pair.blk.field("wavelength") - pair.plant.wavelengths_nm) <= pair.tol)


def test_a_frame_claiming_64_kib_times_out_and_the_stream_recovers():
    """A consistent Hyperion header claiming 64 KiB of content, sent into the live stream: the
    real scans behind it would be swallowed as its content; the driver drops the partial frame
    after its time bound (frame_timeouts), resyncs and keeps its scans, without a reconnect."""
    from gatewayd.drivers.fbg import frames as ff
    p = start_pair("hyperion")
    try:
        p.scans_after(0, 3)
        claim = ff.encode_header(ff.STATUS_OK, 0, 0, (1 << 16) - 8) + ff.encode_peaks(9, 1.0, [[1530.0]] * 4)[:32]
        p.emu.inject_garbage(claim)
        wait_until(lambda: p.c["frame_timeouts"] >= 1, "the claimed frame timed out", 5.0, info=p.health)
        n = p.c["scans"]
        p.scans_after(n, 20)
        assert p.c["reconnects"] == 0
        assert p.c["dropped"] < 100           # a few ms of scans, not the ~0.4 s that 64 KiB take
        wait_until(lambda: p.health()["state"] == "ok", "ok again", 2.0, info=p.health)
    finally:
        p.drv.stop()
        p.emu.stop()


def test_disconnect_error_stale_then_reconnect(pair):
    pair.scans_after(0, 3)
    pair.emu.set_accepting(False)
    pair.emu.disconnect_all()
    wait_until(lambda: not pair.drv.connected, "disconnect seen", info=pair.health)
    h = pair.health()
    assert h["state"] == "error" and h["problems"][0].startswith("disconnected")
    wait_until(lambda: pair.c["connect_failures"] >= 1, "a refused reconnection", info=pair.health)
    t_last = pair.drv._latest.stamp
    pair.drv.update([pair.blk], time.time())
    assert np.all(pair.blk.stamp == t_last)             # no newer sample while the link is down
    # stale within two scan periods of the last scan
    assert not pair.group.fresh(t_last + 2 * T + 1e-6).any()
    assert pair.health(t_last + 2 * T + 1e-6)["state"] == "error"
    assert pair.c["reconnects"] == 0
    pair.emu.set_accepting(True)
    wait_until(lambda: pair.c["reconnects"] == 1 and pair.drv.connected, "reconnection", info=pair.health)
    wait_until(lambda: pair.drv._latest.stamp > t_last, "a new scan", info=pair.health)
    pair.drv.update([pair.blk], time.time())
    stamp = pair.blk.stamp.max()
    assert stamp > t_last and pair.group.fresh(stamp).all()
    assert pair.health(stamp)["state"] == "ok"
    assert pair.c["dropped"] == 0                        # the outage is a reconnection, not drops


def test_pause_goes_stale_and_recovers(pair):
    pair.scans_after(0, 3)
    pair.emu.pause()
    n = pair.c["scans"]
    time.sleep(0.05)
    t_last = pair.drv._latest.stamp
    assert pair.health(t_last + 2 * T + 1e-6)["state"] == "error"
    wait_until(lambda: pair.health()["state"] == "error", "stale health", info=pair.health)
    pair.emu.resume()
    pair.scans_after(n, 3)
    wait_until(lambda: pair.health(pair.drv._latest.stamp)["state"] == "ok", "ok again", info=pair.health)


def test_missing_grating(pair):
    pair.scans_after(0, 2)
    wl = pair.plant.wavelengths_nm.copy()
    wl[5] = math.nan                                    # the plant hides grating 6
    pair.plant.wavelengths_nm = wl
    wait_until(lambda: pair.drv._latest.missing == 1, "a missing grating", info=pair.health)
    pair.drv.update([pair.blk], time.time())
    assert math.isnan(pair.blk.field("wavelength")[5])
    assert pair.blk.ok.tolist() == [i != 5 for i in range(24)]
    lt = pair.drv._latest
    assert not pair.group.fresh(lt.stamp)[5] and pair.group.fresh(lt.stamp).sum() == 23
    h = pair.health(lt.stamp)
    assert h["state"] == "degraded" and h["missing_gratings"] == ["f1_g6"]
    assert h["counters"]["missing_peaks"] >= 1 and h["counters"]["extra_peaks"] == 0


def test_device_clock_far_off_uses_receive_time(kind):
    p = start_pair(kind, emu_kw={"clock_offset_s": -3600.0})
    try:
        wait_until(lambda: p.c["scans"] >= 3, "scans", info=p.health)
        lt = p.drv._latest
        assert p.drv.time_source == "receive" and p.c["clock_fallbacks"] >= 3
        assert lt.stamp == lt.t_rx
        assert p.health(lt.stamp)["clock_offset_ms"] == pytest.approx(3600e3, rel=1e-3)
    finally:
        p.drv.stop()
        p.emu.stop()


def test_nothing_listening_keeps_retrying(kind):
    from conftest import free_port
    port = free_port()
    if kind == "hyperion":
        drv = HyperionDriver("fbg", HyperionParams(gratings=GRATINGS, command_port=port,
                                                   stream_port=port, **FAST),
                             DriverContext(bus=lambda n: None, cycle_period_s=0.001, clock=time.time))
    else:
        drv = Sm130Driver("fbg", Sm130Params(gratings=GRATINGS, port=port, **FAST),
                          DriverContext(bus=lambda n: None, cycle_period_s=0.001, clock=time.time))
    drv.start()
    try:
        wait_until(lambda: drv.counters["connect_failures"] >= 3, "retries")
        h = drv.health(time.time())
        assert h["state"] == "error" and not drv.has_data() and drv.stream_values(time.time()) == {}
        assert "no data" in h["problems"] and h["last_error"]
    finally:
        drv.stop()
    assert drv._thread is None


def test_hyperion_set_scan_speed_refused():
    p = start_pair("hyperion", scan_rate_hz=50000)          # the emulator accepts ≤ 10 kHz
    try:
        wait_until(p.drv.has_data, "first scan", info=p.health)
        h = p.health(p.drv._latest.stamp)
        assert h["state"] == "degraded"
        assert any("#SetLaserScanSpeed 50000 refused" in x for x in h["problems"])
    finally:
        p.drv.stop()
        p.emu.stop()


def test_make_emulator_contract(kind):
    cls, params = ((HyperionDriver, HyperionParams(gratings=GRATINGS)) if kind == "hyperion"
                   else (Sm130Driver, Sm130Params(gratings=GRATINGS)))      # not started: no bind
    plant = FakePlant()
    emu = cls.make_emulator(params, None, plant, None, 0.001, joint_offset=7, may_step=True)
    assert emu.steps_plant is False
    emu.on_step(0.0, plant)
    assert emu.plant_steps == 1
    assert emu.scan_rate_hz == params.nominal_rate_hz
    if kind == "hyperion":
        assert (emu.command_port, emu.stream_port) == (51971, 51972)
    else:
        assert emu.port == 1852
    with pytest.raises(ValueError, match="wavelengths_nm"):
        cls.make_emulator(params, None, object(), None, 0.001)


# -------------------------------------------------------------------------------------------
# configuration
# -------------------------------------------------------------------------------------------

def _cfg(tmp_path, source: str) -> str:
    text = "robot: r1\nsources:\n" + textwrap.indent(textwrap.dedent(source), "  ")
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    return str(path)


def test_config_defaults(tmp_path):
    from gatewayd.settings import load_settings
    s = load_settings(_cfg(tmp_path, """\
        - name: fbg
          driver: hyperion
          scan_rate_hz: 1000
          gratings:
            - {name: a, channel: 1, nominal_nm: 1530}
            - {name: b, channel: 1, nominal_nm: 1535}
        - name: sm
          driver: sm130
          gratings: [{name: c, channel: 4, nominal_nm: 1550}]
        """))
    h, sm = s.sources[0].params, s.sources[1].params
    assert (h.host, h.command_port, h.stream_port, h.window_nm, h.cycle) == ("127.0.0.1", 51971, 51972, 1.5, True)
    assert h.max_age_s == pytest.approx(0.002) and h.reconnect_backoff_ms.min == 100
    assert (sm.port, sm.scan_rate_hz, sm.max_age_s) == (1852, 100.0, pytest.approx(0.02))


@pytest.mark.parametrize("source, line, message", [
    ("""\
     - name: fbg
       driver: hyperion
       gratings:
         - {name: a, channel: 1, nominal_nm: 1530}
         - {name: a, channel: 2, nominal_nm: 1530}
     """, 7, "grating name 'a' already used"),
    ("""\
     - name: fbg
       driver: hyperion
       gratings:
         - {name: a, channel: 1, nominal_nm: 1530}
         - {name: b, channel: 1, nominal_nm: 1532}
     """, 7, "windows of ±1.5 nm overlap"),
    ("""\
     - name: fbg
       driver: sm130
       gratings:
         - {name: a, channel: 5, nominal_nm: 1530}
     """, 6, "channels 1..4"),
    ("""\
     - name: fbg
       driver: hyperion
       reconnect_backoff_ms: {min: 500, max: 100}
       gratings: [{name: a, channel: 1, nominal_nm: 1530}]
     """, 5, "shorter than min"),
    ("""\
     - name: fbg
       driver: sm130
       portt: 1852
       gratings: [{name: a, channel: 1, nominal_nm: 1530}]
     """, 5, "portt"),
])
def test_config_errors_located(tmp_path, source, line, message):
    from gatewayd.settings import load_settings
    from gatewayd.yamlconf import ConfigError
    path = _cfg(tmp_path, source)
    with pytest.raises(ConfigError) as e:
        load_settings(path)
    assert any(p.startswith(f"{path}:{line}:") and message in p for p in e.value.problems), e.value.problems


# -------------------------------------------------------------------------------------------
# inside the runtime: cycles driven by scans, fbg/peaks published
# -------------------------------------------------------------------------------------------

def test_runtime_publishes_peaks(tmp_path):
    from gatewayd.runtime import Runtime
    from gatewayd.settings import load_settings
    plant = FakePlant()
    emu = HyperionEmulator([g["channel"] for g in GRATINGS], plant, command_port=0, stream_port=0,
                           scan_rate_hz=RATE)
    emu.start()
    grat = "\n".join(f"    - {{name: {g['name']}, channel: {g['channel']}, nominal_nm: {g['nominal_nm']}}}"
                     for g in GRATINGS)
    path = tmp_path / "fbg.yaml"
    path.write_text(f"""\
robot: tendon
cycle: {{rate_hz: {RATE}}}
sources:
  - name: fbg
    driver: hyperion
    command_port: {emu.command_port}
    stream_port: {emu.stream_port}
    scan_rate_hz: {RATE}
    max_age_ms: 50
    gratings:
{grat}
""")
    got: list[tuple[str, str, bytes]] = []
    rt = Runtime(load_settings(path), live=True, sink=lambda k, enc, b: got.append((k, enc, b)))
    rt.start()
    try:
        wait_until(lambda: sum(k.endswith("/fbg/peaks") for k, _, _ in got) >= 10, "published peaks")
        peaks = [codec.decode(enc, b) for k, enc, b in list(got) if k == "gatewayd/tendon/fbg/peaks"]
        serials = [p["serial"] for p in peaks]
        assert serials == sorted(serials)
        last = peaks[-1]
        assert [len(c) for c in last["peaks"]] == [8, 8, 8, 0]
        assert np.allclose(sorted(x for c in last["peaks"] for x in c), sorted(plant.wavelengths_nm))
        g = rt.state.groups["gratings"]
        assert g.names == [x["name"] for x in GRATINGS]
        wait_until(lambda: rt.trigger.cycles > 0, "cycles")
        assert np.array_equal(g.values["wavelength"], plant.wavelengths_nm)
        assert np.isfinite(g.stamp).all()
        wait_until(lambda: rt.health()["sources"]["fbg"]["counters"]["scans"] > 0, "health")
        assert rt.cycle_input_names == ["fbg/scan"]
    finally:
        rt.stop()
        emu.stop()
