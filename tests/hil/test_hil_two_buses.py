"""Two CAN buses, one cycle: 14 drives, 7 per udp_multicast bus, the SYNC on the first; `gatewayd
run` and `gatewayd sim` as two processes. The simulator sends each bus's SYNC and TPDOs after the
same plant step, so the second bus's frames can be handed on before the first bus's SYNC; the
daemon's one receive thread (time-ordered across buses) and the trigger's SYNC rule must still
make one complete cycle per SYNC. Before both, 89 % of the cycles were fired early as missed and
11 % of the samples were valid (bench/scaling.py)."""
from __future__ import annotations

import copy
import random
import time

import pytest
import yaml

from conftest import CONFIG

pytestmark = pytest.mark.hil


def _two_bus_config(tmp_path, zport):
    base = yaml.safe_load((CONFIG / "arm7.yaml").read_text())
    src0 = base["sources"][0]
    template = {k: v for k, v in src0.items() if k not in ("nodes", "name", "bus")}
    cfg = copy.deepcopy(base)
    cfg["buses"], cfg["sources"] = {}, []
    for b in range(2):
        group = f"239.74.{random.randint(1, 254)}.{random.randint(1, 254)}"
        cfg["buses"][f"can{b}"] = {"interface": "udp_multicast", "channel": group,
                                   "options": {"port": random.randint(20000, 60000)}}
        cfg["sources"].append({"name": f"drives{b}", **copy.deepcopy(template), "bus": f"can{b}",
                               "nodes": [{**n, "name": f"b{b}_{n['name']}"} for n in src0["nodes"]]})
    cfg["cycle"]["sync_bus"] = "can0"
    cfg["estimators"] = []
    cfg["sim"] = {"plant": "joints", "params": {"joints": 14}}
    cfg["zenoh"]["listen"] = [f"tcp/127.0.0.1:{zport}"]
    path = tmp_path / "two_buses.yaml"
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path


def test_fourteen_drives_on_two_buses_make_one_cycle_per_sync(tmp_path, zport, procs, collector):
    cfg = _two_bus_config(tmp_path, zport)
    run = procs("run", "-c", str(cfg))
    col = collector(zport, ["gatewayd/arm7/joints", "gatewayd/arm7/health"])
    procs("sim", "-c", str(cfg))
    col.wait_for(lambda: [j for j in col.of("/joints") if j["valid"]], 30, "valid joints")
    h0 = col.healthy(timeout=15)
    t0 = time.time()
    time.sleep(3.0)
    joints = [j for j in col.of("/joints", since=t0)]
    h1 = col.of("/health")[-1]
    assert len(joints) > 2000, f"{len(joints)} joint samples in 3 s"
    assert len(joints[0]["q"]) == 14
    valid = sum(j["valid"] for j in joints) / len(joints)
    assert valid > 0.9, f"{valid:.1%} of the 14-joint samples valid"
    cycles = h1["cycle"]["cycles"] - h0["cycle"]["cycles"]
    missed = h1["cycle"]["missed"] - h0["cycle"]["missed"]
    assert cycles > 0 and missed / cycles < 0.1, f"{missed} of {cycles} cycles missed; {run.output[-500:]}"
