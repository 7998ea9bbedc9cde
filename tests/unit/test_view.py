"""`gatewayd view`'s conversions (gatewayd/foxglove_msgs.py): daemon samples, encoded and decoded
with gatewayd.codec as the daemon publishes them, → the Foxglove messages the view logs; and the
shipped Foxglove layout (it is build_layout()'s output and plots only fields the view publishes)."""
from __future__ import annotations

import json
import math
import random
import re

import pytest

from conftest import CONFIG
from gatewayd import codec
from gatewayd import foxglove_msgs as fm
from gatewayd.view import SHIPPED_ESTIMATORS, SHIPPED_JOINTS, build_layout, prefix_depth, shipped_layout_path

T = 1734567890.123456789


def wire(c, **kw):
    """The binary sample the daemon would put, decoded as a subscriber decodes it."""
    return codec.decode(c.encoding, c.binary(**kw))


def test_stream_kind_from_encoding_and_key():
    assert fm.stream_kind("wrench/kf", codec.encoding_string("wrench")) == "wrench"
    assert fm.stream_kind("sim/truth/wrench", codec.encoding_string("wrench")) == "wrench"
    assert fm.stream_kind("fbg/shape", codec.encoding_string("shape")) == "shape"
    assert fm.stream_kind("anything", codec.encoding_string("joints")) == "joints"
    js = codec.encoding_string("json")
    assert [fm.stream_kind(k, js) for k in ("wrench/kf", "contact/qs", "joints", "sim/truth/joints", "pressures",
                                             "fbg/peaks", "fbg/shape", "health", "loadcell/raw")] == \
        ["wrench", "contact", "joints", "joints", "pressures", "peaks", "shape", "health", "raw"]


def test_wrench_6d_binary():
    cov = [[(i + 1) * (j == i) + 0.01 * (i != j) for j in range(6)] for i in range(6)]
    w = wire(codec.WrenchCodec("kf", "tcp"), seq=7, t=T, force=[3.0, -4.0, 12.0], torque=[0.1, 0.2, -0.2],
             cov=cov, p_contact=0.999, contact=True)
    m = fm.wrench_message(w, estimator="kf", frame="tcp", convention="on_robot")
    assert m["timestamp"] == {"sec": 1734567890, "nsec": round(T * 1e9) % 1_000_000_000}
    assert m["seq"] == 7 and m["valid"] and m["contact"] is True and m["p_contact"] == 0.999
    assert m["force"] == {"x": 3.0, "y": -4.0, "z": 12.0} and m["force_norm"] == 13.0
    assert m["torque"] == {"x": 0.1, "y": 0.2, "z": -0.2} and m["torque_norm"] == pytest.approx(0.3)
    assert m["force_sigma"] == pytest.approx({"x": 1.0, "y": math.sqrt(2), "z": math.sqrt(3)})
    assert m["torque_sigma"] == pytest.approx({"x": 2.0, "y": math.sqrt(5), "z": math.sqrt(6)})
    assert (m["estimator"], m["frame"], m["convention"]) == ("kf", "tcp", "on_robot")
    json.loads(codec.encode_json(m))                                # strict JSON


def test_wrench_force_only_json_and_invalid():
    c = codec.WrenchCodec("quasi_static", "tip", "by_robot")
    js = codec.decode(c.json_encoding, c.json(seq=1, t=T, force=[0.5, 0.0, 0.0], cov=[[0.04, 0, 0], [0, 0.09, 0],
                                                                                      [0, 0, 0.16]]))
    m = fm.wrench_message(js, estimator="ignored")
    assert (m["estimator"], m["frame"], m["convention"]) == ("quasi_static", "tip", "by_robot")   # from the sample
    assert m["torque"] is None and m["torque_norm"] is None and m["torque_sigma"] is None
    assert m["force_sigma"] == pytest.approx({"x": 0.2, "y": 0.3, "z": 0.4})
    assert m["p_contact"] is None                                   # NaN: the estimator gives none
    bad = wire(c, seq=2, t=T, force=[5.0, 5.0, 5.0], cov=[[1, 0, 0], [0, 1, 0], [0, 0, 1]], p_contact=0.9,
               contact=True, valid=False)
    m = fm.wrench_message(bad, estimator="quasi_static", frame="tip")
    assert m["valid"] is False and m["seq"] == 2 and m["timestamp"] is not None
    assert m["force"] is None and m["force_norm"] is None and m["p_contact"] is None and m["contact"] is None
    assert fm.wrench_arrow(bad, entity_id="x", label="x", frame="tip", scale=1, color=fm.color_of(0)) is None


