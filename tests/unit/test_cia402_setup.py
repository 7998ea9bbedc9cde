"""Drive start-up over SDO/NMT (drivers.cia402_setup) against the emulated CANopen slaves.

One process, python-can ``virtual`` bus: the daemon side is a BusRunner + Cia402Driver with
``configure: true``; the drive side is the Cia402Emulator, whose nodes are canopen LocalNodes
loaded from config/devices/gatewayd-*.eds.
"""
from __future__ import annotations

import itertools
import math
import time

import can
import numpy as np
import pytest
from canopen.sdo import SdoAbortedError
from pydantic import ValidationError

from conftest import CONFIG, cia402_on_virtual, derived_config, wait_until
from gatewayd.drivers.base import DriverContext
from gatewayd.canbus import BusRunner
from gatewayd.drivers.cia402 import Cia402Driver, Cia402Params, NodeParams
from gatewayd.drivers.cia402.emulator import (
    Cia402Emulator, EmulatedDrive, make_local_node, od_get, od_put, pdo_mapping_guard,
)
from gatewayd.drivers.cia402.frames import (
    HB_OPERATIONAL, HB_PREOPERATIONAL, PDO_COB_INVALID, PDO_COB_NO_RTR, PROFILES, emcy_description,
)
from gatewayd.drivers.cia402.setup import MotorData, device_motor_data, reconcile
from gatewayd.yamlconf import LocatedError

_chan = itertools.count()

EPOS = {"name": "j1", "node_id": 1, "profile": "epos4", "counts_per_turn": 4096, "gear_ratio": 160,
        "torque_constant": 0.0705}
ELMO = {"name": "j2", "node_id": 2, "profile": "elmo", "counts_per_turn": 16384, "gear_ratio": 100,
        "torque_constant": 0.036, "rated_current_ma": 2000}


class ConstPlant:
    """Joint values that do not move: q, τ per joint (joint side, SI)."""

    def __init__(self, q, tau):
        self.q_meas = np.array(q, float)
        self.dq_meas = np.zeros(len(q))
        self.tau_joint_meas = np.array(tau, float)

    def step(self):
        pass


class Rig:
    """Daemon (driver on a BusRunner) and emulator on one virtual channel."""

    def __init__(self, nodes, *, emu_nodes=None, preconfigured=False, configure=True, before_start=None,
                 **params):
        self.channel = f"setup-{time.time_ns()}-{next(_chan)}"
        params.setdefault("max_age_ms", 100)      # health "stale" only on a real stall (shared CI)
        self.params = Cia402Params.model_validate({"bus": "can0", "configure": configure,
                                                   "nodes": nodes, **params})
        self.runner, self.drv, self.blocks = cia402_on_virtual(self.channel, self.params)
        en = [NodeParams.model_validate(n) for n in (emu_nodes or nodes)]
        self.plant = ConstPlant(np.linspace(0.7, -0.5, len(en)), np.linspace(3.0, -1.2, len(en)))
        self.emu_bus = can.Bus(interface="virtual", channel=self.channel)
        self.emu = Cia402Emulator(self.emu_bus, en, self.plant, period_s=1e-3, preconfigured=preconfigured)
        if before_start is not None:
            before_start(self)
        self.emu.start()
        # the runtime's order: open buses (kernel filters from the handlers), driver start,
        # then the receive loops
        self.runner.open()
        self.drv.start()
        self.runner.start()

    def wait_setup(self, timeout=5.0):
        assert self.drv.wait_setup(timeout), "set-up did not finish"
        return self.drv.setup.reports

    def node_health(self, name):
        """The node's health as the daemon reports it: the driver is updated each cycle, so the
        sample age is the last frame's, not that of the test's last :meth:`wait_data`."""
        now = time.time()
        if self.drv.has_data():
            self.drv.update(self.blocks, now)
        return self.drv.health(now)["nodes"][name]

    def wait_data(self, timeout=2.0):
        """Fresh data from every node; returns the converted block."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            now = time.time()
            self.drv.update(self.blocks, now)
            if self.drv.has_data() and np.all(now - self.blocks[0].stamp < 0.05):
                return self.blocks[0]
            time.sleep(0.01)
        raise AssertionError(f"no data: {self.drv.health(time.time())}")

    def close(self):
        self.emu.stop()
        self.drv.stop()
        self.runner.stop()
        self.emu_bus.shutdown()


@pytest.fixture
def rigs():
    made = []

    def make(*a, **kw):
        r = Rig(*a, **kw)
        made.append(r)
        return r
    yield make
    for r in made:
        r.close()


def until(pred, timeout=1.0):
    """Wait for ``pred()`` (unconfirmed services such as NMT take a receive-loop pass)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return bool(pred())


