"""MCAP recording with real components: `gatewayd run` + `gatewayd sim` (fbg_tendon: CAN drives on
udp_multicast, Hyperion interrogator on TCP) and real Zenoh on loopback.

* `gatewayd record` from another process: the file is read back with the `mcap` reader, the ROS 2
  channels decoded with rosbags and checked field by field against the stream as a subscriber
  decodes it; Ctrl-C ends it cleanly (no traceback, summary and index written).
* `run --record X.mcap` → `replay X.mcap`: the replayed streams equal the live ones.
"""
from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from conftest import ROOT, derived_config, free_port, udp_bus

pytestmark = pytest.mark.hil

PREFIX = "gatewayd/fbg_tendon"


def _fbg_config(tmp_path, mcast, zport, encodings=None):
    cmd_port, stream_port = free_port(), free_port()

    def patch(d):
        fbg = next(s for s in d["sources"] if s["driver"] == "hyperion")
        fbg["command_port"], fbg["stream_port"] = cmd_port, stream_port
        if encodings:
            d["publish"]["encodings"] = encodings

    return derived_config(tmp_path, "fbg_tendon.yaml", bus=udp_bus(mcast), zenoh_port=zport, patch=patch)


def _messages(path):
    from mcap.reader import make_reader
    with open(path, "rb") as fh:
        r = make_reader(fh)
        summary = r.get_summary()
        msgs = [(sch, ch, m) for sch, ch, m in r.iter_messages(log_time_order=True)]
        meta = {m.name: dict(m.metadata) for m in r.iter_metadata()}
    return summary, msgs, meta


def _same(a, b):
    """Equal floats, NaN (binary) equal to None (JSON null) and to NaN."""
    na = a is None or (isinstance(a, float) and math.isnan(a))
    nb = b is None or (isinstance(b, float) and math.isnan(b))
    return na and nb or a == b