def test_joints_names_and_valid_mask():
    c = codec.JointsCodec(3, ["a", "b", "c"])
    j = wire(c, seq=5, t=T, q=[0.1, 0.2, 0.3], dq=[1, 2, 3], tau=[float("nan"), 5, 6], current=[0.5, 0.6, 0.7],
             valid=False, valid_mask=0b101)
    m = fm.joints_message(j, names=["a", "b", "c"])            # binary: the names come from meta
    assert m["name"] == ["a", "b", "c"] and m["valid"] is False and m["valid_mask"] == 5
    assert m["position"] == [0.1, None, 0.3] and m["velocity"] == [1.0, None, 3.0]
    assert m["effort"] == [None, None, 6.0]                    # NaN (not measured) and masked joint
    assert m["current"] == [0.5, None, 0.7]
    m = fm.joints_message(wire(c, seq=6, t=T, q=[0, 0, 0], dq=[0, 0, 0]), names=None)
    assert m["name"] == ["joint1", "joint2", "joint3"] and m["effort"] == [None] * 3
    js = codec.decode(c.json_encoding, c.json(seq=1, t=T, q=[1, 2, 3], dq=[0, 0, 0]))
    assert fm.joints_message(js, names=["x", "y", "z"])["name"] == ["a", "b", "c"]   # the sample's own


def test_contact_pressures_shape_health():
    c = fm.contact_message(wire(codec.ContactCodec("qs"), seq=3, t=T, p_contact=0.99, contact=True,
                                threshold=0.9973, direction=[0, 0, -1]), estimator="qs")
    assert c["p_contact"] == 0.99 and c["contact"] and c["threshold"] == 0.9973
    assert c["direction"] == {"x": 0.0, "y": 0.0, "z": -1.0} and c["estimator"] == "qs"
    p = fm.pressures_message(wire(codec.PressuresCodec(2), seq=1, t=T, p=[1e5, float("nan")]), names=["s1", "s2"])
    assert p["name"] == ["s1", "s2"] and p["pressure"] == [1e5, None]
    pts = [[0, 0, 0.01 * i] for i in range(5)]
    shp = wire(codec.ShapeCodec(5), seq=9, t=T, s=[0.01 * i for i in range(5)], points=pts, kappa=[[0, 1]] * 5)
    m = fm.shape_message(shp)
    assert m["tip"] == {"x": 0.0, "y": 0.0, "z": 0.04} and len(m["points"]) == 5 and m["kappa"][0] == {"x": 0, "y": 1}
    line = fm.shape_line(shp)
    assert line["frame_id"] == "base" and line["line"]["points"][-1] == (0.0, 0.0, 0.04)
    tf = fm.tip_transform(shp, "tip")
    assert (tf["parent"], tf["child"], tf["translation"], tf["t"]) == ("base", "tip", (0.0, 0.0, 0.04), shp["t"])
    assert fm.shape_line({**shp, "valid": False}) is None and fm.tip_transform({**shp, "valid": False}, "tip") is None
    h = {"t": T, "state": "degraded", "sources": {"fbg": {"state": "error"}, "drives": {"state": "ok"}},
         "estimators": {"kf": {"state": "degraded"}}}
    assert fm.health_message(h)["timestamp"]["sec"] == 1734567890 and fm.health_message(h)["sources"] == h["sources"]
    assert fm.health_log(h, None) == {"level": "warning",
                                      "message": "health degraded: source fbg error, estimator kf degraded"}
    assert fm.health_log(h, "degraded") is None
    assert fm.health_log({"state": "ok"}, "degraded") == {"level": "info", "message": "health ok (was degraded)"}


