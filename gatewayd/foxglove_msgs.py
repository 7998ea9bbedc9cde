"""Daemon samples → Foxglove messages, for ``gatewayd view`` (docs/foxglove.md).

Pure functions: each takes a sample as :func:`gatewayd.codec.decode` returns it (the JSON field
names of docs/topics.md) and returns what the view logs on its Foxglove channel — a dict for the
JSON channels (plot-able fields, ``timestamp`` = the sample's source time as ``{sec, nsec}``),
a plain description of the 3-D entities (:func:`wrench_arrow`, :func:`shape_line`,
:func:`tip_transform`, :func:`pose_transforms`) that :func:`scene_update` / :func:`frame_transforms` turn into the
well-known ``foxglove.SceneUpdate`` / ``foxglove.FrameTransforms`` messages.

Validity (docs/topics.md): the values of a sample whose ``valid`` is false must not be used, so
they are ``null`` here (gaps in a plot) and its arrow is deleted from the scene; per joint, the
``valid_mask`` decides. NaN ("not available") becomes ``null`` when the dict is written with
:func:`gatewayd.codec.encode_json`.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

#: the 3-D frame of the FBG shape's points (the rod's base; docs/estimators.md: "base axes")
BASE_FRAME = "base"
#: the frame of an arrow whose estimator's frame is not known (no meta yet, binary samples):
#: the estimators' default ``tcp_frame``
DEFAULT_FRAME = "tcp"
#: suffix of the frame a wrench arrow is drawn in when the view knows the TCP pose (forward
#: kinematics): ``tcp`` → ``tcp_base``, origin at the TCP, axes of ``base`` (the wrench's axes)
POSITION_FRAME_SUFFIX = "_base"

_PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
            (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.09, 0.75, 0.81)]
TRUTH_COLOR = (0.6, 0.6, 0.6)


def stream_kind(stream: str, encoding: str) -> str:
    """What a stream is, from its Zenoh encoding (``…;gatewayd.<schema>.v1``) or, for JSON
    samples, from its key below the prefix (``wrench/kf``, ``sim/truth/wrench``, ``joints``,
    ``fbg/shape``, ``health``): one of wrench, contact, joints, pressures, peaks, shape,
    health, raw."""
    _, _, schema = str(encoding).partition(";")
    if schema.startswith("gatewayd.") and schema.count(".") == 2:
        return schema.split(".")[1]
    segs = stream.split("/")
    for kind in ("wrench", "contact"):
        if kind in segs:
            return kind
    if segs[-1] in ("joints", "pressures", "peaks", "shape", "health"):
        return segs[-1]
    return "raw"


def stamp(t: float | None) -> dict[str, int] | None:
    """Seconds since the epoch → Foxglove's ``{sec, nsec}``."""
    if t is None or not math.isfinite(t):
        return None
    ns = round(t * 1e9)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def stamp_ns(t: float | None) -> int | None:
    """Seconds since the epoch → integer ns (a Foxglove message's log time), None if not a time."""
    if t is None or not isinstance(t, (int, float)) or not math.isfinite(t) or t < 0:
        return None
    return round(t * 1e9)


def _num(x: Any) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def _xyz(v: Sequence[float] | None) -> dict[str, float | None] | None:
    if v is None:
        return None
    return {"x": _num(v[0]), "y": _num(v[1]), "z": _num(v[2])}


def _norm(v: Sequence[float] | None) -> float | None:
    if v is None or any(x is None for x in v):
        return None
    n = math.sqrt(sum(x * x for x in v))
    return n if math.isfinite(n) else None


def _sigmas(cov: Sequence[Sequence[float]] | None, first: int) -> list[float] | None:
    if cov is None or len(cov) < first + 3:
        return None
    return [math.sqrt(cov[i][i]) if cov[i][i] is not None and cov[i][i] >= 0 else math.nan
            for i in range(first, first + 3)]


# ---- JSON channels ---------------------------------------------------------------------------

