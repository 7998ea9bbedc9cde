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