def _quantum_tau(p: dict) -> float:
    """Torque of one current unit at the joint."""
    i = 1e-3 if p["profile"] == "epos4" else p["rated_current_ma"] * 1e-6
    return i * p["gear_ratio"] * p["torque_constant"]


def _quantum_q(p: dict) -> float:
    return 2 * math.pi / (p["counts_per_turn"] * p["gear_ratio"])


# -- the start-up against the emulated EPOS4 and Elmo ----------------------------------------------
def test_configures_emulated_epos4_and_elmo(rigs):
    seen = {}

    def before(r):   # factory state: pre-operational, EDS default mapping (EPOS4 TPDO1 = statusword)
        d1, d2 = r.emu.drive(1), r.emu.drive(2)
        seen["nmt"] = (d1.nmt, d2.nmt)
        seen["1a00"] = [od_get(d1.node, 0x1A00, k) for k in range(3)]
        seen["1800"] = od_get(d1.node, 0x1800, 2)
    r = rigs([EPOS, ELMO], before_start=before)
    assert seen["nmt"] == (HB_PREOPERATIONAL, HB_PREOPERATIONAL)
    assert seen["1a00"] == [1, 0x60410010, 0] and seen["1800"] == 255

    reps = r.wait_setup()
    t0 = time.time()
    assert reps[1].status == "ok" and reps[2].status == "ok", (reps[1], reps[2])
    # SDO reads return the EDS / NodeParams values
    # (no rated current in the config: the EDS default 15 A; 0x6076 = 0x3001:01 · 0x3001:05)
    assert reps[1].raw == {"0x3001:01": 15000, "0x3001:05": 70500, "0x3010:01": 1024,
                           "0x3003:01": 160, "0x3003:02": 1, "0x6076:00": 1057500}
    assert reps[1].device.counts_per_turn == 4096 and reps[1].device.gear_ratio == 160
    assert reps[1].device.torque_constant == pytest.approx(0.0705)
    assert reps[2].raw == {"0x6075:00": 2000, "0x6076:00": 72}
    assert reps[1].identity["vendor_id"] == 0xFB and reps[2].identity["vendor_id"] == 0x9A
    assert reps[1].device_type == 0x00020192
    assert not reps[1].warnings and not reps[2].warnings
    # the remap landed in the LocalNode object dictionaries
    n1, n2 = r.emu.drive(1).node, r.emu.drive(2).node
    assert [od_get(n1, 0x1A00, k) for k in range(3)] == [2, 0x60640020, 0x30D10220]
    assert od_get(n1, 0x1800, 1) & 0x7FF == 0x181 and not od_get(n1, 0x1800, 1) & PDO_COB_INVALID
    assert od_get(n1, 0x1800, 2) == 1 and od_get(n1, 0x1800, 3) == 0
    assert [od_get(n1, 0x1A01, k) for k in range(3)] == [2, 0x60410010, 0x60610008]
    assert od_get(n1, 0x1801, 1) & 0x7FF == 0x281 and not od_get(n1, 0x1801, 1) & PDO_COB_INVALID
    assert od_get(n1, 0x1801, 2) == 255 and od_get(n1, 0x1801, 3) == 10     # 1 ms for event TPDOs
    assert [od_get(n2, 0x1A00, k) for k in range(4)] == [3, 0x60640020, 0x60780010, 0x60410010]
    assert od_get(n2, 0x1800, 2) == 1
    for n in (n1, n2):
        assert od_get(n, 0x1017) == 100
        for k in (2, 3):
            assert od_get(n, 0x1800 + k, 1) & PDO_COB_INVALID
    assert reps[1].remapped == [1, 2] and reps[2].remapped == [1]
    # NMT start: both operational, sending what is now mapped
    assert until(lambda: r.emu.drive(1).nmt == HB_OPERATIONAL and r.emu.drive(2).nmt == HB_OPERATIONAL)
    r.wait_data()
    assert [lay.struct.format for _, lay in r.emu.drive(1).tpdos] == ["<ii", "<Hb"]
    assert [lay.struct.format for _, lay in r.emu.drive(2).tpdos] == ["<ihH"]
    blk = r.wait_data()
    assert time.time() - t0 < 3
    q, tau = blk.field("q"), blk.field("tau")
    for j, p in enumerate((EPOS, ELMO)):
        assert abs(q[j] - r.plant.q_meas[j]) <= _quantum_q(p)
        assert abs(tau[j] - r.plant.tau_joint_meas[j]) <= _quantum_tau(p)
    h = r.drv.health(time.time())
    assert h["nodes"]["j1"]["setup"] == "ok" and h["nodes"]["j2"]["setup"] == "ok"
    md = h["nodes"]["j1"]["motor_data"]["torque_constant"]
    assert md == {"used": 0.0705, "config": 0.0705, "device": pytest.approx(0.0705), "source": "config"}
    assert h["nodes"]["j2"]["setup_detail"]["identity"]["vendor_id"] == "0x0000009A"
    assert r.drv.malformed == 0