def test_record_writes_every_stream_with_its_schema(tmp_path, mcast, zport, procs, collector):
    from rosbags.typesys import Stores, get_typestore

    from gatewayd import codec
    cfg = _fbg_config(tmp_path, mcast, zport, encodings={"joints": "json"})   # wrenches stay binary
    procs("run", "-c", str(cfg))
    col = collector(zport, [f"{PREFIX}/joints", f"{PREFIX}/wrench/fbg_rigid", f"{PREFIX}/fbg/peaks"])
    out = tmp_path / "streams.mcap"
    rec = subprocess.Popen([sys.executable, "-m", "gatewayd.cli", "record", str(out), f"{PREFIX}/**",
                            "--connect", f"tcp/127.0.0.1:{zport}"], cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        procs("sim", "-c", str(cfg))
        col.wait_for(lambda: len(col.of("/joints")) > 300 and len(col.of("/fbg/peaks")) > 100, 20,
                     "300 joint samples and 100 FBG scans")
    finally:
        rec.send_signal(signal.SIGINT)                      # Ctrl-C
        _, err = rec.communicate(timeout=10)
    assert rec.returncode == 0, err
    assert "Traceback" not in err, err
    assert "gatewayd record: done," in err and " samples " in err and " MB " in err, err

    summary, msgs, meta = _messages(out)
    assert summary is not None and summary.chunk_indexes, "finalised: summary and chunk index"
    assert summary.statistics.message_count == len(msgs) > 0
    by_topic: dict[str, list] = {}
    for sch, ch, m in msgs:
        by_topic.setdefault(ch.topic, []).append((sch, ch, m))
    meta_reply = json.loads(meta[f"{PREFIX}/meta"]["json"])
    assert meta_reply["robot"] == "fbg_tendon"

    ts = get_typestore(Stores.ROS2_HUMBLE)
    # joints (published as JSON): sensor_msgs/msg/JointState, names from the samples
    live = {j["seq"]: j for j in col.of("/joints")}          # MCAP sequence = the stream's seq
    recs = by_topic[f"/{PREFIX}/joints"]
    sch, ch, _ = recs[0]
    assert (ch.message_encoding, sch.name, sch.encoding) == ("cdr", "sensor_msgs/msg/JointState", "ros2msg")
    matched = 0
    for _, _, m in recs:
        js = ts.deserialize_cdr(m.data, "sensor_msgs/msg/JointState")
        t_ns = js.header.stamp.sec * 10**9 + js.header.stamp.nanosec
        assert m.publish_time == t_ns
        j = live.get(m.sequence)
        if j is None:
            continue
        matched += 1
        assert codec._t_ns(j["t"]) == t_ns
        assert list(js.name) == j["names"] == ["tendon1", "tendon2", "tendon3", "tendon4"]
        for got, want in ((js.position, j["q"]), (js.velocity, j["dq"]), (js.effort, j["tau"])):
            assert all(_same(float(a), b) for a, b in zip(got, want)), (got, want)
    # both saw the daemon over different windows (the test's subscriber keeps receiving after the
    # recorder's Ctrl-C): compare where both were listening
    lo, hi = min(m.sequence for _, _, m in recs), max(m.sequence for _, _, m in recs)
    both = sum(lo <= s <= hi for s in live)
    assert matched > 0.9 * both and matched > 200, (matched, len(recs), len(live), both)

    # wrench (published binary): geometry_msgs/msg/WrenchStamped, its frame from <prefix>/meta
    frame = next(e["frame"] for e in meta_reply["estimators"] if e["name"] == "fbg_rigid")
    live = {w["seq"]: w for w in col.of("/wrench/fbg_rigid")}
    recs = by_topic[f"/{PREFIX}/wrench/fbg_rigid"]
    assert recs[0][0].name == "geometry_msgs/msg/WrenchStamped" and recs[0][1].message_encoding == "cdr"
    matched = 0
    for _, _, m in recs:
        w = ts.deserialize_cdr(m.data, "geometry_msgs/msg/WrenchStamped")
        assert w.header.frame_id == frame
        ref = live.get(m.sequence)
        if ref is None:
            continue
        matched += 1
        assert w.header.stamp.sec * 10**9 + w.header.stamp.nanosec == codec._t_ns(ref["t"])
        f, tq = w.wrench.force, w.wrench.torque
        assert [f.x, f.y, f.z] == ref["force"]
        assert all(_same(a, b) for a, b in zip([tq.x, tq.y, tq.z], ref["torque"] or [None] * 3))
    assert matched > 200, matched

    # a binary stream without a ROS type: its own encoding, decodable by gatewayd.codec
    recs = by_topic[f"/{PREFIX}/fbg/peaks"]
    assert recs[0][1].message_encoding == "application/octet-stream;gatewayd.peaks.v1"
    assert recs[0][1].metadata["schema"] == "gatewayd.peaks.v1"
    live = {p["serial"]: p for p in col.of("/fbg/peaks")}
    decoded = [codec.decode(ch.message_encoding, m.data) for _, ch, m in recs]
    both = [d for d in decoded if d["serial"] in live]
    assert len(both) > 50 and all(d["peaks"] == live[d["serial"]]["peaks"] for d in both)
    # JSON (health): message encoding json with a jsonschema schema
    sch, ch, m = by_topic[f"/{PREFIX}/health"][0]
    assert (ch.message_encoding, sch.encoding) == ("json", "jsonschema")
    assert set(json.loads(sch.data)["properties"]) >= {"t", "state", "sources"}
    assert json.loads(m.data)["sources"]["fbg"]["counters"]["scans"] >= 0


def test_record_with_nothing_published_stops_on_duration(tmp_path, zport):
    out = tmp_path / "empty.mcap"
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "record", str(out), "--duration", "1",
                        "--connect", f"tcp/127.0.0.1:{zport}"], cwd=ROOT, capture_output=True,
                       text=True, timeout=20)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr and "no sample on gatewayd/**" in r.stderr, r.stderr
    summary, msgs, _ = _messages(out)
    assert summary is not None and msgs == []


