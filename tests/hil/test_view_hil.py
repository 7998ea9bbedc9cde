"""`gatewayd view` on a real HIL pair: `gatewayd run` + `gatewayd sim` (fbg_tendon: tendon drives on
udp_multicast CAN, Hyperion emulator on TCP; arm7: CiA 402 drives on udp_multicast CAN), the view as a third process serving Foxglove
WebSocket on a free port, and a WebSocket client here: serverInfo and advertise, subscriptions,
binary message-data frames (opcode 1) decoded per the advertised encoding (JSON for the view's
own schemas, protobuf for foxglove.SceneUpdate / FrameTransforms) and compared with what a Zenoh
subscriber in this process receives for the same samples."""
from __future__ import annotations

import asyncio
import json
import math
import re
import struct

import pytest

from conftest import derived_config, free_port, udp_bus, wait_until

pytestmark = pytest.mark.hil

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]   # foxglove-sdk 0.30 answers the second
SCALE = 10.0                                                   # m/N: the tip forces are mN


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    v = s = 0
    while True:
        c = buf[i]
        i += 1
        v |= (c & 0x7F) << s
        s += 7
        if c < 0x80:
            return v, i


def pb(buf: bytes) -> dict[int, list]:
    """Protobuf wire format → {field number: [values]} (varints, doubles, bytes); the field
    numbers are those of the advertised foxglove schemas."""
    out: dict[int, list] = {}
    i = 0
    while i < len(buf):
        key, i = _varint(buf, i)
        f, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(buf, i)
        elif wt == 1:
            v = struct.unpack_from("<d", buf, i)[0]
            i += 8
        elif wt == 2:
            n, i = _varint(buf, i)
            v = bytes(buf[i:i + n])
            i += n
        elif wt == 5:
            v = struct.unpack_from("<f", buf, i)[0]
            i += 4
        else:
            raise ValueError(f"wire type {wt}")
        out.setdefault(f, []).append(v)
    return out


def _d(m: dict, f: int) -> float:                # a double field (proto3 leaves out zeros)
    return m.get(f, [0.0])[0]


def _stamp(m: dict) -> tuple[int, int]:
    return m.get(1, [0])[0], m.get(2, [0])[0]


def entities(scene: bytes) -> list[dict]:
    """SceneUpdate.entities (field 2): id, frame, timestamp, arrow (shaft + head length,
    orientation), line points."""
    out = []
    for e in map(pb, pb(scene).get(2, [])):
        ent = {"id": e[3][0].decode(), "frame": e[2][0].decode(), "stamp": _stamp(pb(e.get(1, [b""])[0]))}
        if 7 in e:
            a = pb(e[7][0])
            q = pb(pb(a.get(1, [b""])[0]).get(2, [b""])[0])
            ent["arrow_length"] = _d(a, 2) + _d(a, 4)
            ent["orientation"] = (_d(q, 1), _d(q, 2), _d(q, 3), _d(q, 4))
        if 11 in e:
            pts = pb(e[11][0]).get(5, [])
            ent["points"] = [(_d(p, 1), _d(p, 2), _d(p, 3)) for p in map(pb, pts)]
        out.append(ent)
    return out


def transforms(tf: bytes) -> list[dict]:
    """FrameTransforms.transforms (field 1): parent, child, timestamp, translation, rotation."""
    out = []
    for t in map(pb, pb(tf).get(1, [])):
        tr = pb(t.get(4, [b""])[0])
        rot = pb(t.get(5, [b""])[0])
        out.append({"parent": t[2][0].decode(), "child": t[3][0].decode(), "stamp": _stamp(pb(t.get(1, [b""])[0])),
                    "translation": (_d(tr, 1), _d(tr, 2), _d(tr, 3)),
                    "rotation": (_d(rot, 1), _d(rot, 2), _d(rot, 3), _d(rot, 4))})
    return out


def rotate_x(q: tuple) -> tuple[float, float, float]:
    x, y, z, w = q
    return (1 - 2 * (y * y + z * z), 2 * (x * y + z * w), 2 * (x * z - y * w))


def _summary(got: dict) -> str:
    counts = [(t, len(v), sum(1 for _, m in v if isinstance(m, dict) and m.get("valid"))) for t, v in got.items()]
    return f"{counts}; last health: {got.get('/health', [])[-1:]}"