@pytest.mark.parametrize("trust", [False, True])
def test_motor_data_mismatch_warns_and_picks_config_or_device(rigs, trust):
    # the drives hold k_t 3 % higher (EPOS4) and a rated current 5 % higher (Elmo) than the config
    emu_nodes = [{**EPOS, "torque_constant": 0.0705 * 1.03}, {**ELMO, "rated_current_ma": 2100}]
    nodes = [{**EPOS, "trust_device": trust}, {**ELMO, "trust_device": trust}]
    r = rigs(nodes, emu_nodes=emu_nodes)
    reps = r.wait_setup()
    assert reps[1].status == "ok" and reps[2].status == "ok"
    (w1,), (w2,) = reps[1].warnings, reps[2].warnings
    assert w1.startswith("torque_constant: device 0.072615 vs config 0.0705 (+3.0 %)")
    assert w2.startswith("rated_current_ma: device 2100 vs config 2000 (+5.0 %)")
    used = "device value used (trust_device)" if trust else "config value used"
    assert w1.endswith(used) and w2.endswith(used)
    assert reps[1].used.torque_constant == pytest.approx(0.072615 if trust else 0.0705)
    assert reps[2].used.rated_current_ma == (2100 if trust else 2000)
    blk = r.wait_data()
    tau = blk.field("tau")
    truth = r.plant.tau_joint_meas
    if trust:      # converted with the drive's own data: the plant's torque
        assert abs(tau[0] - truth[0]) <= _quantum_tau(EPOS) * 1.03
        assert abs(tau[1] - truth[1]) <= _quantum_tau(ELMO) * 1.05
    else:          # converted with the config's: off by the mismatch
        assert tau[0] == pytest.approx(truth[0] / 1.03, abs=_quantum_tau(EPOS))
        assert tau[1] == pytest.approx(truth[1] / 1.05, abs=_quantum_tau(ELMO))
    # the heartbeat shows "operational" within one producer period of the NMT start
    assert until(lambda: not r.node_health("j1")["problems"], 1.0), r.node_health("j1")["problems"]
    h = r.drv.health(time.time())
    n1 = h["nodes"]["j1"]
    assert n1["setup_warnings"] == [w1] and n1["motor_data"]["torque_constant"]["source"] == \
        ("device" if trust else "config")
    if not trust:       # decoded torques are doubtful: the node and the source are degraded
        assert n1["state"] == "degraded" and h["state"] in ("degraded", "error")


