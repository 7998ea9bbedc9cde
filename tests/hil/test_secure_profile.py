"""The secure remote profile against the attacks of the trust-boundary issue, on loopback.

The daemon runs the shipped ``config/zenoh-remote.json5`` (TLS + mTLS, no gossip, TLS-only
links, access control by certificate); operators and the simulator use the shipped
``zenoh-operator.json5`` / ``zenoh-sim.json5``. Only the certificate paths and the port are
substituted; the certificates are made by the test (tests/tlscerts.py). Attacks, each at 50 Hz
on ``gatewayd/arm7/wrench/kf`` with a valid-looking 999 N wrench:

1. a peer with a valid operator certificate puts on the daemon's key;
2. a peer whose certificate the CA signed but the access control does not name, connected to
   the daemon over TLS and offering a plain-TCP listen endpoint (the gossip bypass);
3. the simulator's identity putting outside ``sim/**``.

A TLS operator subscriber must receive the daemon's own samples (valid: ``gatewayd sim
--zenoh-config zenoh-sim.json5`` drives the daemon), the simulator's truth and the ``meta``
reply, and not one spoofed sample. Also: a second daemon under a live prefix is
refused, and a plain-TCP endpoint beside a TLS-only profile is refused at start.
"""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import CONFIG, ROOT, derived_config, free_port, udp_bus, wait_until

pytestmark = pytest.mark.hil

zenoh = pytest.importorskip("zenoh")
tlscerts = pytest.importorskip("tlscerts")

SPOOF_N = 999.0


def _profile(name: str, certs: Path, port: int, out: Path, cn: str | None = None) -> Path:
    """A shipped JSON5 profile with the test's certificate paths and port."""
    text = (CONFIG / name).read_text()
    text = text.replace("/etc/gatewayd/tls/ca.pem", str(certs / "ca.pem"))
    text = text.replace("/run/credentials/gatewayd.service/gatewayd.key", str(certs / "gatewayd.key"))
    for leaf in ("gatewayd", "operator", "gatewayd-sim"):
        text = text.replace(f"/etc/gatewayd/tls/{leaf}.pem", str(certs / f"{(cn or leaf)}.pem"))
        text = text.replace(f"/etc/gatewayd/tls/{leaf}.key", str(certs / f"{(cn or leaf)}.key"))
    text = (text.replace("tls/0.0.0.0:7448", f"tls/localhost:{port}")
                .replace("tls/robot-pc:7448", f"tls/localhost:{port}")
                .replace("tls/localhost:7448", f"tls/localhost:{port}"))
    out.write_text(text)
    return out


