"""Regenerate tests/data/arm7_short.log and its golden joint values.

The arm7 emulator runs for 0.3 s on a virtual bus; a listener records every frame (candump
format); the golden file holds what the emulated drives were told to report each cycle (before
quantization), keyed by the cycle's SYNC time. A short TPDO and a long heartbeat are spliced in, twice.
Run: .venv/bin/python tests/data/make_arm7_log.py
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import can

from gatewayd.settings import load_settings
from gatewayd.sim import Simulator

HERE = Path(__file__).parent
ROOT = HERE.parents[1]


def main() -> None:
    s = load_settings(ROOT / "config" / "arm7.yaml")
    ch = f"mklog-{time.time_ns()}"
    rec_bus = can.Bus(interface="virtual", channel=ch)
    golden = []

    def on_step(t, plant):
        golden.append({"t": t, "q": list(map(float, plant.q_meas)),
                       "tau": list(map(float, plant.tau_joint_meas))})

    sim = Simulator(s, lambda n, c: can.Bus(interface="virtual", channel=ch), on_step=on_step)
    writer = can.Logger(str(HERE / "arm7_short.log"))
    sim.start()
    t_end = time.time() + 0.3
    n = 0
    while time.time() < t_end:
        m = rec_bus.recv(0.1)
        if m is None:
            continue
        m.channel = "can0"
        writer.on_message_received(m)
        n += 1
        if n in (500, 1200):   # malformed: a 3-byte TPDO1 of node 1, a 2-byte heartbeat
            writer.on_message_received(can.Message(timestamp=m.timestamp, arbitration_id=0x181,
                                                   data=b"\x01\x02\x03", is_extended_id=False, channel="can0"))
            writer.on_message_received(can.Message(timestamp=m.timestamp, arbitration_id=0x701,
                                                   data=b"\x05\x05", is_extended_id=False, channel="can0"))
    sim.stop()
    writer.stop()
    rec_bus.shutdown()
    (HERE / "arm7_short.golden.json").write_text(json.dumps(golden))
    print(f"{n} frames, {len(golden)} cycles")


if __name__ == "__main__":
    main()