def test_arrow_points_along_the_force_scaled():
    rng = random.Random(3)
    dirs = [(1, 0, 0), (-1, 0, 0), (0, 0, 1), (0, -1e-9, -1)] + \
        [tuple(rng.gauss(0, 1) for _ in range(3)) for _ in range(200)]
    for d in dirs:
        q = fm.quat_x_to(d)
        assert math.isclose(sum(c * c for c in q), 1.0, rel_tol=1e-12)
        n = math.sqrt(sum(c * c for c in d))
        assert fm.rotate(q, (1, 0, 0)) == pytest.approx([c / n for c in d], abs=1e-9)
    assert fm.quat_x_to((0, 0, 0)) == (0.0, 0.0, 0.0, 1.0)
    w = wire(codec.WrenchCodec(), seq=1, t=T, force=[0, 3, 4], cov=[[1, 0, 0], [0, 1, 0], [0, 0, 1]],
             p_contact=0.5)
    a = fm.wrench_arrow(w, entity_id="wrench/qs", label="qs", frame="tcp", scale=0.02, color=fm.color_of(1))
    assert a["id"] == "wrench/qs" and a["frame_id"] == "tcp" and a["t"] == w["t"]
    arrow = a["arrow"]
    assert arrow["shaft_length"] + arrow["head_length"] == pytest.approx(5 * 0.02)
    assert fm.rotate(arrow["orientation"], (1, 0, 0)) == pytest.approx((0, 0.6, 0.8))
    assert a["text"]["position"] == pytest.approx((0, 0.06, 0.08)) and a["text"]["text"] == "qs 5 N P_C 0.50"


def test_scene_and_transforms_encode_as_foxglove_messages():
    w = wire(codec.WrenchCodec(), seq=1, t=T, force=[1, 0, 0], cov=[[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    shp = wire(codec.ShapeCodec(2), seq=1, t=T, s=[0, 0.1], points=[[0, 0, 0], [0, 0, 0.1]], kappa=[[0, 0]] * 2)
    scene = fm.scene_update([fm.wrench_arrow(w, entity_id="wrench/kf", label="kf", frame="tcp", scale=1,
                                             color=fm.color_of(0)), fm.shape_line(shp)], [("wrench/gmo", T)])
    b = scene.encode()
    assert b"wrench/kf" in b and b"fbg/shape" in b and b"wrench/gmo" in b and b"kf 1 N" in b
    tf = fm.frame_transforms([fm.tip_transform(shp, "tip")]).encode()
    assert b"base" in tf and b"tip" in tf


def test_prefix_depth():
    assert prefix_depth("gatewayd/*") == 2 and prefix_depth("lab/arm7/") == 2 and prefix_depth("x") == 1
    for bad in ("", "/", "gatewayd/**", "a//b"):
        with pytest.raises(ValueError):
            prefix_depth(bad)


def _shipped_setups():
    from gatewayd.runtime import Runtime
    from gatewayd.settings import load_settings
    out = {}
    for name in ("arm7", "soft_arm", "fbg_tendon"):
        s = load_settings(CONFIG / f"{name}.yaml")
        rt = Runtime(s, session=None, live=False)
        out[name] = ([e.name for e in s.estimators], len(rt.state.groups["joints"].names))
    return out


def test_shipped_layout_is_built_for_the_shipped_setups():
    shipped = json.loads(shipped_layout_path().read_text())
    assert shipped == json.loads(json.dumps(build_layout()))          # regenerate: see docs/foxglove.md
    setups = _shipped_setups()
    assert sorted(SHIPPED_ESTIMATORS) == sorted(e for ests, _ in setups.values() for e in ests)
    assert SHIPPED_JOINTS == max(n for _, n in setups.values())


def test_layout_plots_only_what_the_view_publishes():
    layout = build_layout()
    panels = layout["configById"]
    assert {p.split("!")[0] for p in panels} == {"3D", "Plot", "RawMessages", "RosOut"}

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])
    assert sorted(leaves(layout["layout"])) == sorted(panels)
    props = {k: s["properties"] for k, s in fm.SCHEMAS.items()}
    topic_kind = {"/joints": "joints", "/health": "health", "/sim/truth/wrench": "wrench"}
    paths = [s["value"] for p in panels.values() for s in p.get("paths", [])]
    assert len(paths) == 2 * len(SHIPPED_ESTIMATORS) + 1 + SHIPPED_JOINTS
    for path in paths:
        topic, field = re.fullmatch(r"(/[\w/]+)\.(\w+)(?:\[\d+\])?", path).groups()
        kind = topic_kind.get(topic) or topic.split("/")[1]
        assert field in props[kind], path
    assert panels["RawMessages!health"]["topicPath"] == "/health"
    assert set(panels["3D!gatewayd"]["topics"]) == {"/scene", "/tf"}
    custom = build_layout(["a"], 2, streams=["wrench/a", "joints"])
    assert [s["value"] for s in custom["configById"]["Plot!force"]["paths"]] == ["/wrench/a.force_norm"]
    assert len(custom["configById"]["Plot!joints"]["paths"]) == 2


# ---- the TCP pose: meta's robot models, forward kinematics, arrows at the TCP ------------------

ARM7_URDF = CONFIG / "robots" / "arm7.urdf"
ARM7_JOINTS = [f"joint{i}" for i in range(1, 8)]
Q = [0.31, -0.72, 0.45, 1.23, -0.58, 0.94, -1.1]


def _oMf(q, urdf=ARM7_URDF, frame="tcp"):
    """pinocchio's own TCP pose, computed here from the URDF file (not via gatewayd)."""
    import numpy as np
    import pinocchio as pin
    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.array(q, dtype=float))
    m = data.oMf[model.getFrameId(frame)]
    return np.array(m.translation), np.array(m.rotation)