def _listening(port: int) -> bool:
    import socket
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _peer(certs: Path, cn: str, port: int, listen: list[str]) -> "zenoh.Session":
    """An attacker: a peer with its own certificate and listen endpoints, connected over TLS."""
    cfg = {"mode": "peer", "listen": {"endpoints": listen},
           "connect": {"endpoints": [f"tls/localhost:{port}"]},
           "scouting": {"multicast": {"enabled": False}},
           "transport": {"link": {"tls": {
               "root_ca_certificate": str(certs / "ca.pem"),
               "listen_certificate": str(certs / f"{cn}.pem"), "listen_private_key": str(certs / f"{cn}.key"),
               "connect_certificate": str(certs / f"{cn}.pem"), "connect_private_key": str(certs / f"{cn}.key"),
               "enable_mtls": True}}}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


def _spoof_payload(seq: int) -> bytes:
    from gatewayd import codec
    import numpy as np
    return codec.WrenchCodec("kf").binary(seq=seq, t=time.time(), force=[SPOOF_N, 0.0, 0.0],
                                          torque=[0.0, 0.0, 0.0], cov=np.eye(6), p_contact=1.0,
                                          contact=True, valid=True)


def test_secure_profile_lets_no_spoofed_sample_through(tmp_path, mcast, procs):
    from gatewayd import codec
    certs = tmp_path / "certs"
    ca = tlscerts.TestCA(certs)
    for cn in ("gatewayd", "operator", "intruder", "gatewayd-sim"):
        ca.issue(cn)
    port = free_port()
    daemon_json5 = _profile("zenoh-remote.json5", certs, port, tmp_path / "zenoh-remote.json5")

    def patch(data):
        data["zenoh"] = {"config_file": str(daemon_json5)}
    cfg = derived_config(tmp_path, bus=udp_bus(mcast), patch=patch)
    run = procs("run", "-c", str(cfg))

    wait_until(lambda: _listening(port), "the daemon's TLS listener", 30.0, info=lambda: run.output)
    # the operator's subscriber, from the shipped operator profile
    op_json5 = _profile("zenoh-operator.json5", certs, port, tmp_path / "op.json5")
    session = zenoh.open(zenoh.Config.from_file(str(op_json5)))
    got: list[tuple[str, dict]] = []
    lock = threading.Lock()

    def on(sample):
        try:
            body = codec.decode(sample.encoding, sample.payload.to_bytes())
        except Exception as e:           # counted: an undecodable sample fails the test below
            body = {"undecodable": str(e)}
        with lock:
            got.append((str(sample.key_expr), body))
    sub = session.declare_subscriber("gatewayd/arm7/**", on)
    # the HIL pair's simulator with its own identity, as a user starts it
    sim_json5 = _profile("zenoh-sim.json5", certs, port, tmp_path / "sim.json5")
    simproc = procs("sim", "-c", str(cfg), "--zenoh-config", str(sim_json5))
    try:
        wait_until(lambda: any(k.endswith("/wrench/kf") and b.get("valid") for k, b in got),
                   "valid wrench/kf over TLS (the simulator drives the daemon)", 40.0,
                   info=lambda: run.output + simproc.output)
        wait_until(lambda: any(k.endswith("/sim/truth/joints") for k, _ in got),
                   "the simulator's truth through the daemon", 10.0, info=lambda: simproc.output)
        meta = [r for r in session.get("gatewayd/arm7/meta", timeout=3.0) if r.ok is not None]
        assert meta, "meta answered to the operator"

        # the attackers and the simulator's identity
        operator2 = _peer(certs, "operator", port, [f"tls/localhost:{free_port()}"])
        intruder = _peer(certs, "intruder", port, [f"tcp/127.0.0.1:{free_port()}"])
        sim = zenoh.open(zenoh.Config.from_file(str(sim_json5)))
        time.sleep(1.0)
        wrench_enc = zenoh.Encoding(codec.WrenchCodec().encoding)
        spoofers = [s.declare_publisher("gatewayd/arm7/wrench/kf", encoding=wrench_enc)
                    for s in (operator2, intruder, sim)]
        truth = sim.declare_publisher("gatewayd/arm7/sim/truth/test", encoding=zenoh.Encoding("application/json"))
        tokens = [operator2.liveliness().declare_token("gatewayd/arm7/alive")]
        for k in range(100):
            payload = _spoof_payload(k)
            for p in spoofers:
                p.put(payload)
            truth.put(codec.encode_json({"k": k}))
            time.sleep(0.02)
        time.sleep(0.5)
        with lock:
            kf = [b for key, b in got if key.endswith("/wrench/kf")]
            truths = [b for key, b in got if key.endswith("/sim/truth/test")]
        assert not [b for _, b in got if "undecodable" in b]
        spoofed = [b for b in kf if b["force"][0] == SPOOF_N]
        assert not spoofed, f"{len(spoofed)} spoofed samples reached the TLS subscriber"
        assert len(kf) >= 10, "the daemon's own samples keep arriving"
        assert len(truths) >= 90, f"the simulator's truth arrives ({len(truths)}/100)"
        alive = [r for r in session.liveliness().get("gatewayd/arm7/alive", timeout=2.0) if r.ok is not None]
        assert len(alive) == 1, "only the daemon's alive token is seen"
        for t in tokens:
            t.undeclare()
        for s in (operator2, intruder, sim):
            s.close()
    finally:
        sub.undeclare()
        session.close()
    assert run.stop() == 0, run.output


def test_plain_tcp_beside_a_tls_only_profile_is_refused(tmp_path, mcast):
    certs = tmp_path / "certs"
    tlscerts.TestCA(certs).issue("gatewayd")
    daemon_json5 = _profile("zenoh-remote.json5", certs, free_port(), tmp_path / "zenoh-remote.json5")

    def patch(data):
        data["zenoh"] = {"config_file": str(daemon_json5), "listen": [f"tcp/127.0.0.1:{free_port()}"]}
    cfg = derived_config(tmp_path, bus=udp_bus(mcast), patch=patch)
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "run", "-c", str(cfg)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "uses tcp, but transport.link.protocols allows only tls" in r.stdout


def test_second_daemon_under_a_live_prefix_is_refused(tmp_path, mcast, zport, procs):
    cfg = derived_config(tmp_path, bus=udp_bus(mcast), zenoh_port=zport,
                         patch=lambda d: d.__setitem__("estimators", []))
    first = procs("run", "-c", str(cfg))
    from conftest import Collector
    col = Collector(zport, "gatewayd/arm7/health")
    try:
        col.wait_for(lambda: col.of("/health"), 20, "the first daemon's health")
    finally:
        col.session.close()
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "run", "-c", str(cfg), "--listen",
                        f"tcp/127.0.0.1:{free_port()}", "--connect", f"tcp/127.0.0.1:{zport}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "another gatewayd already publishes under 'gatewayd/arm7'" in r.stdout
    assert time.monotonic() - t0 < 20          # a live daemon is refused at once, not waited for
    assert first.p.poll() is None, "the first daemon keeps running"


def test_provenance_attributes_every_sample_to_its_daemon(tmp_path, mcast, zport, procs):
    """Default (loopback) profile, where any local peer can put: every sample of the daemon
    carries its Zenoh id (the one ``meta`` names); ``gatewayd echo --verify`` in another process
    prints only those and counts the others, and plain ``echo`` shows each sample's source."""
    import numpy as np

    from gatewayd import codec
    cfg = derived_config(tmp_path, bus=udp_bus(mcast), zenoh_port=zport,
                         patch=lambda d: d.__setitem__("estimators", [d["estimators"][0]]))
    run = procs("run", "-c", str(cfg))
    wait_until(lambda: _listening(zport), "the daemon's listener", 30.0, info=lambda: run.output)
    # the issue's reproduction: a peer with a listen endpoint of its own, connected to the daemon;
    # subscribers that are peers learn it by gossip and take its samples directly
    spoofer = zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{zport}"]},
        "listen": {"endpoints": [f"tcp/127.0.0.1:{free_port()}"]},
        "scouting": {"multicast": {"enabled": False}}})))
    peer_json5 = tmp_path / "peer.json5"
    peer_json5.write_text(json.dumps({"mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{zport}"]},
                                      "listen": {"endpoints": []},
                                      "scouting": {"multicast": {"enabled": False}}}))
    stop = threading.Event()

    def spoof():
        pub = spoofer.declare_publisher("gatewayd/arm7/wrench/kf",
                                        encoding=zenoh.Encoding(codec.WrenchCodec().encoding))
        k = 0
        while not stop.is_set():
            pub.put(codec.WrenchCodec("kf").binary(seq=k, t=time.time(), force=[SPOOF_N, 0, 0],
                                                   torque=[0, 0, 0], cov=np.eye(6), valid=True))
            k += 1
            time.sleep(0.02)
    th = threading.Thread(target=spoof, daemon=True)
    th.start()
    try:
        def echo(*extra):
            r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "echo", "gatewayd/arm7/wrench/kf",
                                "--zenoh-config", str(peer_json5), "--duration", "3", *extra],
                               cwd=ROOT, capture_output=True, text=True, timeout=60)
            assert r.returncode == 0, r.stderr
            return [json.loads(line) for line in r.stdout.splitlines()], r.stderr
        plain, _ = echo()
        verified, err = echo("--verify")
    finally:
        stop.set()
        th.join(2)
        spoofer.close()
    from conftest import Collector
    col = Collector(zport, "gatewayd/arm7/health")
    try:
        zid = col.query("gatewayd/arm7/meta")["zid"]
    finally:
        col.session.close()
    spoofed = [x for x in plain if x["force"][0] == SPOOF_N]
    own = [x for x in plain if x["force"][0] != SPOOF_N]
    assert spoofed and own, ("both publishers reach a plain subscriber on loopback", len(plain), plain[:2])
    assert {x["source"] for x in own} == {zid} and all(x["source"] != zid for x in spoofed)
    assert verified and all(x["source"] == zid and x["force"][0] != SPOOF_N for x in verified)
    assert "not from the daemon dropped" in err