def test_run_record_mcap_replays_to_the_live_streams(tmp_path, mcast, zport, procs, collector):
    cfg = _fbg_config(tmp_path, mcast, zport)
    raw = tmp_path / "raw.mcap"
    run = procs("run", "-c", str(cfg), "--record", str(raw))
    col = collector(zport, [f"{PREFIX}/joints", f"{PREFIX}/fbg/peaks", f"{PREFIX}/wrench/fbg_rigid",
                            f"{PREFIX}/health"])
    sim = procs("sim", "-c", str(cfg))
    col.wait_for(lambda: len(col.of("/fbg/peaks")) > 200 and len(col.of("/joints")) > 400, 20,
                 "live joints and FBG peaks")
    sim.stop()
    time.sleep(0.3)
    assert run.stop() == 0, run.output
    assert "Traceback" not in run.output, run.output

    summary, msgs, meta = _messages(raw)
    topics = {ch.topic for _, ch, _ in msgs}
    assert topics == {"/can/can0", "/raw/fbg"}, topics
    assert meta["gatewayd"]["robot"] == "fbg_tendon"

    out = tmp_path / "replay.jsonl"
    r = subprocess.run([sys.executable, "-m", "gatewayd.cli", "replay", str(raw), "-c", str(cfg),
                        "--no-zenoh", "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    stats = json.loads(r.stdout.strip().splitlines()[-1])
    assert stats["records"] == len(msgs) and stats["unmapped"] == 0 and stats["bad_records"] == 0, stats
    assert stats["sources"]["fbg"]["scans"] > 200 and stats["sources"]["fbg"]["malformed"] == 0, stats
    replayed: dict[str, list[dict]] = {}
    for line in out.read_text().splitlines():
        s = json.loads(line)
        replayed.setdefault(s["key"].rsplit(f"{PREFIX}/", 1)[1], []).append(s)

    # interrogator scans: the replayed driver decoded every scan the live one had (the stream
    # publishes the newest scan of each cycle, and the cycles follow the clock, wall or log: the
    # scans both published are compared), and each is the same scan at the same time
    last = col.of("/health")[-1]["sources"]["fbg"]["counters"]
    got = stats["sources"]["fbg"]
    assert got["scans"] >= last["scans"] and got["dropped"] == last["dropped"], (got, last)
    rp = {p["serial"]: p for p in replayed["fbg/peaks"]}
    live = col.of("/fbg/peaks")
    same = [p for p in live if p["serial"] in rp]
    assert len(same) > 0.4 * len(live), (len(same), len(live))
    for p in same:
        assert rp[p["serial"]]["t"] == p["t"] and rp[p["serial"]]["peaks"] == p["peaks"], p["serial"]
    # CAN: joint samples at the same times carry the same values
    rj = {j["t"]: j for j in replayed["joints"]}
    live = col.of("/joints")
    same = [j for j in live if j["t"] in rj]
    assert len(same) > 0.8 * len(live), (len(same), len(live))
    for j in same:
        for f in ("q", "dq", "tau", "current"):
            assert rj[j["t"]][f] == j[f], (f, j["t"])
    # the estimators ran on the replayed input over the whole recording
    assert len(replayed["wrench/fbg_rigid"]) > 0.8 * len(col.of("/wrench/fbg_rigid"))


def _record_late_meta(tmp_path, silent: int, done):
    """Record ``late/arm/**`` from a "daemon" (a real Zenoh peer) whose ``late/arm/meta``
    queryable drops its first ``silent`` queries unanswered, publishing health samples until
    ``done(asked)``; returns (the query times, how many came before close, the MCAP's contents)."""
    import zenoh

    from conftest import zenoh_session
    from gatewayd import codec, record
    port = free_port()
    daemon = zenoh_session("peer", listen=[f"tcp/127.0.0.1:{port}"])
    client = zenoh_session("peer", connect=[f"tcp/127.0.0.1:{port}"])
    asked: list[float] = []

    def on_query(query):
        asked.append(time.monotonic())
        if len(asked) > silent:
            query.reply("late/arm/meta", codec.encode_json(LATE_META),
                        encoding=zenoh.Encoding("application/json"))

    qbl = daemon.declare_queryable("late/arm/meta", on_query)
    out = tmp_path / "late.mcap"
    try:
        time.sleep(0.3)                                           # the two peers connect
        rec = record.StreamRecorder(client, str(out), ["late/arm/**"])
        pub = daemon.declare_publisher("late/arm/health")
        wpub = daemon.declare_publisher("late/arm/wrench/kf")
        wc = codec.WrenchCodec("kf")                              # binary: no frame in the sample
        deadline, seq = time.monotonic() + 20, 0
        while time.monotonic() < deadline and not done(asked):
            pub.put(codec.encode_json({"t": time.time(), "state": "ok"}),
                    encoding=zenoh.Encoding("application/json"))
            seq += 1
            wpub.put(wc.binary(seq=seq, t=time.time(), force=[1.0, 2.0, 3.0], torque=[0.1, 0.2, 0.3],
                               cov=np.eye(6)), encoding=zenoh.Encoding(wc.encoding))
            rec.drain(0.05)
        before_close = len(asked)
        rec.close()
    finally:
        qbl.undeclare()
        client.close()
        daemon.close()
    return asked, before_close, _messages(out)


LATE_META = {"robot": "late", "estimators": [{"name": "kf", "frame": "tip"}]}


def _frames(msgs) -> list[str]:
    """The header frames of the recorded ``late/arm/wrench/kf`` messages (rosbags' CDR reader)."""
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE)
    return [ts.deserialize_cdr(m.data, "geometry_msgs/msg/WrenchStamped").header.frame_id
            for _, ch, m in msgs if ch.topic == "/late/arm/wrench/kf"]


def test_record_asks_a_late_meta_again_until_it_answers(tmp_path, monkeypatch):
    """A daemon that does not answer ``meta`` at first (a real queryable on a real Zenoh session
    that drops its first two queries): the recorder keeps asking while samples come, after
    META_RETRY_S and then twice as long each time, and the MCAP gets the reply as metadata once
    it comes — never twice."""
    from gatewayd import record
    monkeypatch.setattr(record, "META_RETRY_S", 0.2)
    asked, _, (summary, msgs, meta) = _record_late_meta(
        tmp_path, 2, lambda a: len(a) >= 3 and time.monotonic() > a[2] + 1.0)   # then 1 s more
    # one ask when the prefix is first seen, then one 0.2 s and one 0.4 s after the previous
    # ask ended (the backoff; a query dropped unanswered ends the ask at once), the third
    # answers; none after it, none at close
    assert len(asked) == 3, f"asked {len(asked)} times"
    assert asked[1] - asked[0] >= 0.19 and asked[2] - asked[1] >= 0.39, asked
    assert json.loads(meta["late/arm/meta"]["json"]) == LATE_META
    assert len(meta) == 1 and len(msgs) > 0
    # the wrench samples that came before the meta were held back, not written without a frame
    frames = _frames(msgs)
    assert len(frames) > 10 and set(frames) == {"tip"}


def test_record_asks_a_missing_meta_once_more_when_it_ends(tmp_path, monkeypatch):
    """A recording that ends before the next ask is due (a short one, or a daemon that was slow
    at first) still asks for ``meta`` once more before it finalises the file."""
    from gatewayd import record
    monkeypatch.setattr(record, "META_RETRY_S", 600.0)
    asked, before_close, (summary, msgs, meta) = _record_late_meta(
        tmp_path, 1, lambda a: bool(a) and time.monotonic() > a[0] + 1.0)
    assert before_close == 1 and len(asked) == 2                  # the first ask, then the one at close
    assert json.loads(meta["late/arm/meta"]["json"]) == LATE_META
    assert len(meta) == 1 and len(msgs) > 0
    frames = _frames(msgs)                                        # held back until the end, then framed
    assert len(frames) > 10 and set(frames) == {"tip"}
