"""`gatewayd demo` and `gatewayd echo`, used the way a user would, in two processes."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import ROOT, wait_until

pytestmark = pytest.mark.hil


def test_demo_publishes_and_echo_prints_decoded_samples(zport, procs):
    demo = procs("demo", "arm7", "--duration", "60", "--listen", f"tcp/127.0.0.1:{zport}")
    # as a user would: start echo once the demo says it publishes (its start-up, two processes
    # loading their models, takes seconds on a loaded machine)
    wait_until(lambda: "publishing on" in demo.output, "the demo's publishing line", 30,
               info=lambda: demo.output)
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "echo", "gatewayd/arm7/joints",
                        "--connect", f"tcp/127.0.0.1:{zport}", "-n", "5", "--duration", "6"],
                       cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(l) for l in r.stdout.splitlines()]
    assert len(lines) == 5, r.stdout + r.stderr
    assert all(l["key"] == "gatewayd/arm7/joints" and len(l["q"]) == 7 for l in lines)
    wait_until(lambda: "drives ok" in demo.output, "a status line 'drives ok'", 15, info=lambda: demo.output)
    assert demo.stop(10) == 0, demo.output                    # Ctrl-C / SIGTERM: a clean exit
    assert "gatewayd demo arm7: publishing on gatewayd/arm7/**" in demo.output


def test_echo_stops_on_ctrl_c_and_duration_while_samples_keep_coming(zport):
    """A stream faster than echo prints never leaves echo's queue empty: Ctrl-C and --duration
    still end it (CI once killed an echo of arm7's 1 kHz joints that had ignored SIGINT 15 s)."""
    import signal
    import threading
    import time

    import zenoh
    session = zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{zport}"]},
        "scouting": {"multicast": {"enabled": False}}})))
    pub = session.declare_publisher("gatewayd/flood/joints", encoding=zenoh.Encoding("application/json"))
    body = json.dumps({"q": [0.1] * 7, "dq": [0.0] * 7, "tau": [1.5] * 7, "valid": True}).encode()
    stop = threading.Event()

    def flood():
        while not stop.is_set():
            for _ in range(100):
                pub.put(body)
            time.sleep(0)
    th = threading.Thread(target=flood, daemon=True)
    th.start()
    try:
        for how in ("SIGINT", "--duration"):
            extra = ["--duration", "8"] if how == "--duration" else []
            p = subprocess.Popen([sys.executable, "-m", "gatewayd.cli", "echo", "gatewayd/flood/joints",
                                  "--connect", f"tcp/127.0.0.1:{zport}", *extra],
                                 cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            lines: list[str] = []
            reader = threading.Thread(target=lines.extend, args=(iter(p.stdout.readline, ""),), daemon=True)
            reader.start()
            wait_until(lambda got=lines: len(got) > 2000, f"echo printing the flood ({how})", 30)
            if how == "SIGINT":
                p.send_signal(signal.SIGINT)
            t0 = time.monotonic()
            try:
                rc = p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                raise AssertionError(f"echo did not stop on {how} while samples kept coming") from None
            reader.join(5)
            assert rc == 0, (how, rc, p.stderr.read())
            assert time.monotonic() - t0 < 20
    finally:
        stop.set()
        th.join(2)
        session.close()
