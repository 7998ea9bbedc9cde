"""Static checks of the systemd unit files (systemd/check-units.sh).

Runs ``systemd-analyze verify`` and ``systemd-analyze security --offline=yes`` via the
script; skipped where systemd-analyze is not installed (macOS, minimal containers).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "systemd" / "check-units.sh"
UNIT = ROOT / "systemd" / "gatewayd.service"

needs_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None or shutil.which("bash") is None,
    reason="systemd-analyze not installed",
)


def _run(env_extra: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env.pop("GATEWAYD_MAX_EXPOSURE", None)
    env.update(env_extra or {})
    return subprocess.run(
        ["bash", str(SCRIPT)], capture_output=True, text=True, timeout=120, env=env
    )


@needs_analyze
def test_check_units_passes():
    proc = _run()
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out
    assert "check-units: verify OK" in out
    m = re.search(r"exposure gatewayd\.service: ([0-9.]+) \(<= 2\.5\) OK", out)
    assert m, out
    assert float(m.group(1)) <= 2.5
    assert "check-units: OK" in out


@needs_analyze
def test_check_units_gates_on_threshold():
    proc = _run({"GATEWAYD_MAX_EXPOSURE": "0.0"})
    assert proc.returncode != 0, proc.stdout + proc.stderr


def test_check_units_skips_without_systemd_analyze(tmp_path):
    bash = shutil.which("bash")
    if bash is None:
        pytest.skip("no bash")
    # A PATH with only the few tools the script needs before its check, no systemd-analyze.
    bindir = tmp_path / "bin"
    bindir.mkdir()
    proc = subprocess.run(
        [bash, str(SCRIPT)],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": str(bindir)},
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "SKIP" in proc.stdout


def test_unit_mandatory_settings():
    """The settings the daemon relies on, independent of systemd-analyze."""
    text = UNIT.read_text()
    lines = {ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("#")}
    for want in [
        "Type=notify",
        "ExecStart=/opt/gatewayd/.venv/bin/gatewayd run -c /etc/gatewayd/gatewayd.yaml",
        "ExecReload=/bin/kill -HUP $MAINPID",
        "Restart=on-failure",
        "CapabilityBoundingSet=",
        "AmbientCapabilities=",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "DevicePolicy=closed",
        "DeviceAllow=char-ttyUSB rw",
        "DeviceAllow=char-ttyACM rw",
        "RestrictAddressFamilies=AF_CAN AF_INET AF_INET6 AF_UNIX AF_NETLINK",
        "SupplementaryGroups=dialout",
        "SystemCallFilter=@system-service",
        "UMask=0077",
    ]:
        assert want in lines, want
    assert any(ln.startswith("WatchdogSec=") for ln in lines)
    for forbidden in ["PrivateNetwork=", "RestrictRealtime=", "MemoryDenyWriteExecute=",
                      "IPAddressDeny=", "IPAddressAllow=", "PrivateDevices="]:
        assert not any(ln.startswith(forbidden) for ln in lines), forbidden
