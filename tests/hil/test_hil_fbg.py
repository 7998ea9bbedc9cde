"""HIL on the FBG manipulator: `gatewayd sim` (Hyperion emulator on TCP 127.0.0.1 + tendon drives
on virtual CAN) and `gatewayd run` in two processes; the published tip force against the rod
plant's truth; an interrogator disconnect shows in health and invalidates the output."""
from __future__ import annotations

import bisect
import time

import numpy as np
import pytest

from conftest import derived_config, free_port, udp_bus

pytestmark = pytest.mark.hil


def test_fbg_tip_force_over_two_processes(tmp_path, mcast, zport, procs, collector):
    cmd_port, stream_port = free_port(), free_port()

    def ports(d):
        fbg = next(s for s in d["sources"] if s["driver"] == "hyperion")
        fbg["command_port"], fbg["stream_port"] = cmd_port, stream_port

    cfg = derived_config(tmp_path, "fbg_tendon.yaml", bus=udp_bus(mcast), zenoh_port=zport, patch=ports)
    procs("run", "-c", str(cfg))
    col = collector(zport, ["gatewayd/fbg_tendon/wrench/fbg_cosserat", "gatewayd/fbg_tendon/wrench/fbg_rigid",
                            "gatewayd/fbg_tendon/sim/truth/wrench", "gatewayd/fbg_tendon/health",
                            "gatewayd/fbg_tendon/fbg/peaks", "gatewayd/fbg_tendon/fbg/shape"])
    sim = procs("sim", "-c", str(cfg))

    def loaded():
        truth = sorted(col.of("/sim/truth/wrench"), key=lambda w: w["t"])
        t = [w["t"] for w in truth]
        pairs = []
        for w in col.of("/wrench/fbg_cosserat"):
            k = bisect.bisect_right(t, w["t"] - 0.02) - 1   # truth held ≥ 20 ms before the sample
            if w["valid"] and k >= 0 and np.linalg.norm(truth[k]["force"]) >= 0.03 \
                    and truth[k]["force"] == truth[min(k + 4, len(truth) - 1)]["force"]:
                pairs.append((np.array(w["force"]), np.array(truth[k]["force"])))
        return pairs

    pairs = col.wait_for(lambda: (p := loaded()) and len(p) > 200 and p, 60, "estimates under a known tip force")
    rel_norm = [abs(np.linalg.norm(f) - np.linalg.norm(ft)) / np.linalg.norm(ft) for f, ft in pairs]
    rel_vec = [np.linalg.norm(f - ft) / np.linalg.norm(ft) for f, ft in pairs]
    print(f"{len(pairs)} loaded samples, median relative error of |F| {np.median(rel_norm):.2%}, "
          f"of F {np.median(rel_vec):.2%}")
    assert np.median(rel_norm) < 0.03
    assert np.median(rel_vec) < 0.10       # includes the axial component the fibres cannot see
    peaks = col.of("/fbg/peaks")[-1]
    assert len(peaks["peaks"]) >= 3 and sum(len(c) for c in peaks["peaks"]) == 24   # 3 fibres × 8
    shape = col.of("/fbg/shape")[-1]
    assert abs(shape["s"][-1] - 0.21) < 1e-6 and len(shape["points"]) == len(shape["s"])
    col.healthy(part=lambda h: h["sources"]["fbg"])

    sim.stop()          # the interrogator goes away (and the drives with it)
    t_stop = time.time()
    col.wait_for(lambda: [h for h in col.of("/health", since=t_stop)
                          if h["sources"]["fbg"]["state"] == "error"], 2.0, "fbg source in error")
    col.wait_for(lambda: [w for w in col.of("/wrench/fbg_rigid", since=t_stop + 0.1) if not w["valid"]],
                 2.0, "invalid tip force")