def test_motor_data_within_one_percent_is_quiet(rigs):
    r = rigs([EPOS], emu_nodes=[{**EPOS, "torque_constant": 0.0705 * 1.008}])
    rep = r.wait_setup()[1]
    assert rep.status == "ok" and not rep.warnings and rep.used.torque_constant == 0.0705


def test_lost_sdo_responses_are_sent_again_within_sdo_retries(rigs):
    """A node that answered its probe and then loses responses (a loaded bus or machine): each
    timed-out request is sent again, up to ``sdo_retries`` times; one more lost fails that node's
    set-up at its step, and NMT start is still sent."""
    def drop(n):
        def before(r):
            r.emu.drive(1).sdo_drop = (6, n)      # probe and identity answered, then n lost
        return before
    r = rigs([EPOS], before_start=drop(2), sdo_timeout_ms=50)
    rep = r.wait_setup(5)[1]
    assert rep.status == "ok" and rep.sdo_retried == 2, (rep.status, rep.notes)
    assert od_get(r.emu.drive(1).node, 0x1A00, 1) != 0          # remapped all the same
    assert r.node_health("j1")["setup_detail"]["sdo_retried"] == 2
    assert until(lambda: r.emu.drive(1).nmt == HB_OPERATIONAL)

    r = rigs([EPOS], before_start=drop(3), sdo_timeout_ms=50, sdo_retries=2)
    rep = r.wait_setup(5)[1]
    assert rep.status.startswith("failed: ") and "SDO" in rep.status, rep.status
    assert not rep.status.startswith("failed: probe"), rep.status
    assert rep.sdo_retried == 2 and "NMT start sent after the failure" in rep.notes
    assert until(lambda: r.emu.drive(1).nmt == HB_OPERATIONAL)


def test_node_without_sdo_fails_setup_and_keeps_its_data(rigs):
    def before(r):
        r.emu.drive(2).sdo_enabled = False        # answers NMT and sends TPDOs, never SDO
    # drives commissioned beforehand (operational, mapped as the config says)
    r = rigs([EPOS, ELMO], preconfigured=True, before_start=before, sdo_timeout_ms=50)
    t0 = time.time()
    reps = r.wait_setup(3)
    assert time.time() - t0 < 2.5                  # bounded: 2 probe attempts of 50 ms for node 2
    assert reps[1].status == "ok"
    assert reps[2].status.startswith("failed: probe: no SDO response from node 2")
    h2 = r.node_health("j2")
    assert h2["setup"].startswith("failed: ") and h2["setup"] == reps[2].status
    assert r.emu.drive(2).nmt == HB_OPERATIONAL       # never sent pre-operational
    assert r.emu.sdo_requests >= 2
    blk = r.wait_data()                                # data still flows, converted with config
    assert abs(blk.field("q")[1] - r.plant.q_meas[1]) <= _quantum_q(ELMO)
    assert until(lambda: not r.node_health("j2")["problems"], 1.0), r.node_health("j2")["problems"]
    h2 = r.node_health("j2")
    assert h2["state"] == "degraded"
    assert h2["motor_data"]["rated_current_ma"]["source"] == "config"


def test_refused_remap_fails_setup_but_starts_the_node(rigs):
    def before(r):   # the EPOS4 refuses to map 0x30D1:02 (a firmware without it in PDOs)
        r.emu.drive(1).node.object_dictionary[0x30D1][2].pdo_mappable = False
    r = rigs([EPOS], before_start=before)
    rep = r.wait_setup()[1]
    assert rep.status.startswith("failed: TPDO remap: TPDO1 entry 2 (current_actual 0x30D10220): "
                                 "Code 0x06040041"), rep.status
    assert "NMT start sent after the failure" in rep.notes
    assert until(lambda: r.emu.drive(1).nmt == HB_OPERATIONAL)    # never left pre-operational
    assert r.node_health("j1")["setup"] == rep.status


