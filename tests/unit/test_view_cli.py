"""`gatewayd view` as a user meets it without a daemon: a port that is taken is one line and exit 2,
bad options likewise, Ctrl-C ends it with status 0 and no traceback, and the status line says
it is waiting."""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

from conftest import ROOT, free_port


def view(*args, timeout=30):
    return subprocess.run([sys.executable, "-m", "gatewayd.cli", "view", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_port_taken_is_one_line():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = view("--connect", f"tcp/127.0.0.1:{free_port()}", "--port", str(port))
    assert r.returncode == 2, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"gatewayd view: cannot serve on 127.0.0.1:{port}"), r.stderr
    assert "in use" in lines[0] and "Traceback" not in r.stdout + r.stderr


def test_bad_options_are_one_line():
    for args, what in ((["--prefix", "gatewayd/**"], "--prefix"), (["--rate", "-1"], "--rate"),
                       (["--arrow-scale", "0"], "--arrow-scale"), (["arm7", "--prefix", "x/arm7"], "not both")):
        r = view(*args, "--port", str(free_port()))
        assert r.returncode == 2 and what in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r)


def test_ctrl_c_stops_it_cleanly():
    port = free_port()
    p = subprocess.Popen([sys.executable, "-m", "gatewayd.cli", "view", "--connect",
                          f"tcp/127.0.0.1:{free_port()}", "--port", str(port)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not any("samples/s" in ln for ln in lines):
            lines.append(p.stdout.readline())
        assert any(f"ws://127.0.0.1:{port}" in ln and "waiting for gatewayd/*/**" in ln for ln in lines), lines
        with socket.create_connection(("127.0.0.1", port), timeout=2):    # it listens
            pass
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=10)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, out
    assert "Traceback" not in out and "stopped" in out, out