async def foxglove_session(port: int, topics: list[str], until, timeout: float):
    """Connect, read serverInfo and advertisements until every topic is advertised, subscribe
    to them, and collect (topic, log time, payload) until ``until(got)`` or ``timeout``."""
    import websockets
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS,
                                  max_size=None) as ws:
        assert ws.subprotocol in SUBPROTOCOLS
        info = json.loads(await ws.recv())
        assert info["op"] == "serverInfo" and "gatewayd view" in info["name"], info
        channels: dict[str, dict] = {}
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while not all(t in channels for t in topics):
            assert loop.time() < end, f"advertised {sorted(channels)}, wanted {topics}"
            msg = await asyncio.wait_for(ws.recv(), end - loop.time())
            if isinstance(msg, str) and json.loads(msg)["op"] == "advertise":
                channels.update({c["topic"]: c for c in json.loads(msg)["channels"]})
        subs = {i: channels[t] for i, t in enumerate(topics)}
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in subs.items()]}))
        got: dict[str, list] = {t: [] for t in topics}
        while not until(got):
            try:
                msg = await asyncio.wait_for(ws.recv(), max(0.0, end - loop.time()))
            except TimeoutError:
                raise AssertionError(f"timed out; (topic, messages, valid) {_summary(got)}") from None
            if isinstance(msg, bytes) and msg[0] == 1:            # message data
                sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
                c = subs[sub_id]
                body = msg[13:]
                got[c["topic"]].append((log_time, json.loads(body) if c["encoding"] == "json" else body))
        return channels, got