def test_echo_verify_asks_meta_again_until_the_daemon_answers(tmp_path, zport):
    """``echo --verify`` while the publisher's ``meta`` does not answer yet (a daemon starting):
    those samples are dropped, and once ``meta`` answers the publisher's samples are printed —
    the first unanswered query is not taken as the last word."""
    from gatewayd import codec
    session = zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{zport}"]},
        "scouting": {"multicast": {"enabled": False}}})))
    zid = bytes(session.zid())
    pub = session.declare_publisher("gatewayd/fake/health", encoding=zenoh.Encoding("application/json"))
    echo = subprocess.Popen([sys.executable, "-m", "gatewayd.cli", "echo", "gatewayd/fake/health",
                             "--connect", f"tcp/127.0.0.1:{zport}", "--verify", "--duration", "9"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    meta_at = time.monotonic() + 4.0

    def serve():
        q = None
        while not stop.is_set():
            if q is None and time.monotonic() >= meta_at:
                q = session.declare_queryable("gatewayd/fake/meta")
            if q is not None:
                query = q.try_recv()
                if query is not None:
                    query.reply("gatewayd/fake/meta", codec.encode_json({"zid": codec.zid_hex(zid)}),
                                encoding=zenoh.Encoding("application/json"))
                    continue
            time.sleep(0.01)
        if q is not None:
            q.undeclare()
    th = threading.Thread(target=serve, daemon=True)
    th.start()
    try:
        k = 0
        while echo.poll() is None:
            pub.put(codec.encode_json({"state": "ok", "k": k}), attachment=codec.provenance_attachment(zid))
            k += 1
            time.sleep(0.05)
        out, err = echo.communicate(timeout=10)
    finally:
        stop.set()
        th.join(2)
        session.close()
    printed = [json.loads(line) for line in out.splitlines()]
    assert printed, f"nothing printed after meta answered; stderr: {err}"
    assert {x["source"] for x in printed} == {codec.zid_hex(zid)}
    assert "no meta from gatewayd/fake yet" in err and printed[0]["k"] > 20    # the early ones dropped


def test_daemon_with_a_short_configured_zenoh_id_starts_and_is_verified(tmp_path, mcast, zport, procs):
    """A Zenoh config may set ``id`` (here "12ab", 2 bytes; a random id is 15 bytes once in 256):
    the daemon starts, attributes its samples to that id, and ``echo --verify`` accepts them."""
    daemon_json5 = tmp_path / "daemon.json5"
    daemon_json5.write_text(json.dumps({"id": "12ab", "mode": "peer",
                                        "listen": {"endpoints": [f"tcp/127.0.0.1:{zport}"]},
                                        "scouting": {"multicast": {"enabled": False}}}))

    def patch(d):
        d["estimators"] = []
        d["zenoh"] = {"config_file": str(daemon_json5)}
    cfg = derived_config(tmp_path, bus=udp_bus(mcast), zenoh_port=zport, patch=patch)
    run = procs("run", "-c", str(cfg))
    wait_until(lambda: _listening(zport), "the daemon's listener", 30.0, info=lambda: run.output)
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "echo", "gatewayd/arm7/health", "--verify",
                        "--count", "2", "--timeout", "30", "--connect", f"tcp/127.0.0.1:{zport}"],
                       cwd=ROOT, capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stdout + r.stderr + run.output
    rows = [json.loads(line) for line in r.stdout.splitlines()]
    assert len(rows) == 2 and {x["source"] for x in rows} == {"12ab"}, rows
