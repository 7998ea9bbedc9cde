"""The CLI never fails silently, and never with a traceback: a taken port, a missing file, Ctrl-C."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from conftest import ROOT, derived_config, free_port, udp_bus


def cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "gatewayd.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_a_taken_port_is_one_line(tmp_path, mcast):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cfg = derived_config(tmp_path, zenoh_port=port, bus=udp_bus(mcast))
        for args in (("run", "-c", str(cfg)), ("demo", "arm7", "--listen", f"tcp/127.0.0.1:{port}",
                                                "--duration", "5")):
            r = cli(*args)
            out = r.stdout + r.stderr
            assert r.returncode == 1, out
            assert "Traceback" not in out and "port is taken" in out, out
            line = next(ln for ln in out.splitlines() if "port is taken" in ln)
            assert f"tcp/127.0.0.1:{port}" in line and "--listen" in line


def test_a_missing_file_is_one_line(tmp_path):
    cfg = ROOT / "config" / "arm7.yaml"
    for args in (("replay", str(tmp_path / "nope.log"), "-c", str(cfg), "--no-zenoh"),
                 ("calibrate", str(tmp_path / "nope.log"), "-c", str(cfg)),
                 ("check-config", str(tmp_path / "nope.yaml"))):
        r = cli(*args)
        out = r.stdout + r.stderr
        assert r.returncode in (1, 2) and "Traceback" not in out, out
        assert "nope." in out and len([ln for ln in out.splitlines() if ln.strip()]) <= 2, out


@pytest.mark.slow        # 13 s (a 20 s log simulated first): make test-slow, as the docs' command lines
def test_ctrl_c_never_prints_a_traceback(tmp_path):
    """Ctrl-C in the middle of work — `calibrate` on a long log, `replay --realtime` — stops
    it without a traceback."""
    sys.path.insert(0, str(ROOT / "tests" / "unit"))
    from test_calibrate_cli import write_free_motion_log
    log = tmp_path / "free.log"
    write_free_motion_log(log, 20.0)
    cfg = str(ROOT / "config" / "arm7.yaml")
    for args in (("calibrate", str(log), "-c", cfg, "-o", str(tmp_path / "kf.yaml")),
                 ("replay", str(log), "-c", cfg, "--realtime", "--listen", f"tcp/127.0.0.1:{free_port()}")):
        p = subprocess.Popen([sys.executable, "-m", "gatewayd.cli", *args], cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, start_new_session=True)
        time.sleep(4.0)
        assert p.poll() is None, p.communicate()
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=30)
        assert "Traceback" not in out + err, err
        assert p.returncode in (0, 130), (args, p.returncode, err)
