"""Conformance of the driver with maxon's own EPOS4 device file.

maxon's DCF of an EPOS4 50/15 with an EC 90 flat motor and a GP 52 C gear
(../shared/devices/maxon-epos4-50-15/, BSD-3; not part of the project: skipped when absent) is
loaded into a canopen ``LocalNode``; the driver configures it over a virtual bus (SDO reads of the
motor data, TPDO remap, heartbeat producer, NMT start), the LocalNode sends its TPDOs as now
mapped, and the driver's own struct decoding must give q, current and τ = gear · k_t · I.
Quirks of the file that the driver has to live with are pinned here (docs/canopen.md).
"""
from __future__ import annotations

import itertools
import math
import time
from pathlib import Path

import canopen
import pytest
from canopen.objectdictionary import ODVariable, import_od

from conftest import cia402_on_virtual
from gatewayd.drivers.cia402 import Cia402Params
from gatewayd.drivers.cia402.emulator import make_local_node, od_get, od_put, pdo_mapping_guard
from gatewayd.drivers.cia402.frames import PDO_COB_INVALID, PROFILES

DCF = (Path(__file__).resolve().parents[2].parent / "shared" / "devices" / "maxon-epos4-50-15"
       / "epos4_50_15_node1.dcf")

pytestmark = pytest.mark.skipif(not DCF.exists(), reason=f"{DCF} absent (../shared not present)")

_chan = itertools.count()

# what the DCF says about the drive train (and what the config of such a joint holds)
NOMINAL_MA, KT_UNM_PER_A, GEAR, PULSES = 4760, 107746, 26, 800
NODE = {"name": "j1", "node_id": 1, "profile": "epos4", "counts_per_turn": 4 * PULSES,
        "gear_ratio": GEAR, "torque_constant": KT_UNM_PER_A * 1e-6, "rated_current_ma": NOMINAL_MA}


def _var(od, index, sub):
    obj = od[index]
    return obj if isinstance(obj, ODVariable) else obj[sub]


def test_dcf_node_id_and_quirks():
    od = import_od(str(DCF))
    assert od.node_id == 1                                   # [DeviceComissioning] NodeID
    assert od[0x1000].value == 0x00020192                    # CiA 402 servo drive
    assert od[0x1018][1].value == 0x000000FB                 # maxon
    # TPDO parameters have no event timer sub-index (highest sub-index 3)
    for k in range(4):
        assert od[0x1800 + k][0].value == 3 and 5 not in od[0x1800 + k]
    # the file's values differ from the factory defaults: TPDO1..4 all valid, type 1 (SYNC);
    # the defaults say only TPDO1 valid (RTR not allowed), type 255
    assert [od[0x1800 + k][1].value for k in range(4)] == [0x181, 0x281, 0x381, 0x481]
    assert [od[0x1800 + k][2].value for k in range(4)] == [1, 1, 1, 1]
    assert od[0x1800][1].default == 0x40000181 and od[0x1801][1].default == 0xC0000281
    assert od[0x1800][2].default == 255
    # mappings as the file has them: TPDO2 is {0x606B velocity demand, 0x606C velocity actual}
    # (not {0x6064, 0x606B}); TPDO3 {0x6064, 0x30D3:01}; up to 12 entries per map
    assert [od[0x1A00][i].value for i in range(3)] == [2, 0x60410010, 0x60610008]
    assert [od[0x1A01][i].value for i in range(3)] == [2, 0x606B0020, 0x606C0020]
    assert [od[0x1A02][i].value for i in range(3)] == [2, 0x60640020, 0x30D30120]
    assert od[0x1A00][0].max == 12 and len(od[0x1A00]) == 13
    # motor data: 0x3001:01 is "rww" (RPDO-mappable, readable by SDO), 0x3001:05 "rw", u32
    assert od[0x3001][1].access_type == "rww" and od[0x3001][1].pdo_mappable and od[0x3001][1].readable
    assert od[0x3001][5].access_type == "rw" and not od[0x3001][5].pdo_mappable
    assert od[0x3001][1].value == NOMINAL_MA and od[0x3001][5].value == KT_UNM_PER_A
    assert od[0x6076].value == 512871 == round(NOMINAL_MA * KT_UNM_PER_A / 1000)   # µN·m
    assert od[0x3003][1].value == GEAR and od[0x3003][2].value == 1
    assert od[0x3010][1].value == PULSES and sorted(od[0x3010].subindices) == [0, 1, 2, 4]  # gap at :03
    # 0x30D1 current actual values: ARRAY of INTEGER32, read-only, TPDO-mappable
    assert isinstance(od[0x30D1], canopen.objectdictionary.ODArray)
    for sub in (1, 2):
        v = od[0x30D1][sub]
        assert v.data_type == 0x4 and v.access_type == "ro" and v.pdo_mappable
    assert 0x6075 not in od and 0x6078 not in od           # no CiA 402 current objects
    assert od[0x1017].value == 0 and od[0x1017].data_type == 0x6   # no heartbeat until set
    assert od[0x60A9].value == 0x00B44700                  # velocity unit: rpm (driver default)