def test_unlisted_tpdos_are_invalidated(rigs):
    only_tpdo1 = {**EPOS, "tpdos": [{"number": 1, "objects": ["position_actual", "current_actual"]}]}
    # drives commissioned with the default EPOS4 set (TPDO1 + TPDO2)
    r = rigs([only_tpdo1], emu_nodes=[EPOS], preconfigured=True)
    rep = r.wait_setup()[1]
    assert rep.status == "ok" and rep.remapped == [1] and rep.disabled == [2]
    assert od_get(r.emu.drive(1).node, 0x1801, 1) == 0x281 | PDO_COB_INVALID | PDO_COB_NO_RTR
    assert until(lambda: [lay.cob_id for _, lay in r.emu.drive(1).tpdos] == [0x181])


def test_emcy_on_fault_and_clear(rigs):
    r = rigs([EPOS, ELMO])
    r.wait_setup()
    r.wait_data()
    r.emu.fault(2, 0x2310, 0x02, manufacturer=b"\x00\x00\x00\x2a\x00")
    deadline = time.time() + 2
    while time.time() < deadline:
        r.drv.update(r.blocks, time.time())
        h = r.node_health("j2")
        if "emcy" in h and h["drive_state"] == "fault":
            break
        time.sleep(0.01)
    e = h["emcy"]
    assert e["code"] == "0x2310" and e["register"] == 0x03 and e["description"] == "current"
    assert e["register_bits"] == ["generic", "current"] and e["manufacturer"] == "000000" + "2a00"
    assert "drive fault" in h["problems"] and h["state"] == "error"
    assert od_get(r.emu.drive(2).node, 0x1001) == 0x03
    r.emu.clear_fault(2)
    deadline = time.time() + 2
    while time.time() < deadline:
        r.drv.update(r.blocks, time.time())
        h = r.node_health("j2")
        if h["emcy"]["code"] == "0x0000" and h["drive_state"] == "operation_enabled":
            break
        time.sleep(0.01)
    assert h["emcy"]["description"] == "error reset / no error" and h["emcy"]["count"] == 1
    assert od_get(r.emu.drive(2).node, 0x1001) == 0


def test_statusword_fault_sends_emcy(rigs):
    r = rigs([ELMO])
    r.wait_setup()
    r.wait_data()
    r.emu.drive(2).statusword = 0x0218            # the drive faults by itself
    deadline = time.time() + 2
    while time.time() < deadline and "emcy" not in r.node_health("j2"):
        time.sleep(0.01)
    assert r.node_health("j2")["emcy"]["code"] == "0x1000"


def test_without_configure_nothing_is_sent(rigs):
    r = rigs([EPOS, ELMO], configure=False, preconfigured=True)
    assert r.drv.setup is None and r.drv.wait_setup(0)
    r.wait_data()
    assert r.emu.sdo_requests == 0
    assert 0x581 not in r.runner.handlers and "setup" not in r.node_health("j1")


def test_sdo_response_ids_are_in_the_kernel_filters():
    p = Cia402Params.model_validate({"bus": "can0", "configure": True, "nodes": [EPOS, ELMO]})
    runner = BusRunner("can0", lambda: None)
    drv = Cia402Driver("drives", p, DriverContext(bus=lambda n: runner, cycle_period_s=1e-3, clock=time.time))
    drv.bind([lambda t: None] * len(drv.cycle_inputs()))
    assert {0x581, 0x582} <= set(drv.filters()) and {0x581, 0x582} <= set(runner.handlers)