def wrench_message(w: dict, *, estimator: str, frame: str | None = None,
                   convention: str | None = None) -> dict[str, Any]:
    """``wrench/<estimator>`` → the plot-able ``gatewayd.view.Wrench``: force / torque as
    {x, y, z}, their norms, 1σ per axis from the covariance's diagonal, P_C and the decision."""
    ok = bool(w.get("valid", True))
    force = w.get("force") if ok else None
    torque = w.get("torque") if ok else None
    cov = w.get("cov") if ok else None
    return {
        "timestamp": stamp(w.get("t")), "seq": w.get("seq"),
        "estimator": w.get("estimator") or estimator, "frame": w.get("frame") or frame or DEFAULT_FRAME,
        "convention": w.get("convention") or convention, "valid": ok,
        "force": _xyz(force), "force_norm": _norm(force), "force_sigma": _xyz(_sigmas(cov, 0)),
        "torque": _xyz(torque), "torque_norm": _norm(torque),
        "torque_sigma": _xyz(_sigmas(cov, 3)) if torque is not None else None,
        "p_contact": _num(w.get("p_contact")) if ok else None,
        "contact": bool(w.get("contact")) if ok else None,
    }


def contact_message(c: dict, *, estimator: str) -> dict[str, Any]:
    """``contact/<estimator>`` → ``gatewayd.view.Contact``: P_C, decision, threshold, direction."""
    ok = bool(c.get("valid", True))
    return {"timestamp": stamp(c.get("t")), "seq": c.get("seq"),
            "estimator": c.get("estimator") or estimator, "valid": ok,
            "p_contact": _num(c.get("p_contact")) if ok else None,
            "contact": bool(c.get("contact")) if ok else None,
            "threshold": _num(c.get("threshold")),
            "direction": _xyz(c.get("direction")) if ok else None}


def _masked(values: Sequence[float] | None, n: int, use: list[bool]) -> list[float | None]:
    if values is None:
        return [None] * n
    return [_num(v) if u and v is not None else None for v, u in zip(values, use)]


def joint_names(n: int, names: Sequence[str] | None) -> list[str]:
    if names is not None and len(names) == n:
        return [str(x) for x in names]
    return [f"joint{i + 1}" for i in range(n)]


def joints_message(j: dict, *, names: Sequence[str] | None = None) -> dict[str, Any]:
    """``joints`` → ``gatewayd.view.JointStates``: names and per-joint position (rad), velocity
    (rad/s), effort (joint torque, N·m) and motor current (A) as arrays (plot
    ``/joints.position[0]``); a joint whose ``valid_mask`` bit is clear is ``null``."""
    q = j.get("q") or []
    n = len(q)
    ok = bool(j.get("valid", True))
    mask = j.get("valid_mask")
    use = [ok or (mask is not None and bool(mask >> i & 1)) for i in range(n)]
    return {"timestamp": stamp(j.get("t")), "seq": j.get("seq"), "valid": ok,
            "valid_mask": mask, "name": joint_names(n, j.get("names") or names),
            "position": _masked(q, n, use), "velocity": _masked(j.get("dq"), n, use),
            "effort": _masked(j.get("tau"), n, use), "current": _masked(j.get("current"), n, use)}


def pressures_message(p: dict, *, names: Sequence[str] | None = None) -> dict[str, Any]:
    """``pressures`` → ``gatewayd.view.Pressures``: names and pressures (Pa)."""
    vals = p.get("p") or []
    ok = bool(p.get("valid", True))
    return {"timestamp": stamp(p.get("t")), "seq": p.get("seq"), "valid": ok,
            "name": joint_names(len(vals), p.get("names") or names) if vals else [],
            "pressure": [_num(v) if ok and v is not None else None for v in vals]}


def shape_message(s: dict) -> dict[str, Any]:
    """``fbg/shape`` → ``gatewayd.view.Shape``: arc length, points, curvature, and the tip."""
    ok = bool(s.get("valid", True))
    pts = (s.get("points") or []) if ok else []
    return {"timestamp": stamp(s.get("t")), "seq": s.get("seq"), "valid": ok,
            "s": list(s.get("s") or []) if ok else [],
            "points": [_xyz(p) for p in pts],
            "kappa": [{"x": _num(k[0]), "y": _num(k[1])} for k in (s.get("kappa") or [])] if ok else [],
            "tip": _xyz(pts[-1]) if pts else None}