def _rot(quat):
    import numpy as np
    import pinocchio as pin
    x, y, z, w = quat
    assert math.isclose(x * x + y * y + z * z + w * w, 1.0, rel_tol=1e-12)
    return np.array(pin.Quaternion(w, x, y, z).toRotationMatrix())


def test_meta_names_the_estimators_models(tmp_path):
    from types import SimpleNamespace

    import yaml

    from gatewayd.runtime import Runtime
    from gatewayd.settings import load_settings

    def meta_of(path):
        rt = Runtime(load_settings(path), session=None, live=False)
        rt.publisher = SimpleNamespace(zid=None)
        return {e["name"]: e for e in rt.reporter.meta()["estimators"]}
    arm7 = meta_of(CONFIG / "arm7.yaml")
    assert {n: e["model"] for n, e in arm7.items()} == \
        {n: {"urdf": "package:robots/arm7.urdf", "frame": "tcp"} for n in ("kf", "gmo", "gmo_weighted")}
    assert meta_of(CONFIG / "soft_arm.yaml")["quasi_static"]["model"] == \
        {"urdf": "package:robots/soft_arm.urdf", "frame": "tcp"}
    assert all("model" not in e for e in meta_of(CONFIG / "fbg_tendon.yaml").values())
    # a path relative to the config's directory is published absolute: a viewer can load it
    data = yaml.safe_load((CONFIG / "arm7.yaml").read_text())
    (tmp_path / "robots").mkdir()
    (tmp_path / "robots" / "my.urdf").write_text(ARM7_URDF.read_text())
    for e in data["estimators"]:
        e["urdf"] = "robots/my.urdf"
    (tmp_path / "cfg.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    assert meta_of(tmp_path / "cfg.yaml")["kf"]["model"] == {"urdf": str(tmp_path / "robots" / "my.urdf"),
                                                              "frame": "tcp"}