# -- the whole runtime, arm7 with configure: true ---------------------------------------------------
def test_runtime_and_simulator_configure_arm7(tmp_path):
    from gatewayd.runtime import Runtime
    from gatewayd.settings import load_settings
    from gatewayd.sim import Simulator

    def patch(d):
        d["sources"][0]["configure"] = True
    s = load_settings(derived_config(tmp_path, patch=patch))
    channel = f"setup-rt-{time.time_ns()}"
    virtual = lambda name, cfg: can.Bus(interface="virtual", channel=channel)  # noqa: E731
    rt = Runtime(s, session=None, bus_factory=virtual)
    sim = Simulator(s, virtual)
    emu = sim.emulators[0]
    assert not emu.preconfigured and all(d.nmt == HB_PREOPERATIONAL for d in emu.drives)
    sim.start()
    rt.start()
    try:
        drv = rt.drivers[0]
        assert drv.wait_setup(10)
        deadline = time.time() + 10
        while time.time() < deadline:
            h = rt.health()
            if h["sources"]["drives"]["state"] == "ok":
                break
            time.sleep(0.05)
        nodes = h["sources"]["drives"]["nodes"]
        assert all(n["setup"] == "ok" for n in nodes.values()), {k: n["setup"] for k, n in nodes.items()}
        assert h["sources"]["drives"]["state"] == "ok", nodes
        assert od_get(emu.drive(1).node, 0x1A00, 2) == 0x30D10220
        assert od_get(emu.drive(5).node, 0x1A00, 2) == 0x60780010
        assert until(lambda: all(d.nmt == HB_OPERATIONAL for d in emu.drives))
    finally:
        sim.stop()
        rt.stop()


# -- the pieces -------------------------------------------------------------------------------------
def test_reconcile_policy():
    cfg = MotorData(4096, 160, 0.0705, None, None)
    dev = MotorData(4096, 160, 0.0730, 3000, 0.219)
    rc = reconcile(cfg, dev)
    assert rc.used.torque_constant == 0.0705 and rc.source["torque_constant"] == "config"
    assert rc.used.rated_current_ma == 3000 and rc.source["rated_current_ma"] == "device"
    assert len(rc.mismatches) == 1 and "+3.5 %" in rc.mismatches[0]
    rc = reconcile(cfg, dev, trust_device=True)
    assert rc.used.torque_constant == 0.0730 and rc.source["torque_constant"] == "device"
    rc = reconcile(cfg, MotorData())                   # nothing read: the config throughout
    assert rc.used == cfg and not rc.mismatches


def test_device_motor_data_units():
    md = device_motor_data("epos4", {(0x3001, 1): 4760, (0x3001, 5): 107746, (0x3010, 1): 800,
                                     (0x3003, 1): 26, (0x3003, 2): 1, (0x6076, 0): 512871})
    assert md.counts_per_turn == 3200 and md.gear_ratio == 26
    assert md.torque_constant == pytest.approx(0.107746) and md.rated_torque == pytest.approx(0.512871)
    md = device_motor_data("epos4", {(0x3001, 1): 4760, (0x3001, 5): 107746, (0x3003, 1): 0})
    assert md.gear_ratio is None and md.rated_torque == pytest.approx(0.512871, rel=1e-6)
    md = device_motor_data("elmo", {(0x6075, 0): 2000, (0x6076, 0): 300})
    assert md.rated_current_ma == 2000 and md.rated_torque == pytest.approx(0.3)


def test_config_keys_are_validated():
    with pytest.raises((LocatedError, ValidationError), match="transmission types 1, 254, 255"):
        Cia402Params.model_validate({"bus": "can0", "configure": True, "nodes": [
            {**ELMO, "tpdos": [{"number": 1, "objects": ["position_actual"], "transmission": 2}]}]})
    Cia402Params.model_validate({"bus": "can0", "configure": False, "nodes": [   # not configured: ok
        {**ELMO, "tpdos": [{"number": 1, "objects": ["position_actual"], "transmission": 2}]}]})
    with pytest.raises((LocatedError, ValidationError), match="heartbeat_timeout_ms must be longer"):
        Cia402Params.model_validate({"bus": "can0", "configure": True, "heartbeat_producer_ms": 400,
                                     "nodes": [EPOS]})
    with pytest.raises((LocatedError, ValidationError), match="switches the drives' heartbeat off"):
        Cia402Params.model_validate({"bus": "can0", "configure": True, "heartbeat_producer_ms": 0,
                                     "nodes": [EPOS]})
    p = Cia402Params.model_validate({"bus": "can0", "nodes": [EPOS]})
    assert p.configure is False and p.heartbeat_producer_ms == 100 and not p.nodes[0].trust_device