def test_driver_vocabulary_is_mappable_in_the_dcf():
    od = import_od(str(DCF))
    for o in PROFILES["epos4"].values():
        v = _var(od, o.index, o.sub)
        assert v.pdo_mappable and v.readable and len(v) == o.bits, o
        assert v.access_type not in ("rww", "wo"), o


def test_project_eds_agrees_with_the_dcf():
    """The emulator's EPOS4 (config/devices/gatewayd-epos4.eds) types its objects like maxon."""
    dcf = import_od(str(DCF), 1)
    eds = make_local_node("epos4", 1).object_dictionary
    checked = 0
    for obj in eds.values():
        subs = [obj] if isinstance(obj, ODVariable) else [obj[s] for s in obj.subindices if s != 0]
        for v in subs:
            if v.index not in dcf:
                continue
            d = _var(dcf, v.index, v.subindex)
            assert (v.data_type, v.access_type, v.pdo_mappable) == \
                   (d.data_type, d.access_type, d.pdo_mappable), (hex(v.index), v.subindex)
            checked += 1
    assert checked > 50


class DcfRig:
    def __init__(self, node: dict, **params):
        self.channel = f"dcf-{time.time_ns()}-{next(_chan)}"
        # the device: maxon's DCF in a LocalNode, on its own canopen Network (with Notifier),
        # with a slave's checks on PDO mapping writes
        self.net = canopen.Network()
        self.net.connect(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.local = canopen.LocalNode(1, import_od(str(DCF)))
        self.local.add_write_callback(pdo_mapping_guard(self.local))
        self.net.add_node(self.local)
        # the daemon
        self.params = Cia402Params.model_validate({"bus": "can0", "configure": True, "nodes": [node],
                                                   **params})
        self.runner, self.drv, self.blocks = cia402_on_virtual(self.channel, self.params)
        self.runner.open()
        self.drv.start()
        self.runner.start()

    def transmit(self, number: int, values: dict[tuple[int, int], int]) -> None:
        """The LocalNode sends TPDO ``number`` as mapped in its OD, with ``values`` set in the OD."""
        for (index, sub), v in values.items():
            od_put(self.local, index, sub, v)
        pdo = self.local.tpdo[number]
        pdo.read()                       # the map as it is now in the OD (after the remap)
        for var in pdo.map:
            var.raw = od_get(self.local, var.index, var.subindex)
        pdo.transmit()

    def close(self):
        self.drv.stop()
        self.runner.stop()
        for p in self.local.tpdo.map.values():
            p.stop()
        self.local.nmt.stop_heartbeat()
        self.net.disconnect()


@pytest.fixture
def dcf_rig():
    made = []

    def make(*a, **kw):
        r = DcfRig(*a, **kw)
        made.append(r)
        return r
    yield make
    for r in made:
        r.close()


def test_driver_configures_the_dcf_node_and_decodes_its_tpdo(dcf_rig):
    r = dcf_rig(NODE)
    assert r.drv.wait_setup(5)
    rep = r.drv.setup.reports[1]
    assert rep.status == "ok", rep
    assert rep.raw["0x3001:01"] == 4760 and rep.raw["0x3001:05"] == 107746
    assert rep.raw["0x3003:01"] == 26 and rep.raw["0x3003:02"] == 1 and rep.raw["0x3010:01"] == 800
    assert rep.device.counts_per_turn == 3200 and rep.device.gear_ratio == 26
    assert rep.device.torque_constant == pytest.approx(0.107746)
    assert rep.device.rated_torque == pytest.approx(0.512871)
    assert not rep.warnings, rep.warnings                 # the config agrees with the DCF
    assert rep.identity["vendor_id"] == 0xFB and rep.device_type == 0x00020192
    n = r.local
    # TPDO1 = position + 0x30D1:02 current on every SYNC; TPDO2 = statusword + mode on change
    assert [od_get(n, 0x1A00, k) for k in range(3)] == [2, 0x60640020, 0x30D10220]
    assert od_get(n, 0x1800, 1) == 0x181 and od_get(n, 0x1800, 2) == 1
    assert [od_get(n, 0x1A01, k) for k in range(3)] == [2, 0x60410010, 0x60610008]
    assert od_get(n, 0x1801, 1) == 0x281 and od_get(n, 0x1801, 2) == 255
    # TPDO3 and TPDO4 were valid at type 1 in the file: invalidated (bus budget)
    assert rep.disabled == [3, 4]
    assert od_get(n, 0x1802, 1) == 0x381 | PDO_COB_INVALID and od_get(n, 0x1803, 1) & PDO_COB_INVALID
    assert od_get(n, 0x1017) == 100
    deadline = time.time() + 1
    while time.time() < deadline and n.nmt.state != "OPERATIONAL":
        time.sleep(0.01)
    assert n.nmt.state == "OPERATIONAL"

    # a quarter joint turn and -1.234 A
    counts = 3200 * 26 // 4
    r.transmit(1, {(0x6064, 0): counts, (0x30D1, 2): -1234})
    r.transmit(2, {(0x6041, 0): 0x0237, (0x6061, 0): 10})
    (blk,) = r.blocks
    deadline = time.time() + 1
    while time.time() < deadline and min(r.drv.slot_frames) == 0:
        time.sleep(0.005)
    assert r.drv.slot_frames == [1, 1] and r.drv.malformed == 0
    r.drv.update(r.blocks, time.time())
    assert blk.field("q")[0] == pytest.approx(math.pi / 2)
    assert blk.field("current")[0] == pytest.approx(-1.234)
    assert blk.field("tau")[0] == pytest.approx(26 * 0.107746 * -1.234)       # τ = gear · k_t · I
    h = r.drv.health(time.time())["nodes"]["j1"]
    assert h["drive_state"] == "operation_enabled" and h["setup"] == "ok"
    # the heartbeat producer (canopen's, from 0x1017) reports operational
    deadline = time.time() + 1
    while time.time() < deadline and r.drv.health(time.time())["nodes"]["j1"]["nmt"] != "operational":
        time.sleep(0.02)
    assert r.drv.health(time.time())["nodes"]["j1"]["nmt"] == "operational"


def test_wrong_config_against_the_dcf(dcf_rig):
    """A config with a wrong encoder and k_t: warned; with trust_device the DCF's values convert."""
    wrong = {**NODE, "counts_per_turn": 4096, "torque_constant": 0.1}
    r = dcf_rig({**wrong, "trust_device": True})
    assert r.drv.wait_setup(5)
    rep = r.drv.setup.reports[1]
    assert rep.status == "ok"
    assert sorted(w.split(":")[0] for w in rep.warnings) == ["counts_per_turn", "torque_constant"]
    r.transmit(1, {(0x6064, 0): 3200 * 26, (0x30D1, 2): 1000})
    deadline = time.time() + 1
    while time.time() < deadline and r.drv.slot_frames[0] == 0:
        time.sleep(0.005)
    r.drv.update(r.blocks, time.time())
    (blk,) = r.blocks
    assert blk.field("q")[0] == pytest.approx(2 * math.pi)                 # 3200 counts per turn
    assert blk.field("tau")[0] == pytest.approx(26 * 0.107746 * 1.0)