def test_tcp_fk_equals_pinocchios_oMf():
    from gatewayd.view import TcpKinematics
    rng = random.Random(5)
    for spec in ("package:robots/arm7.urdf", str(ARM7_URDF)):
        kin = TcpKinematics.load(spec, "tcp")
        for q in [Q, [0.0] * 7] + [[rng.uniform(-2, 2) for _ in range(7)] for _ in range(20)]:
            p_ref, R_ref = _oMf(q)
            p, quat = kin.pose(q, ARM7_JOINTS)
            assert p == pytest.approx(p_ref.tolist(), abs=1e-12)
            assert _rot(quat) == pytest.approx(R_ref, abs=1e-12)
            # the joints stream's order is mapped by name, not assumed to be the model's
            perm = [6, 2, 0, 5, 1, 3, 4]
            p2, quat2 = kin.pose([q[i] for i in perm], [ARM7_JOINTS[i] for i in perm])
            assert p2 == pytest.approx(p, abs=1e-15) and quat2 == pytest.approx(quat, abs=1e-15)
    assert kin.pose(Q, ARM7_JOINTS, use=[True] * 6 + [False]) is None       # an invalid joint: no pose
    with pytest.raises(ValueError, match="joint7"):
        kin.pose(Q[:6], ARM7_JOINTS[:6])
    soft = TcpKinematics.load("package:robots/soft_arm.urdf", "tcp")       # soft_arm: by name too
    names = ["rot1", "rot2", "rot3", "seg1", "seg2", "seg3", "seg4"]
    q = [0.2, -0.3, 0.4, 0.15, -0.1, 0.25, 0.05]
    by_model = {n: v for n, v in zip(names, q)}
    p_ref, R_ref = _oMf([by_model[n] for n in (j for j, _, _ in soft.joints)],
                        urdf=CONFIG / "robots" / "soft_arm.urdf")
    p, quat = soft.pose(q, names)
    assert p == pytest.approx(p_ref.tolist(), abs=1e-12) and _rot(quat) == pytest.approx(R_ref, abs=1e-12)


class _FakeSub:
    def __init__(self):
        self.queue: list = []

    def try_recv(self):
        return self.queue.pop(0) if self.queue else None

    def undeclare(self):
        pass


class _FakeSession:
    def __init__(self):
        self.sub = _FakeSub()

    def declare_subscriber(self, keyexpr, handler):
        return self.sub

    def put(self, key: str, encoding: str, payload: bytes) -> None:
        from types import SimpleNamespace
        self.sub.queue.append(SimpleNamespace(key_expr=key, encoding=encoding,
                                              payload=SimpleNamespace(to_bytes=lambda: payload)))


class _Sink:
    """Stands in for the view's /scene and /tf channels: a client is subscribed."""

    def __init__(self):
        self.logged = 0

    def has_sinks(self):
        return True

    def log(self, msg, log_time=None):
        msg.encode()
        self.logged += 1


def _view(urdf: str | None, err):
    import foxglove

    from gatewayd.view import View
    session = _FakeSession()
    v = View(session, foxglove.Context(), prefix="gatewayd/arm7", rate_hz=50, arrow_scale=0.02, err=err)
    v.scene, v.tf = _Sink(), _Sink()
    meta = {"robot": "arm7", "signals": {"joints": {"names": ARM7_JOINTS}},
            "estimators": [{"name": n, "type": "kalman", "frame": "tcp", "convention": "on_robot",
                            **({"model": {"urdf": urdf, "frame": "tcp"}} if urdf else {})}
                           for n in ("kf", "gmo")]}
    v.set_meta(meta)
    return v, session


def _feed(session, q, force, t=T):
    jc, wc = codec.JointsCodec(7), codec.WrenchCodec("kf", "tcp")     # binary: names from meta
    session.put("gatewayd/arm7/joints", jc.encoding, jc.binary(seq=1, t=t, q=q, dq=[0.0] * 7))
    session.put("gatewayd/arm7/wrench/kf", wc.encoding,
                wc.binary(seq=1, t=t, force=force, torque=[0.0] * 3, cov=[[float(i == k) for k in range(6)]
                                                                           for i in range(6)], p_contact=0.9))