def health_message(h: dict) -> dict[str, Any]:
    """``health`` as the daemon published it, with a Foxglove ``timestamp``."""
    return {"timestamp": stamp(h.get("t")), **h}


def raw_message(body: Any) -> dict[str, Any]:
    """Any other stream, decoded, with a ``timestamp`` when it has a ``t``."""
    if not isinstance(body, dict):
        return {"value": body}
    t = body.get("t")
    return {"timestamp": stamp(t) if isinstance(t, (int, float)) else None, **body}


def health_log(h: dict, previous: str | None) -> dict[str, Any] | None:
    """A ``foxglove.Log`` entry (level, message) when the health state changes (and for the
    first report), naming the sources and estimators that are not ok; else None."""
    state = h.get("state")
    if state == previous:
        return None
    bad = [f"source {name} {e.get('state')}" for name, e in (h.get("sources") or {}).items()
           if isinstance(e, dict) and e.get("state") != "ok"]
    bad += [f"estimator {name} {e.get('state')}" for name, e in (h.get("estimators") or {}).items()
            if isinstance(e, dict) and e.get("state") != "ok"]
    level = {"ok": "info", "degraded": "warning", "error": "error"}.get(str(state), "warning")
    was = f" (was {previous})" if previous is not None else ""
    return {"level": level, "message": f"health {state}{was}" + (": " + ", ".join(bad) if bad else "")}


# ---- 3-D scene -------------------------------------------------------------------------------

def color_of(index: int, truth: bool = False) -> tuple[float, float, float, float]:
    r, g, b = TRUTH_COLOR if truth else _PALETTE[index % len(_PALETTE)]
    return (r, g, b, 1.0)


def quat_x_to(d: Sequence[float]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the shortest rotation that turns the x axis into the direction of ``d``
    (a Foxglove arrow points along its pose's +x); identity for a zero vector."""
    n = math.sqrt(sum(c * c for c in d))
    if not n or not math.isfinite(n):
        return (0.0, 0.0, 0.0, 1.0)
    dx, dy, dz = (c / n for c in d)
    w = 1.0 + dx
    if w < 1e-12:                               # d = −x: half a turn about z
        return (0.0, 0.0, 1.0, 0.0)
    x, y, z = 0.0, -dz, dy                      # x̂ × d
    m = math.sqrt(w * w + y * y + z * z)
    return (x / m, y / m, z / m, w / m)


def rotate(q: Sequence[float], v: Sequence[float]) -> tuple[float, float, float]:
    """Rotate ``v`` by the unit quaternion ``q`` = (x, y, z, w)."""
    x, y, z, w = q
    vx, vy, vz = v
    # t = 2 q_v × v ; v' = v + w t + q_v × t
    tx, ty, tz = 2 * (y * vz - z * vy), 2 * (z * vx - x * vz), 2 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty), vy + w * ty + (z * tx - x * tz), vz + w * tz + (x * ty - y * tx))


def wrench_arrow(w: dict, *, entity_id: str, label: str, frame: str, scale: float,
                 color: tuple[float, float, float, float]) -> dict[str, Any] | None:
    """The 3-D arrow of a wrench sample: at the origin of ``frame``, along the force, ``scale``
    m per N long, with a text label (label, |F|, P_C). The force is taken as given in ``frame``'s
    axes: the estimators' wrench is in base axes at the TCP origin (docs/estimators.md), so
    ``frame`` is the TCP's :func:`position_frame` where the view knows the TCP pose, else the
    estimator's frame itself. None for an invalid sample (its arrow is deleted)."""
    if not w.get("valid", True):
        return None
    f = [float(x) for x in w["force"]]
    mag = math.sqrt(sum(x * x for x in f))
    if not math.isfinite(mag):
        return None
    length = mag * scale
    head = min(0.3 * length, 0.05)
    shaft_d = min(max(0.08 * length, 0.001), 0.01)
    q = quat_x_to(f)
    p = w.get("p_contact")
    text = f"{label} {mag:.3g} N" + (f" P_C {p:.2f}" if p is not None and math.isfinite(p) else "")
    tip = rotate(q, (length, 0.0, 0.0))
    return {"id": entity_id, "frame_id": frame, "t": w.get("t"),
            "arrow": {"position": (0.0, 0.0, 0.0), "orientation": q, "shaft_length": length - head,
                      "shaft_diameter": shaft_d, "head_length": head, "head_diameter": 2.5 * shaft_d,
                      "color": color},
            "text": {"position": tip, "text": text, "color": color}}


