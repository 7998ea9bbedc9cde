"""A Zenoh session whose close outlives its bound must not keep a finished CLI tool alive.

zenoh-python's close waits for in-flight callbacks and can hang (eclipse-zenoh/zenoh-python#434);
`zenohio.close_session` bounds it, and the `gatewayd` script (`cli.entry`) then leaves without the
interpreter's exit, which could wait on that session (a `gatewayd echo` that printed its samples and
then hung until killed, in a fresh-clone CI run)."""
from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

from conftest import ROOT
from gatewayd import zenohio


class _SlowClose:
    def __init__(self, seconds: float):
        self.seconds, self.closed = seconds, threading.Event()

    def close(self):
        time.sleep(self.seconds)
        self.closed.set()


def test_close_session_is_bounded_and_counts_what_is_left_closing():
    assert zenohio.close_session(_SlowClose(0.0), timeout_s=1.0) is True
    before = zenohio.sessions_left_closing()
    slow = _SlowClose(1.0)
    t = time.monotonic()
    assert zenohio.close_session(slow, timeout_s=0.1) is False
    assert time.monotonic() - t < 0.5
    assert zenohio.sessions_left_closing() == before + 1
    assert slow.closed.wait(3.0)
    time.sleep(0.05)
    assert zenohio.sessions_left_closing() == before


_SCRIPT = textwrap.dedent("""
    import atexit, sys, time
    from gatewayd import cli, zenohio

    class SlowClose:
        def close(self):
            time.sleep(30)

    def main():
        print("samples printed")                  # buffered: must still come out
        zenohio.close_session(SlowClose(), timeout_s=0.1)
        return 3

    atexit.register(time.sleep, 30)               # an exit that waits on the session
    cli.main = main
    cli.entry()
""")


def _run(script: str) -> tuple[subprocess.CompletedProcess, float]:
    t = time.monotonic()
    r = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60)
    return r, time.monotonic() - t


def test_the_script_leaves_with_its_status_when_a_close_outlives_its_bound():
    r, took = _run(_SCRIPT)
    assert r.returncode == 3 and r.stdout == "samples printed\n", (r.returncode, r.stdout, r.stderr)
    assert took < 15.0, took                     # without entry's exit: ≥ 30 s in atexit


def test_the_script_exits_normally_when_every_close_finished():
    script = _SCRIPT.replace("time.sleep(30)\n", "pass\n", 1).replace("atexit.register(time.sleep, 30)",
                                                                      "atexit.register(print, 'atexit ran')")
    r, _ = _run(script)
    assert r.returncode == 3 and r.stdout == "samples printed\natexit ran\n", (r.returncode, r.stdout, r.stderr)