def test_arrow_starts_at_the_tcp_and_points_along_f_in_base_axes():
    import io

    import numpy as np
    err = io.StringIO()
    v, session = _view("package:robots/arm7.urdf", err)
    force = [3.0, -4.0, 12.0]
    _feed(session, Q, force)
    n, scene, deleted, transforms = v.collect()
    assert n == 2 and not deleted and err.getvalue() == ""
    tfs = {(t["parent"], t["child"]): t for t in transforms}
    assert set(tfs) == {("base", "tcp"), ("base", "tcp_base")}
    p_ref, R_ref = _oMf(Q)
    pose, pos = tfs["base", "tcp"], tfs["base", "tcp_base"]
    assert pose["translation"] == pytest.approx(p_ref.tolist(), abs=1e-12) and pose["t"] == pytest.approx(T)
    assert _rot(pose["rotation"]) == pytest.approx(R_ref, abs=1e-12)
    assert pos["translation"] == pose["translation"] and pos["rotation"] == (0.0, 0.0, 0.0, 1.0)
    (arrow,) = [e for e in scene if e["id"] == "wrench/kf"]
    assert arrow["frame_id"] == "tcp_base"
    # compose: base ← tcp_base ← arrow; the arrow starts at the TCP and ends at TCP + scale·F
    a = arrow["arrow"]
    start = np.array(pos["translation"]) + _rot(pos["rotation"]) @ np.array(a["position"])
    length = a["shaft_length"] + a["head_length"]
    end = np.array(pos["translation"]) + _rot(pos["rotation"]) @ (
        np.array(a["position"]) + np.array(fm.rotate(a["orientation"], (length, 0.0, 0.0))))
    assert start == pytest.approx(p_ref, abs=1e-12)
    assert end == pytest.approx(p_ref + 0.02 * np.array(force), abs=1e-9)
    # the same arrow drawn in the rotated tcp frame would point elsewhere: the frame matters
    wrong = p_ref + R_ref @ np.array(fm.rotate(a["orientation"], (length, 0.0, 0.0)))
    assert np.linalg.norm(wrong - end) > 0.05
    # the pump logs the scene and the transforms (protobuf-encodable) once per output period
    _feed(session, Q, force, t=T + 0.02)
    assert v.pump() == 2 and v.scene.logged == 1 and v.tf.logged == 1
    # a wrench without new joints stays at the last known TCP
    wc = codec.WrenchCodec("gmo", "tcp")
    session.put("gatewayd/arm7/wrench/gmo", wc.encoding, wc.binary(seq=2, t=T + 0.04, force=[1.0, 0, 0],
                                                                    torque=[0.0] * 3, cov=np.eye(6).tolist()))
    _, scene, _, transforms = v.collect()
    assert transforms == [] and scene[0]["frame_id"] == "tcp_base"


def test_invalid_joints_give_no_pose():
    import io
    v, session = _view("package:robots/arm7.urdf", io.StringIO())
    jc = codec.JointsCodec(7)
    session.put("gatewayd/arm7/joints", jc.encoding, jc.binary(seq=1, t=T, q=Q, dq=[0.0] * 7, valid=False,
                                                               valid_mask=0b0111111))
    assert v.collect()[3] == []
    session.put("gatewayd/arm7/joints", jc.encoding, jc.binary(seq=2, t=T, q=Q, dq=[0.0] * 7, valid=False,
                                                               valid_mask=0b1111111))
    assert len(v.collect()[3]) == 2                                 # every joint the model needs is valid


def test_missing_model_degrades_to_the_root_tcp_frame(tmp_path):
    import io
    err = io.StringIO()
    missing = str(tmp_path / "elsewhere" / "arm7.urdf")            # a path on the daemon's host only
    v, session = _view(missing, err)
    v.set_meta(v.meta)                                              # meta is asked again every 30 s
    assert v.kinematics == {}
    notes = err.getvalue().strip().splitlines()
    assert len(notes) == 1 and missing in notes[0] and "no TCP pose" in notes[0], notes
    force = [0.0, 3.0, 4.0]
    _feed(session, Q, force)
    n, scene, deleted, transforms = v.collect()
    assert n == 2 and transforms == []
    (arrow,) = scene
    assert arrow["frame_id"] == "tcp" and arrow["arrow"]["position"] == (0.0, 0.0, 0.0)   # as before
    assert fm.rotate(arrow["arrow"]["orientation"], (1, 0, 0)) == pytest.approx((0, 0.6, 0.8))
    assert len(err.getvalue().strip().splitlines()) == 1
    # a daemon whose meta has no models (fbg_tendon, an older daemon): the same, without a note
    err2 = io.StringIO()
    v2, session2 = _view(None, err2)
    _feed(session2, Q, force)
    _, scene, _, transforms = v2.collect()
    assert transforms == [] and v2.kinematics == {} and scene[0]["frame_id"] == "tcp" and err2.getvalue() == ""