def shape_line(s: dict, *, entity_id: str = "fbg/shape", frame: str = BASE_FRAME,
               color: tuple[float, float, float, float] = (0.95, 0.75, 0.1, 1.0)) -> dict[str, Any] | None:
    """The FBG centre line as a line strip in the base frame; None for an invalid sample."""
    pts = s.get("points") or []
    if not s.get("valid", True) or not pts:
        return None
    if not all(all(c is not None and math.isfinite(c) for c in p) for p in pts):
        return None
    return {"id": entity_id, "frame_id": frame, "t": s.get("t"),
            "line": {"points": [tuple(float(c) for c in p) for p in pts], "thickness": 0.003, "color": color}}


def tip_transform(s: dict, child: str, *, parent: str = BASE_FRAME) -> dict[str, Any] | None:
    """``parent`` → ``child`` at the shape's last point, with the parent's axes (the FBG
    estimators' ``tip`` frame: origin at the tip, base axes); None without a valid shape."""
    line = shape_line(s)
    if line is None:
        return None
    return {"parent": parent, "child": child, "t": s.get("t"), "translation": line["line"]["points"][-1],
            "rotation": (0.0, 0.0, 0.0, 1.0)}


def position_frame(frame: str) -> str:
    """The frame with ``frame``'s origin and the base axes (``tcp`` → ``tcp_base``): where a
    wrench that acts at the origin of ``frame`` and is expressed in base axes is drawn."""
    return frame + POSITION_FRAME_SUFFIX


def pose_transforms(frame: str, t: float | None, translation: Sequence[float],
                    rotation: Sequence[float], *, parent: str = BASE_FRAME) -> list[dict[str, Any]]:
    """The transforms of a TCP pose (``translation`` in m, ``rotation`` the unit quaternion
    (x, y, z, w) of base ← ``frame``) at time ``t``: ``parent`` → ``frame`` (the pose itself, so
    the 3-D panel shows the TCP's axes) and ``parent`` → :func:`position_frame` (same origin,
    identity rotation: the frame the wrench arrows are drawn in)."""
    p = tuple(float(c) for c in translation)
    return [{"parent": parent, "child": frame, "t": t, "translation": p,
             "rotation": tuple(float(c) for c in rotation)},
            {"parent": parent, "child": position_frame(frame), "t": t, "translation": p,
             "rotation": (0.0, 0.0, 0.0, 1.0)}]


def _ts(t: float | None):
    from foxglove.messages import Timestamp
    ns = stamp_ns(t)
    return None if ns is None else Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def _v3(p):
    from foxglove.messages import Vector3
    return Vector3(x=p[0], y=p[1], z=p[2])


def _color(c):
    from foxglove.messages import Color
    return Color(r=c[0], g=c[1], b=c[2], a=c[3])


def _pose(position, orientation=(0.0, 0.0, 0.0, 1.0)):
    from foxglove.messages import Pose, Quaternion
    x, y, z, w = orientation
    return Pose(position=_v3(position), orientation=Quaternion(x=x, y=y, z=z, w=w))


