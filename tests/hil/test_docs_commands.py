"""The command lines in README.md and docs/*.md, run as a user would copy them (docs/index.md,
"Commands in the docs").

Collected: every line of a ```sh block and every ``$ `` line of a ```console block (the lines
under it, up to the next ``$ ``, are its output). Run: the ``gatewayd …`` ones (also as
``.venv/bin/gatewayd``), in a scratch directory with ``config/`` beside them and the files that a
```yaml block names in its info string (```` ```yaml file=NAME ````). Not run: other programs (make targets
are CI itself; sudo, systemctl, journalctl … need a robot PC) and lines marked
``# needs: WHAT`` (the robot, a network, vcan0, …), which the docs mark so that a reader knows
too. Checked: the exit status (0, or the number a following ``$ echo $?`` shows); no traceback;
for a console example, the first line it shows, with numbers and ``…`` as wildcards; a command
that runs until Ctrl-C is stopped with SIGINT after a few seconds and must exit 0 or 130
without a traceback. The commands that need a daemon run while ``gatewayd demo arm7`` runs on
the default port, after the others (``run``/``sim`` examples listen on that port themselves).
"""
from __future__ import annotations

import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from conftest import CONFIG, ROOT, wait_until

pytestmark = pytest.mark.slow          # make test-slow (outside make test's budget)

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NEEDS_DAEMON = re.compile(r"^gatewayd (echo|list|top|record|view)\b")
LONG_RUNNING = re.compile(r"^gatewayd (run|sim|demo|view|top|record|echo|replay)\b")
DEFAULT_PORT = 7450


@dataclass
class Command:
    where: str                                   # FILE:LINE
    line: str                                    # as written (prefix normalised)
    output: list[str] = field(default_factory=list)
    status: int = 0
    skip: str | None = None

    @property
    def runs_until_stopped(self) -> bool:
        c = self.line
        if not LONG_RUNNING.match(c):
            return False
        if c.startswith("gatewayd replay"):
            return "--realtime" in c
        if c.startswith("gatewayd echo") and (" -n " in c or "--timeout" in c or "/meta" in c):
            return False
        if c.startswith("gatewayd top") and "--once" in c:
            return False
        return "--duration" not in c


def collect() -> tuple[list[Command], dict[str, str]]:
    cmds: list[Command] = []
    files: dict[str, str] = {}
    for doc in DOCS:
        text = doc.read_text()
        rel = doc.relative_to(ROOT)
        for m in re.finditer(r"^([ \t]*)```(sh|console|yaml)(?: file=(\S+))?\n(.*?)^[ \t]*```", text, re.S | re.M):
            indent, lang, fname, body = m.groups()
            first = text.count("\n", 0, m.start()) + 2
            lines = [ln[len(indent):] if ln.startswith(indent) else ln for ln in body.splitlines()]
            if lang == "yaml":
                if fname:
                    files[fname] = "\n".join(lines) + "\n"
                continue
            for i, ln in enumerate(lines):
                if lang == "console":
                    if ln.startswith("$ "):
                        cmds.append(Command(f"{rel}:{first + i}", ln[2:].strip()))
                    elif cmds and cmds[-1].where.startswith(f"{rel}:") and ln.strip():
                        if cmds[-1].line == "echo $?":
                            cmds[-2].status = int(ln.strip())
                        else:
                            cmds[-1].output.append(ln)
                elif ln.strip() and not ln.lstrip().startswith("#"):
                    cmds.append(Command(f"{rel}:{first + i}", ln.strip()))
    out = []
    for c in cmds:
        c.line = re.sub(r"^\S*/gatewayd\b", "gatewayd", c.line)          # .venv/bin/gatewayd, /opt/…
        needs = re.search(r"#\s*needs:\s*(.+)$", c.line)
        if needs:
            c.skip = f"needs {needs.group(1).strip()}"
        elif not c.line.startswith("gatewayd"):
            c.skip = "not a gatewayd command"
        c.line = re.sub(r"\s+#.*$", "", c.line)          # the comment is for the reader
        out.append(c)
    seen: set[tuple] = set()          # the same line shown twice with the same output runs once
    unique = []
    for c in out:
        key = (c.line, c.status, tuple(c.output[:1]))
        if key not in seen:
            seen.add(key)
            unique.append(c)
    return unique, files


COMMANDS, FILES = collect()