def test_arm7_config_still_loads_without_configure():
    from gatewayd.settings import load_settings
    p = load_settings(CONFIG / "arm7.yaml").sources[0].params
    assert p.configure is False


# -- the emulator's object dictionary ---------------------------------------------------------------
@pytest.mark.parametrize("profile", ["epos4", "elmo"])
def test_project_eds_has_every_mappable_object_of_the_profile(profile):
    node = make_local_node(profile, 9)
    od = node.object_dictionary
    for o in PROFILES[profile].values():
        var = od[o.index] if o.sub == 0 and o.index not in (0x30D1, 0x30D2, 0x30D3) else od[o.index][o.sub]
        assert var.pdo_mappable and len(var) == o.bits and var.readable, o
    for idx in (0x1000, 0x1001, 0x1017, 0x1018, 0x1800, 0x1803, 0x1A00, 0x1A03, 0x6076):
        assert idx in od
    assert od_get(node, 0x1800, 1) & 0x7FF == 0x189          # $NODEID substituted
    assert (0x1800 in od and 5 in od[0x1800]) == (profile == "elmo")    # EPOS4: no event timer
    assert (0x6075 in od) == (profile == "elmo") and (0x3001 in od) == (profile == "epos4")


def test_mapping_guard_refuses_what_a_slave_refuses():
    node = make_local_node("epos4", 1)
    node.add_write_callback(pdo_mapping_guard(node))

    def write(index, sub, value, size):
        node.set_data(index, sub, value.to_bytes(size, "little"), check_writable=True)

    def aborts(code, *a):
        with pytest.raises(SdoAbortedError) as e:
            write(*a)
        assert e.value.code == code

    aborts(0x08000022, 0x1A00, 0, 0, 1)                     # TPDO1 valid: no mapping change
    write(0x1800, 1, 0x181 | PDO_COB_INVALID, 4)
    aborts(0x08000022, 0x1A00, 1, 0x60640020, 4)            # entries need :00 = 0 first
    write(0x1A00, 0, 0, 1)
    aborts(0x06040041, 0x1A00, 1, 0x60640010, 4)            # wrong size
    aborts(0x06040041, 0x1A00, 1, 0x30010120, 4)            # 0x3001:01 is "rww": RPDO-mappable only
    aborts(0x06020000, 0x1A00, 1, 0x60780010, 4)            # EPOS4 has no 0x6078
    for k in (1, 2, 3):
        write(0x1A00, k, 0x60640020, 4)
    aborts(0x06040042, 0x1A00, 0, 3, 1)                     # 96 bits
    write(0x1A00, 0, 2, 1)
    write(0x1800, 1, 0x181, 4)
    aborts(0x06090030, 0x1800, 1, 0x191, 4)                 # new COB-ID while valid


def test_elmo_refuses_other_transmission_types():
    d = EmulatedDrive(NodeParams.model_validate(ELMO))
    with pytest.raises(SdoAbortedError):
        d.node.set_data(0x1800, 2, bytes([5]), check_writable=True)
    d.node.set_data(0x1800, 2, bytes([254]), check_writable=True)