def test_view_serves_a_live_hil_pair(tmp_path, mcast, zport, procs, collector):
    cmd_port, stream_port, ws_port = free_port(), free_port(), free_port()

    def relaxed(d):
        # this test is about the view, not the daemon's timing: 50 Hz and generous max ages, so
        # that the pair publishes valid samples on a loaded 2-core machine too (three processes)
        fbg = next(s for s in d["sources"] if s["driver"] == "hyperion")
        fbg["command_port"], fbg["stream_port"] = cmd_port, stream_port
        fbg["scan_rate_hz"] = 50
        d["cycle"].update(rate_hz=50, deadline_ms=18)
        for src in d["sources"]:
            src["max_age_ms"] = 500
        d["sources"][0]["heartbeat_timeout_ms"] = 2000

    cfg = derived_config(tmp_path, "fbg_tendon.yaml", bus=udp_bus(mcast), zenoh_port=zport, patch=relaxed)
    procs("run", "-c", str(cfg))
    col = collector(zport, ["gatewayd/fbg_tendon/wrench/fbg_cosserat", "gatewayd/fbg_tendon/joints"])
    procs("sim", "-c", str(cfg))
    view = procs("view", "fbg_tendon", "--connect", f"tcp/127.0.0.1:{zport}", "--port", str(ws_port),
                 "--rate", "20", "--arrow-scale", str(SCALE))
    wait_until(lambda: "samples/s on" in view.output and "gatewayd view gatewayd/fbg_tendon" in view.output,
               "the view's status line naming the daemon", 20.0, info=lambda: view.output, poll=0.1)

    # the test's own subscriber must be receiving before the view's samples are compared with it
    # (a fresh-clone CI run connected it after the view's first valid samples)
    col.wait_for(lambda: [w for w in col.of("/wrench/fbg_cosserat") if w["valid"]], 20.0,
                 "valid wrenches at the test's Zenoh subscriber")
    topics = ["/wrench/fbg_cosserat", "/joints", "/scene", "/tf", "/fbg/shape", "/health"]

    def enough(got):
        return (any(m["valid"] for _, m in got["/wrench/fbg_cosserat"])
                and any(m["valid"] for _, m in got["/joints"]) and got["/health"]
                and any(e.get("arrow_length") is not None for _, s in got["/scene"] for e in entities(s))
                and len(got["/tf"]) >= 3 and any(m["valid"] for _, m in got["/fbg/shape"]))

    channels, got = asyncio.run(foxglove_session(ws_port, topics, enough, 25.0))
    assert channels["/wrench/fbg_cosserat"]["schemaName"] == "gatewayd.view.Wrench"
    assert channels["/joints"]["encoding"] == "json" and channels["/joints"]["schemaEncoding"] == "jsonschema"
    assert channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert channels["/scene"]["encoding"] == "protobuf"
    assert channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert "/contact/fbg_rigid" in channels and "/log" in channels

    # the wrench: the very sample the Zenoh subscriber got (same seq), force and P_C unchanged
    zw = {w["seq"]: w for w in col.of("/wrench/fbg_cosserat")}
    valid = [(lt, m) for lt, m in got["/wrench/fbg_cosserat"] if m["valid"] and m["seq"] in zw]
    assert valid, "no valid view wrench that the Zenoh subscriber also received"
    for log_time, m in valid:
        z = zw[m["seq"]]
        assert z["valid"]
        assert [m["force"][a] for a in "xyz"] == pytest.approx(z["force"], rel=1e-12, abs=1e-15)
        assert m["force_norm"] == pytest.approx(math.hypot(*z["force"]), rel=1e-9)
        assert m["p_contact"] == pytest.approx(z["p_contact"], abs=1e-12)
        assert m["force_sigma"]["z"] == pytest.approx(math.sqrt(z["cov"][2][2]), rel=1e-9)
        assert m["frame"] == "tip" and m["convention"] == "on_robot" and m["torque"] is None
        assert abs(log_time - round(z["t"] * 1e9)) <= 1                 # log time = source time
        assert 0 <= m["p_contact"] <= 1 and m["force_norm"] < 5.0       # plausible: mN-N at the tip

    # the joints: names from meta, values of the same sample
    zj = {j["seq"]: j for j in col.of("/joints")}
    joints = [m for _, m in got["/joints"] if m["valid"] and m["seq"] in zj]
    assert joints
    for m in joints:
        z = zj[m["seq"]]
        assert m["name"] == ["tendon1", "tendon2", "tendon3", "tendon4"]
        assert m["position"] == pytest.approx(z["q"]) and m["effort"] == pytest.approx(z["tau"])
        assert m["current"] == pytest.approx(z["current"])
        assert all(abs(tau) < 20 for tau in m["effort"])                # N·m, finite (not null)

    # the scene: an arrow at the tip frame, |F|·scale long, along F of the same sample
    by_stamp = {(m["timestamp"]["sec"], m["timestamp"]["nsec"]): m
                for _, m in got["/wrench/fbg_cosserat"] if m["valid"]}
    arrows = [e for _, s in got["/scene"] for e in entities(s) if e["id"] == "wrench/fbg_cosserat"]
    assert arrows and all(e["frame"] == "tip" for e in arrows)
    matched = [(e, by_stamp[e["stamp"]]) for e in arrows if e["stamp"] in by_stamp]
    assert matched, "no scene arrow with the time of a received wrench message"
    for e, m in matched:
        assert e["arrow_length"] == pytest.approx(m["force_norm"] * SCALE, rel=1e-9, abs=1e-12)
        if m["force_norm"] > 1e-6:
            d = [m["force"][a] / m["force_norm"] for a in "xyz"]
            assert rotate_x(e["orientation"]) == pytest.approx(d, abs=1e-6)

    # the FBG shape as a line in the base frame, and base → tip at its last point
    lines = [e for _, s in got["/scene"] for e in entities(s) if e["id"] == "fbg/shape"]
    assert lines and lines[-1]["frame"] == "base" and len(lines[-1]["points"]) == 49
    shapes = {(m["timestamp"]["sec"], m["timestamp"]["nsec"]): m for _, m in got["/fbg/shape"] if m["valid"]}
    tfs = [t for _, b in got["/tf"] for t in transforms(b)]
    assert {(t["parent"], t["child"]) for t in tfs} == {("base", "tip")}
    for t in tfs:
        if t["stamp"] in shapes:
            tip = shapes[t["stamp"]]["tip"]
            assert t["translation"] == pytest.approx((tip["x"], tip["y"], tip["z"]), abs=1e-12)
    assert 0.2 < tfs[-1]["translation"][2] <= 0.21 + 1e-9                  # the 210 mm rod's tip

    # health: the daemon's record as published
    h = got["/health"][-1][1]
    assert h["state"] in ("ok", "degraded", "error") and {"fbg", "tendons"} <= set(h["sources"])
    assert h["timestamp"]["sec"] == int(h["t"])

    assert view.stop() == 0                                             # SIGTERM: a clean stop
    assert "Traceback" not in view.output, view.output
    n_in, n_out = map(int, re.search(r"stopped \((\d+) samples in, (\d+) messages out\)", view.output).groups())
    assert n_in >= len(got["/wrench/fbg_cosserat"]) + len(got["/joints"])
    assert n_out >= sum(len(v) for v in got.values())