def _pattern(expected: str) -> re.Pattern:
    """A shown output line as a pattern: numbers, ``…`` and JSON booleans match anything of their
    kind (a sample's values and validity depend on the moment and the machine's load)."""
    parts = re.split(r"(…|-?\d+(?:\.\d+)?(?:e[-+]?\d+)?)", expected.strip())
    rx = ""
    for p in parts:
        if p == "…":
            rx += ".*"
        elif re.fullmatch(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?", p or "x"):
            rx += r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?"
        else:
            # a health state shown is one of the three (what a loaded machine reads differs)
            q = re.escape(p).replace('"', '\\"')
            q = re.sub(r'\\"(ok|degraded|error)\\"', '"(?:ok|degraded|error)"', q)
            rx += re.sub(r":(true|false)\b", ":(?:true|false)", q)
    return re.compile(rx)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    d = tmp_path_factory.mktemp("docs")
    (d / "config").symlink_to(CONFIG)
    for name, body in FILES.items():
        (d / name).write_text(body)
    bin_ = d / "bin"
    bin_.mkdir()
    (bin_ / "gatewayd").write_text(f"#!/bin/sh\nexec {shlex.quote(sys.executable)} -m gatewayd.cli \"$@\"\n")
    (bin_ / "gatewayd").chmod(0o755)
    env = {**os.environ, "PATH": f"{bin_}:{os.environ['PATH']}", "PYTHONPATH": str(ROOT)}
    return d, env


def _port_free(port: int, wait_s: float = 10.0) -> bool:
    """Nothing listens on ``port`` (connections of a listener that just closed may linger in
    TIME_WAIT: that does not count)."""
    deadline = time.monotonic() + wait_s
    while True:
        with socket.socket() as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind(("127.0.0.1", port))
                return True
            except OSError:
                if time.monotonic() > deadline:
                    return False
        time.sleep(0.5)


def run(cmd: Command, cwd: Path, env: dict) -> tuple[int, str]:
    p = subprocess.Popen(["bash", "-c", cmd.line], cwd=cwd, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    if cmd.runs_until_stopped:
        # stopped once it is up: its first line out (or 15 s), then 1.5 s more
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(iter(p.stdout.readline, "")), daemon=True)
        reader.start()
        deadline = time.monotonic() + 15.0
        while not lines and p.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.5)
        alive = p.poll() is None
        try:
            os.killpg(p.pid, signal.SIGINT)
        except ProcessLookupError:
            pass
        try:
            p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        reader.join(5.0)
        out = "".join(lines)
        assert alive or p.returncode in (0, 130), f"{cmd.where}: `{cmd.line}` ended early ({p.returncode}):\n{out}"
        return (0 if p.returncode in (0, 130, -signal.SIGINT) else p.returncode), out
    try:
        out, _ = p.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        raise AssertionError(f"{cmd.where}: `{cmd.line}` did not finish in 90 s") from None
    return p.returncode, out


def check(cmd: Command, cwd: Path, env: dict) -> None:
    rc, out = run(cmd, cwd, env)
    assert "Traceback" not in out, f"{cmd.where}: `{cmd.line}` printed a traceback:\n{out}"
    assert rc == cmd.status, f"{cmd.where}: `{cmd.line}` exited {rc}, the docs show {cmd.status}:\n{out}"
    if cmd.output:
        pat = _pattern(cmd.output[0])
        assert any(pat.fullmatch(ln.strip()) for ln in out.splitlines()), (
            f"{cmd.where}: `{cmd.line}`: the docs show\n  {cmd.output[0]}\nbut it printed:\n{out}")


def test_the_docs_name_their_unrunnable_commands():
    """Every gatewayd command line is either run below or marked with what it needs."""
    ran = [c for c in COMMANDS if c.skip is None]
    assert len(ran) >= 15, [c.line for c in ran]
    for c in COMMANDS:
        if c.skip and c.skip.startswith("needs"):
            assert c.line.startswith("gatewayd"), f"{c.where}: only gatewayd commands need a mark"


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if c.skip is None and not NEEDS_DAEMON.match(c.line)],
                         ids=lambda c: c.where)
def test_command_without_a_daemon(cmd, scratch):
    if f":{DEFAULT_PORT}" not in cmd.line and cmd.runs_until_stopped and not _port_free(DEFAULT_PORT):
        pytest.skip(f"port {DEFAULT_PORT} is taken on this host")
    check(cmd, *scratch)


@pytest.fixture(scope="module")
def demo(scratch):
    if not _port_free(DEFAULT_PORT):
        pytest.skip(f"port {DEFAULT_PORT} is taken on this host: the docs' commands use the default")
    cwd, env = scratch
    p = subprocess.Popen([sys.executable, "-m", "gatewayd.cli", "demo", "arm7"], cwd=cwd, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    probe = subprocess.run

    def answering():
        r = probe([sys.executable, "-m", "gatewayd.cli", "echo", "gatewayd/arm7/joints", "-n", "1",
                   "--timeout", "3"], cwd=cwd, env=env, capture_output=True, text=True, timeout=30)
        return r.returncode == 0
    try:
        wait_until(answering, "the demo publishing", 60.0, poll=0.5)
        yield p
    finally:
        os.killpg(p.pid, signal.SIGINT)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)


@pytest.mark.parametrize("cmd", [c for c in COMMANDS if c.skip is None and NEEDS_DAEMON.match(c.line)],
                         ids=lambda c: c.where)
def test_command_with_the_demo_running(cmd, scratch, demo):
    check(cmd, *scratch)