def scene_update(entities: list[dict], deleted: list[tuple[str, float | None]] = (),
                 lifetime_s: float = 2.0):
    """``foxglove.SceneUpdate`` from :func:`wrench_arrow` / :func:`shape_line` descriptions and
    (entity id, time) deletions."""
    from foxglove.messages import (ArrowPrimitive, LinePrimitive, LinePrimitiveLineType, Point3,
                                   SceneEntity, SceneEntityDeletion, SceneEntityDeletionType,
                                   SceneUpdate, TextPrimitive)
    from foxglove.messages import Duration
    out = []
    for e in entities:
        arrows, texts, lines = [], [], []
        if "arrow" in e:
            a = e["arrow"]
            arrows.append(ArrowPrimitive(pose=_pose(a["position"], a["orientation"]),
                                         shaft_length=a["shaft_length"], shaft_diameter=a["shaft_diameter"],
                                         head_length=a["head_length"], head_diameter=a["head_diameter"],
                                         color=_color(a["color"])))
        if "text" in e:
            tx = e["text"]
            texts.append(TextPrimitive(pose=_pose(tx["position"]), billboard=True, font_size=14.0,
                                       scale_invariant=True, color=_color(tx["color"]), text=tx["text"]))
        if "line" in e:
            ln = e["line"]
            lines.append(LinePrimitive(type=LinePrimitiveLineType.LineStrip, pose=_pose((0.0, 0.0, 0.0)),
                                       thickness=ln["thickness"], scale_invariant=False,
                                       points=[Point3(x=p[0], y=p[1], z=p[2]) for p in ln["points"]],
                                       color=_color(ln["color"])))
        out.append(SceneEntity(timestamp=_ts(e.get("t")), frame_id=e["frame_id"], id=e["id"],
                               lifetime=Duration.from_secs(lifetime_s), frame_locked=True,
                               arrows=arrows, texts=texts, lines=lines))
    dels = [SceneEntityDeletion(timestamp=_ts(t), type=SceneEntityDeletionType.MatchingId, id=i)
            for i, t in deleted]
    return SceneUpdate(deletions=dels, entities=out)


def frame_transforms(transforms: list[dict]):
    """``foxglove.FrameTransforms`` from :func:`tip_transform` / :func:`pose_transforms` descriptions."""
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion
    out = []
    for tf in transforms:
        x, y, z, w = tf["rotation"]
        out.append(FrameTransform(timestamp=_ts(tf.get("t")), parent_frame_id=tf["parent"],
                                  child_frame_id=tf["child"], translation=_v3(tf["translation"]),
                                  rotation=Quaternion(x=x, y=y, z=z, w=w)))
    return FrameTransforms(transforms=out)


# ---- JSON schemas of the view's own channels --------------------------------------------------

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_NUM = {"type": ["number", "null"]}
_VEC = {"type": ["object", "null"], "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_ARR = {"type": "array", "items": _NUM}


def _schema(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object",
            "properties": {"timestamp": _TIME, "seq": {"type": ["integer", "null"]},
                           "valid": {"type": "boolean"}, **props}}


SCHEMAS: dict[str, dict[str, Any]] = {
    "wrench": _schema("gatewayd.view.Wrench", {
        "estimator": {"type": "string"}, "frame": {"type": "string"},
        "convention": {"type": ["string", "null"]}, "force": _VEC, "force_norm": _NUM,
        "force_sigma": _VEC, "torque": _VEC, "torque_norm": _NUM, "torque_sigma": _VEC,
        "p_contact": _NUM, "contact": {"type": ["boolean", "null"]}}),
    "contact": _schema("gatewayd.view.Contact", {
        "estimator": {"type": "string"}, "p_contact": _NUM, "contact": {"type": ["boolean", "null"]},
        "threshold": _NUM, "direction": _VEC}),
    "joints": _schema("gatewayd.view.JointStates", {
        "valid_mask": {"type": ["integer", "null"]}, "name": {"type": "array", "items": {"type": "string"}},
        "position": _ARR, "velocity": _ARR, "effort": _ARR, "current": _ARR}),
    "pressures": _schema("gatewayd.view.Pressures", {
        "name": {"type": "array", "items": {"type": "string"}}, "pressure": _ARR}),
    "shape": _schema("gatewayd.view.Shape", {
        "s": _ARR, "points": {"type": "array", "items": _VEC},
        "kappa": {"type": "array", "items": {"type": "object", "properties": {"x": _NUM, "y": _NUM}}},
        "tip": _VEC}),
    "health": {"title": "gatewayd.view.Health", "type": "object",
               "properties": {"timestamp": _TIME, "t": {"type": "number"},
                              "state": {"type": "string", "enum": ["ok", "degraded", "error"]},
                              "sources": {"type": "object"}, "estimators": {"type": "object"}}},
}