def test_emulator_sends_as_mapped_and_compiles_on_change_only(monkeypatch):
    d = EmulatedDrive(NodeParams.model_validate(EPOS))
    compiles = []
    orig = d._compile
    monkeypatch.setattr(d, "_compile", lambda: (compiles.append(1), orig()))
    for _ in range(50):
        (m1,) = d.frames(0.1, 0.0, 1.0, 0.0, sync=True)[:1]
    assert not compiles and len(m1.data) == 8
    n = d.node     # remap TPDO1 to {position, statusword} by SDO-equivalent writes
    for idx, sub, val, size in ((0x1800, 1, 0x181 | PDO_COB_INVALID, 4), (0x1A00, 0, 0, 1),
                                (0x1A00, 1, 0x60640020, 4), (0x1A00, 2, 0x60410010, 4),
                                (0x1A00, 0, 2, 1), (0x1800, 1, 0x181, 4)):
        n.set_data(idx, sub, val.to_bytes(size, "little"), check_writable=True)
    frames = d.frames(0.1, 0.0, 1.0, 0.001, sync=True)
    assert len(compiles) == 1
    m = next(f for f in frames if f.arbitration_id == 0x181)
    assert len(m.data) == 6 and int.from_bytes(m.data[4:6], "little") == 0x0237
    for _ in range(20):
        d.frames(0.1, 0.0, 1.0, 0.002, sync=True)
    assert len(compiles) == 1
    # every n-th SYNC for transmission type n
    od_put(n, 0x1800, 2, 3)
    d._mapping_changed = True
    sent = sum(any(f.arbitration_id == 0x181 for f in d.frames(0.1, 0, 1.0, 0.01, sync=True))
               for _ in range(9))
    assert sent == 3


def test_emcy_description_classes():
    assert emcy_description(0x2310) == "current"
    assert emcy_description(0x8130) == "life guard / heartbeat error"
    assert emcy_description(0x8611) == "monitoring"
    assert emcy_description(0xFF01) == "device specific"


def test_bus_never_open_fails_every_node_quickly():
    """As in log replay: the bus is never opened; the start-up gives up after 1 s, never raises."""
    p = Cia402Params.model_validate({"bus": "can0", "configure": True, "nodes": [EPOS, ELMO]})
    runner = BusRunner("can0", lambda: None, own_loop=False)
    drv = Cia402Driver("drives", p, DriverContext(bus=lambda n: runner, cycle_period_s=1e-3, clock=time.time))
    drv.bind([lambda t: None] * len(drv.cycle_inputs()))
    t0 = time.time()
    drv.start()
    assert drv.wait_setup(5) and time.time() - t0 < 2.5
    drv.stop()
    for rep in drv.setup.reports.values():
        assert rep.status == "failed: probe: cannot send on the bus: bus can0 is not open"
    assert drv.health(time.time())["nodes"]["j2"]["setup"].startswith("failed: probe")


def test_a_malformed_sdo_request_is_counted_and_the_drive_keeps_answering():
    """0x601 with 00 01 02 … 07 (no valid command specifier) raises inside canopen's SDO server:
    the emulator counts it and still obeys NMT and answers SDO afterwards."""
    import canopen
    channel = f"sdo-fuzz-{time.time_ns()}"
    emu_bus = can.Bus(interface="virtual", channel=channel)
    emu = Cia402Emulator(emu_bus, [NodeParams.model_validate(EPOS)], ConstPlant([0.1], [1.0]),
                         period_s=1e-3, preconfigured=True)
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    node = net.add_node(1, canopen.ObjectDictionary())
    emu.start()
    try:
        net.send_message(0x601, bytes(range(8)))
        wait_until(lambda: emu.rx_errors, "the malformed request counted", 3.0)
        node.nmt.state = "STOPPED"                                   # NMT stop to node 1
        deadline = time.monotonic() + 3.0
        seen = None
        while time.monotonic() < deadline and seen != "STOPPED":   # the drive's own heartbeat
            seen = node.nmt.wait_for_heartbeat(0.5)
        assert seen == "STOPPED", "NMT not obeyed after the malformed request"
        assert (emu.rx_errors, emu.sdo_requests) == (1, 1)
        assert int.from_bytes(node.sdo.upload(0x1000, 0), "little") != 0   # device type answered
    finally:
        emu.stop()
        net.disconnect()
        emu_bus.shutdown()