def _fk(q):
    """base ← tcp of config/robots/arm7.urdf at q, by pinocchio here (not via gatewayd)."""
    import numpy as np
    import pinocchio as pin

    from conftest import CONFIG
    model = pin.buildModelFromUrdf(str(CONFIG / "robots" / "arm7.urdf"))
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.array(q, dtype=float))
    m = data.oMf[model.getFrameId("tcp")]
    return np.array(m.translation), np.array(m.rotation)


def test_view_draws_the_arm7_wrenches_at_the_tcp(tmp_path, mcast, zport, procs, collector):
    """arm7: the view loads the model meta names (package:robots/arm7.urdf), publishes base → tcp
    (the FK pose of the newest joints sample) and base → tcp_base (its position, base axes), and
    draws the kf arrow in tcp_base."""
    import numpy as np

    def kf_only(d):
        d["estimators"] = [e for e in d["estimators"] if e["name"] == "kf"]   # a 2-core machine

    cfg = derived_config(tmp_path, "arm7.yaml", bus=udp_bus(mcast), zenoh_port=zport, patch=kf_only)
    procs("run", "-c", str(cfg))
    col = collector(zport, ["gatewayd/arm7/joints"])
    procs("sim", "-c", str(cfg))
    ws_port = free_port()
    view = procs("view", "arm7", "--connect", f"tcp/127.0.0.1:{zport}", "--port", str(ws_port), "--rate", "20")
    wait_until(lambda: "samples/s on" in view.output and "gatewayd view gatewayd/arm7" in view.output,
               "the view's status line naming the daemon", 20.0, info=lambda: view.output, poll=0.1)

    def stamp_of(t):
        ns = round(t * 1e9)
        return ns // 1_000_000_000, ns % 1_000_000_000

    def tcp_tfs(got):
        return [t for _, b in got["/tf"] for t in transforms(b) if t["child"] == "tcp"]

    def matched(got):
        zj = {stamp_of(j["t"]): j for j in col.of("/joints") if j["valid"]}
        return [(t, zj[t["stamp"]]) for t in tcp_tfs(got) if t["stamp"] in zj]

    def enough(got):
        return (len(matched(got)) >= 5
                and any(e["id"] == "wrench/kf" and e.get("arrow_length") is not None
                        for _, s in got["/scene"] for e in entities(s)))

    _, got = asyncio.run(foxglove_session(ws_port, ["/tf", "/scene"], enough, 25.0))
    tfs = [t for _, b in got["/tf"] for t in transforms(b)]
    assert {(t["parent"], t["child"]) for t in tfs} == {("base", "tcp"), ("base", "tcp_base")}
    by_stamp = {t["stamp"]: t for t in tfs if t["child"] == "tcp_base"}
    for t, j in matched(got):
        p, R = _fk(j["q"])              # the daemon's joints sample of the transform's time
        assert t["translation"] == pytest.approx(p.tolist(), abs=2e-3)                  # a few mm
        x, y, z, w = t["rotation"]
        assert math.isclose(x * x + y * y + z * z + w * w, 1.0, rel_tol=1e-9)
        assert rotate_x(t["rotation"]) == pytest.approx(R[:, 0].tolist(), abs=1e-6)     # TCP x axis
        pos = by_stamp[t["stamp"]]
        assert pos["translation"] == t["translation"] and pos["rotation"] == (0.0, 0.0, 0.0, 1.0)
    assert 0.3 < np.linalg.norm(tcp_tfs(got)[-1]["translation"]) < 1.5         # an arm's reach, not 0
    arrows = [e for _, s in got["/scene"] for e in entities(s) if e["id"] == "wrench/kf"]
    assert arrows and all(e["frame"] == "tcp_base" for e in arrows)
    assert view.stop() == 0 and "Traceback" not in view.output, view.output
    assert "no TCP pose" not in view.output, view.output
