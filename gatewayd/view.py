"""``gatewayd view``: a live Foxglove view of any daemon (docs/foxglove.md).

One Zenoh subscriber on ``<prefix>/**`` (a ring buffer: a slow viewer drops samples, it never
slows the daemon's publishers); a pump thread that, ``rate`` times a second, takes the newest
sample of every key, decodes it with :mod:`gatewayd.codec`, turns it into Foxglove messages
with :mod:`gatewayd.foxglove_msgs` and logs them on the channels of a foxglove-sdk WebSocket
server. A second thread asks ``<prefix>/meta`` for what binary samples do not carry (estimator
frames and conventions, joint names). Nothing here calls Zenoh from a Zenoh callback.

Foxglove topics are the Zenoh keys below the daemon's prefix (``/wrench/kf``, ``/joints``,
``/health``…) plus ``/scene`` (foxglove.SceneUpdate: the wrench arrows and the FBG shape),
``/tf`` (foxglove.FrameTransforms) and ``/log`` (foxglove.Log: health state changes). The view
serves one daemon: the first prefix that matches; others are counted and named on stderr.

The TCP pose: for each estimator whose meta entry names a robot model (``model: {urdf, frame}``)
the meta thread loads that model here (:class:`TcpKinematics`); the pump then computes the TCP
pose by forward kinematics from the newest ``joints`` sample, once per output period, publishes
``base`` → ``tcp`` (the pose) and ``base`` → ``tcp_base`` (its position, base axes) on ``/tf``,
and draws the wrench arrows in ``tcp_base``. A model that cannot be loaded here is one stderr
note, and the arrows stay at the origin of the root frame ``tcp``.
"""
from __future__ import annotations

import json
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

from . import codec
from . import foxglove_msgs as fm

#: how long the view waits for the daemon's meta (frames, conventions, joint names) before it
#: converts samples without it (falling back to the documented defaults)
META_WAIT_S = 3.0

#: the kinds whose values are converted to the view's JSON schemas (foxglove_msgs.SCHEMAS)
_CONVERT = {"wrench": fm.wrench_message, "contact": fm.contact_message, "joints": fm.joints_message,
            "pressures": fm.pressures_message, "shape": fm.shape_message, "health": fm.health_message}


class _Key:
    """One Zenoh key of the viewed daemon and its Foxglove channel."""

    __slots__ = ("key", "stream", "kind", "topic", "channel", "n", "name")

    def __init__(self, key: str, stream: str, kind: str, channel: Any):
        self.key, self.stream, self.kind, self.channel = key, stream, kind, channel
        self.topic = "/" + stream
        self.n = 0
        self.name = stream.rsplit("/", 1)[-1]           # estimator name of wrench/<x>, contact/<x>


class TcpKinematics:
    """Forward kinematics of one robot model's TCP frame: the model a daemon's estimator uses
    (its meta ``model.urdf``, resolved on this host) and the frame its wrench acts at."""

    def __init__(self, model: Any, frame: str, spec: str = ""):
        import pinocchio as pin

        from .estimators.model import frame_id
        self.pin, self.model, self.frame, self.spec = pin, model, frame, spec
        self.data = model.createData()
        self.frame_id = frame_id(model, frame)
        # the model's 1-DOF joints (revolute, prismatic: nq = 1; continuous: nq = 2 as cos, sin)
        self.joints: list[tuple[str, int, int]] = []          # (name, idx_q, nq)
        for j in range(1, model.njoints):
            nq = model.joints[j].nq
            if nq not in (1, 2) or model.joints[j].nv != 1:
                raise ValueError(f"robot model {spec!r}: joint {model.names[j]!r} has nq {nq}, nv "
                                 f"{model.joints[j].nv} (the view maps 1-DOF joints only)")
            self.joints.append((model.names[j], model.joints[j].idx_q, nq))
        self._q = pin.neutral(model)
        self._names: tuple[str, ...] | None = None
        self._index: list[int] | None = None

    @classmethod
    def load(cls, spec: str, frame: str) -> TcpKinematics:
        """Load ``spec`` (``package:…``: this installation's config; a path) with
        :func:`gatewayd.estimators.model.load_model`; FileNotFoundError / ValueError / ImportError
        with the reason."""
        from .estimators.model import load_model
        return cls(load_model(spec), frame, spec)

    def index(self, names: list[str] | tuple[str, ...] | None) -> list[int]:
        """For each model joint, its position in a joints sample with ``names``; ValueError
        naming the model joints that are not among them."""
        key = tuple(names or ())
        if key != self._names:
            missing = [n for n, _, _ in self.joints if n not in key]
            if missing:
                self._names, self._index = key, None
                raise ValueError(f"model joints {missing} are not among the joints {list(key)}")
            self._names, self._index = key, [key.index(n) for n, _, _ in self.joints]
        if self._index is None:
            raise ValueError(f"the model's joints are not among the joints {list(key)}")
        return self._index

    def pose(self, q: list[float], names: list[str] | tuple[str, ...] | None,
             use: list[bool] | None = None) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """(translation (m), quaternion (x, y, z, w)) of base ← TCP at the joint positions ``q``
        of a joints sample whose joints are ``names``: ``pin.framesForwardKinematics`` and
        ``data.oMf[frame]``. None if a joint the model needs is not valid (``use``) or not finite."""
        qm = self._q
        for (_, iq, nq), i in zip(self.joints, self.index(names)):
            v = q[i] if i < len(q) else None
            if v is None or not math.isfinite(v) or (use is not None and not use[i]):
                return None
            if nq == 1:
                qm[iq] = v
            else:
                qm[iq], qm[iq + 1] = math.cos(v), math.sin(v)
        self.pin.framesForwardKinematics(self.model, self.data, qm)
        m = self.data.oMf[self.frame_id]
        quat = self.pin.Quaternion(m.rotation).normalized()
        return tuple(float(c) for c in m.translation), (quat.x, quat.y, quat.z, quat.w)


class _Subscriptions:
    """foxglove ServerListener: counts the clients' subscriptions (for the status line)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.subs: set[tuple[int, int]] = set()

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self.subs.add((client.id, channel.id))

    def on_unsubscribe(self, client, channel) -> None:
        with self._lock:
            self.subs.discard((client.id, channel.id))

    def counts(self) -> tuple[int, int]:
        with self._lock:
            return len({c for c, _ in self.subs}), len(self.subs)


def prefix_depth(prefix: str) -> int:
    """Number of key segments of a robot prefix pattern (``gatewayd/*`` → 2); a prefix must
    name whole segments (``*`` allowed, ``**`` not: the stream below it would be ambiguous)."""
    segs = prefix.strip("/").split("/")
    if not prefix.strip("/") or any(s in ("", "**") for s in segs):
        raise ValueError(f"--prefix {prefix!r}: give whole key segments, e.g. gatewayd/arm7 or gatewayd/*")
    return len(segs)


class View:
    """The bridge from one daemon's Zenoh streams to Foxglove channels in ``context``."""

    def __init__(self, session: Any, context: Any, *, prefix: str = "gatewayd/*", rate_hz: float = 50.0,
                 arrow_scale: float = 0.01, layout_out: str | None = None, err: TextIO = sys.stderr):
        import zenoh
        from foxglove.channels import FrameTransformsChannel, LogChannel, SceneUpdateChannel
        self.session, self.ctx = session, context
        self.pattern = prefix.strip("/")
        self.depth = prefix_depth(self.pattern)
        self.rate_hz = rate_hz
        self.arrow_scale = arrow_scale
        self.layout_out = layout_out
        self.err = err
        self.robot_prefix: str | None = None
        self.meta: dict[str, Any] | None = None
        self.keys: dict[str, _Key] = {}
        self.others: dict[str, int] = {}            # other daemons' prefixes seen → samples
        self.received = 0                           # samples taken from Zenoh
        self.sent = 0                               # messages logged to a subscribed channel
        self.undecodable = 0
        self._health_state: str | None = None
        self._meta_until = math.inf
        self._est_order: list[str] = []
        self.kinematics: dict[str, TcpKinematics] = {}   # TCP frame → its FK (from meta's models)
        self._model_specs: dict[str, str] | None = None    # frame → spec they were loaded from
        self._noted: set[str] = set()                      # the stderr notes already printed
        self._joints: Any = None                           # the newest decoded joints sample
        self.poses: dict[str, tuple[float | None, tuple, tuple]] = {}  # frame → (t, p, quat) last FK
        self._stop = threading.Event()
        self.scene = SceneUpdateChannel("/scene", context=context)
        self.tf = FrameTransformsChannel("/tf", context=context)
        self.log = LogChannel("/log", context=context)
        self._sub = session.declare_subscriber(f"{self.pattern}/**", zenoh.handlers.RingChannel(1 << 15))
        self._threads = [threading.Thread(target=self._pump_loop, name="view-pump", daemon=True),
                         threading.Thread(target=self._meta_loop, name="view-meta", daemon=True)]

    # ---- lifecycle -----------------------------------------------------------------------------

    def start(self) -> None:
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(3.0)
        try:
            self._sub.undeclare()
        except Exception:
            pass

    @property
    def robot(self) -> str | None:
        return None if self.robot_prefix is None else self.robot_prefix.rsplit("/", 1)[-1]

    @property
    def channels(self) -> int:
        return len(self.keys) + 3

    # ---- pump ----------------------------------------------------------------------------------

    def _pump_loop(self) -> None:
        period = 1.0 / self.rate_hz if self.rate_hz > 0 else 0.005
        nxt = time.monotonic()
        while not self._stop.is_set():
            try:
                self.pump()
            except Exception as e:                     # a bug in a conversion must not end the view
                print(f"gatewayd view: {type(e).__name__}: {e}", file=self.err, flush=True)
            nxt += period
            delay = nxt - time.monotonic()
            if delay < 0:
                nxt = time.monotonic()
                delay = 0.0
            self._stop.wait(delay)

    def pump(self) -> int:
        """Take what arrived since the last call; log the newest sample of each key (every
        sample with ``rate`` 0), and the TCP poses of the newest joints. Returns how many
        samples were taken."""
        n, scene, deleted, transforms = self.collect()
        t_max = max((e["t"] for e in scene + transforms if e.get("t") is not None),
                    default=max((t for _, t in deleted if t is not None), default=None))
        if (scene or deleted) and self.scene.has_sinks():
            self.scene.log(fm.scene_update(scene, deleted), log_time=fm.stamp_ns(t_max))
            self.sent += 1
        if transforms and self.tf.has_sinks():
            self.tf.log(fm.frame_transforms(transforms), log_time=fm.stamp_ns(t_max))
            self.sent += 1
        return n

    def collect(self) -> tuple[int, list[dict], list[tuple[str, float | None]], list[dict]]:
        """Take what arrived since the last call and convert it: (samples taken, scene entities,
        scene deletions, transforms), the JSON messages logged on their channels on the way."""
        taken: list[Any] = []
        newest: dict[str, Any] = {}
        n = 0
        while (s := self._sub.try_recv()) is not None:
            n += 1
            key = str(s.key_expr)
            if self.rate_hz > 0:
                newest[key] = s
            else:
                taken.append((key, s))
        self.received += n
        batch = list(newest.items()) if self.rate_hz > 0 else taken
        scene: list[dict] = []
        deleted: list[tuple[str, float | None]] = []
        transforms: list[dict] = []
        self._joints = None
        fk = self.kinematics
        if fk:                      # the poses first: the arrows of this batch are drawn at them
            for key, s in batch:
                if self.robot_prefix is None:
                    self._lock_robot(key)
                if key == f"{self.robot_prefix}/joints":
                    self._joint_sample(s)
            transforms.extend(self._tcp_transforms(fk))
        for key, s in batch:
            self._one(key, s, scene, deleted, transforms)
        return n, scene, deleted, transforms

    def _joint_sample(self, s: Any) -> None:
        """Keep the newest decodable ``joints`` sample of the batch for forward kinematics."""
        if not (self.scene.has_sinks() or self.tf.has_sinks()):
            return
        try:
            body = codec.decode(str(s.encoding), s.payload.to_bytes())
        except codec.DecodeError:
            return                  # counted and reported where the joints channel decodes it
        if isinstance(body, dict) and body.get("q") is not None:
            self._joints = body

    def _tcp_transforms(self, fk: dict[str, TcpKinematics]) -> list[dict]:
        """base → TCP and base → TCP position frame of every modelled frame, from the newest
        joints sample (names from the sample or meta; invalid joints give no pose)."""
        j = self._joints
        if j is None:
            return []
        q = list(j["q"])
        names = j.get("names") or self._names("joints")
        ok = bool(j.get("valid", True))
        mask = j.get("valid_mask")
        use = [ok or (mask is not None and bool(mask >> i & 1)) for i in range(len(q))]
        out: list[dict] = []
        for frame, kin in fk.items():
            try:
                pose = kin.pose(q, names, use)
            except ValueError as e:
                self._note(f"fk:{frame}:{names}", f"no TCP pose for frame {frame!r}: {e}")
                continue
            if pose is None:
                continue
            self.poses[frame] = (j.get("t"), *pose)
            out.extend(fm.pose_transforms(frame, j.get("t"), *pose))
        return out

    def _note(self, what: str, text: str) -> None:
        """One stderr line per ``what``, ever."""
        if what not in self._noted:
            self._noted.add(what)
            print(f"gatewayd view: {text}", file=self.err, flush=True)

    def arrow_frame(self, frame: str) -> str:
        """The frame a wrench acting at ``frame``'s origin is drawn in: ``frame`` +
        ``_base`` (TCP origin, base axes) once its pose is known, else ``frame`` itself."""
        return fm.position_frame(frame) if frame in self.kinematics and frame in self.poses else frame

    def set_meta(self, meta: dict) -> None:
        """Take a meta reply: keep it, and (re)load the robot models its estimators name
        (``model: {urdf, frame}``) when they changed. A model that cannot be loaded here is one
        note on stderr; its frame then has no pose (the arrows stay at its origin)."""
        specs: dict[str, str] = {}
        for e in meta.get("estimators") or []:
            m = e.get("model") if isinstance(e, dict) else None
            if not isinstance(m, dict) or not isinstance(m.get("urdf"), str):
                continue
            frame = m.get("frame") or e.get("frame") or fm.DEFAULT_FRAME
            if frame == fm.BASE_FRAME:
                continue
            if frame in specs and specs[frame] != m["urdf"]:
                self._note(f"conflict:{frame}", f"estimator {e.get('name')!r}: model {m['urdf']!r} for "
                                                f"frame {frame!r}, already {specs[frame]!r}: using the first")
                continue
            specs.setdefault(frame, m["urdf"])
        if specs != self._model_specs:
            kin: dict[str, TcpKinematics] = {}
            for frame, spec in specs.items():
                try:
                    kin[frame] = TcpKinematics.load(spec, frame)
                except (OSError, ValueError, ImportError, RuntimeError) as e:
                    self._note(f"model:{spec}:{frame}", f"{e} — no TCP pose here: the {frame!r} arrows "
                                                        f"stay at the origin of frame {frame!r}")
            self._model_specs = specs
            self.poses = {f: p for f, p in self.poses.items() if f in kin}
            self.kinematics = kin
        self.meta = meta

    def _lock_robot(self, key: str) -> str | None:
        """The stream of ``key`` below the viewed daemon's prefix; None for another daemon's."""
        segs = key.split("/")
        if len(segs) <= self.depth:
            return None
        prefix = "/".join(segs[:self.depth])
        if self.robot_prefix is None:
            self.robot_prefix = prefix
            self._meta_until = time.monotonic() + META_WAIT_S
        if prefix != self.robot_prefix:
            if prefix not in self.others:
                print(f"gatewayd view: also seeing {prefix}: not shown (this view shows "
                      f"{self.robot_prefix}; start another with --prefix {prefix} --port …)",
                      file=self.err, flush=True)
            self.others[prefix] = self.others.get(prefix, 0) + 1
            return None
        return "/".join(segs[self.depth:])

    def _key(self, key: str, stream: str, encoding: str) -> _Key:
        k = self.keys.get(key)
        if k is None:
            import foxglove
            kind = fm.stream_kind(stream, encoding)
            schema = fm.SCHEMAS.get(kind)
            ch = foxglove.Channel("/" + stream, schema=schema, context=self.ctx) if schema else \
                foxglove.Channel("/" + stream, message_encoding="json", context=self.ctx)
            k = self.keys[key] = _Key(key, stream, kind, ch)
            if kind == "wrench" and stream.startswith("wrench/") and k.name not in self._est_order:
                self._est_order.append(k.name)
        return k

    def _est(self, name: str | None) -> dict[str, Any]:
        """The meta entry of estimator ``name`` (None: the first estimator); {} when unknown."""
        meta = self.meta or {}
        for e in meta.get("estimators") or []:
            if isinstance(e, dict) and (name is None or e.get("name") == name):
                return e
        return {}

    def _names(self, stream: str) -> list[str] | None:
        signals = (self.meta or {}).get("signals") or {}
        g = signals.get(stream.rsplit("/", 1)[-1])
        return g.get("names") if isinstance(g, dict) else None

    def _color(self, k: _Key) -> tuple[float, float, float, float]:
        if k.stream.startswith("sim/"):
            return fm.color_of(0, truth=True)
        names = [e.get("name") for e in (self.meta or {}).get("estimators") or [] if isinstance(e, dict)]
        order = names if k.name in names else self._est_order
        return fm.color_of(order.index(k.name) if k.name in order else 0)

    def _one(self, key: str, s: Any, scene: list, deleted: list, transforms: list) -> None:
        stream = self._lock_robot(key)
        if stream is None:
            return
        enc = str(s.encoding)
        k = self._key(key, stream, enc)
        k.n += 1
        if self.meta is None and time.monotonic() < self._meta_until:
            return                      # frames and names come from meta: a moment's patience
        want_json = k.channel.has_sinks()
        want_scene = k.kind in ("wrench", "shape") and (self.scene.has_sinks() or self.tf.has_sinks())
        if k.kind == "health":
            want_json = True                           # the health log needs every state change
        if not (want_json or want_scene):
            return
        try:
            body = codec.decode(enc, s.payload.to_bytes())
        except codec.DecodeError as e:
            self.undecodable += 1
            if self.undecodable == 1 or self.undecodable % 1000 == 0:
                print(f"gatewayd view: {self.undecodable} undecodable sample(s), last on {key}: {e}",
                      file=self.err, flush=True)
            return
        t = body.get("t") if isinstance(body, dict) else None
        log_time = fm.stamp_ns(t)
        if k.kind == "wrench":
            # an estimator's frame and convention are in meta; the simulator's truth is "in the
            # same frame, convention and schema as the estimators'" (gatewayd/simtruth.py)
            is_est = stream.startswith("wrench/")
            est = self._est(k.name) if is_est else self._est(None)
            label = k.name if is_est else ("truth" if stream == "sim/truth/wrench" else stream)
            frame = body.get("frame") or est.get("frame") or fm.DEFAULT_FRAME
            msg = fm.wrench_message(body, estimator=label, frame=frame, convention=est.get("convention"))
            if want_scene:
                arrow = fm.wrench_arrow(body, entity_id=stream, label=label, frame=self.arrow_frame(frame),
                                        scale=self.arrow_scale, color=self._color(k))
                if arrow is None:
                    deleted.append((stream, t))
                else:
                    scene.append(arrow)
        elif k.kind == "shape":
            msg = fm.shape_message(body)
            if want_scene:
                line = fm.shape_line(body, entity_id=stream)
                if line is None:
                    deleted.append((stream, t))
                else:
                    scene.append(line)
                    for child in self._tip_frames():
                        transforms.append(fm.tip_transform(body, child))
        elif k.kind == "health":
            msg = fm.health_message(body)
            self._health_changed(body)
        elif k.kind in ("contact",):
            msg = fm.contact_message(body, estimator=k.name)
        elif k.kind in ("joints", "pressures"):
            msg = _CONVERT[k.kind](body, names=self._names(stream))
        else:
            msg = fm.raw_message(body)
        if want_json and k.channel.has_sinks():
            k.channel.log(codec.encode_json(msg), log_time=log_time)
            self.sent += 1

    def _tip_frames(self) -> list[str]:
        """Frames placed at the FBG shape's tip: those of the FBG estimators (meta type
        ``fbg_*``), else the FBG estimators' default ``tip``."""
        frames = {e.get("frame") for e in (self.meta or {}).get("estimators") or []
                  if isinstance(e, dict) and str(e.get("type", "")).startswith("fbg") and e.get("frame")}
        return sorted(frames - {fm.BASE_FRAME}) or ["tip"]

    def _health_changed(self, h: dict) -> None:
        entry = fm.health_log(h, self._health_state)
        self._health_state = h.get("state")
        if entry is None:
            return
        from foxglove.messages import Log, LogLevel, Timestamp
        ns = fm.stamp_ns(h.get("t")) or time.time_ns()
        level = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}[entry["level"]]
        self.log.log(Log(timestamp=Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000), level=level,
                         message=entry["message"], name=self.robot_prefix or "gatewayd"), log_time=ns)
        self.sent += 1

    # ---- meta ----------------------------------------------------------------------------------

    def _meta_loop(self) -> None:
        asked = -math.inf
        while not self._stop.wait(0.1):
            prefix = self.robot_prefix
            if prefix is None:
                continue
            again = 2.0 if self.meta is None else 30.0      # keep up with reloads
            if time.monotonic() - asked < again:
                continue
            asked = time.monotonic()
            meta = query_meta(self.session, prefix)
            if meta is not None:
                first = self.meta is None
                self.set_meta(meta)
                if first and self.layout_out:
                    self._write_layout(meta)

    def _write_layout(self, meta: dict) -> None:
        ests = [e["name"] for e in meta.get("estimators") or [] if isinstance(e, dict) and "name" in e]
        joints = len(((meta.get("signals") or {}).get("joints") or {}).get("names") or [])
        streams = [k[len(self.robot_prefix) + 1:] for k in meta.get("streams") or {}]
        try:
            Path(self.layout_out).write_text(json.dumps(build_layout(ests, joints, streams=streams),
                                                        indent=2) + "\n")
            print(f"gatewayd view: wrote the layout for {self.robot_prefix} to {self.layout_out}",
                  file=self.err, flush=True)
        except OSError as e:
            print(f"gatewayd view: cannot write {self.layout_out}: {e}", file=self.err, flush=True)


def query_meta(session: Any, prefix: str, timeout: float = 1.0) -> dict | None:
    """The ``<prefix>/meta`` reply, decoded; None if no daemon answered."""
    try:
        for reply in session.get(f"{prefix}/meta", timeout=timeout):
            if reply.ok is not None:
                body = codec.decode(reply.ok.encoding, reply.ok.payload.to_bytes())
                if isinstance(body, dict):
                    return body
    except Exception:
        return None
    return None


# ---- the Foxglove layout ---------------------------------------------------------------------

#: the estimators and joint count of the shipped setups (arm7, soft_arm, fbg_tendon): what the
#: shipped layout (config/foxglove/gatewayd-layout.json) plots
SHIPPED_ESTIMATORS = ("kf", "gmo", "gmo_weighted", "quasi_static", "fbg_rigid", "fbg_cosserat")
SHIPPED_JOINTS = 7

_COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf"]


def _series(value: str, label: str, i: int) -> dict[str, Any]:
    return {"value": value, "enabled": True, "timestampMethod": "receiveTime", "label": label,
            "color": _COLORS[i % len(_COLORS)]}


def _plot(title: str, series: list[dict], y_label: str, ymin: float | None = None,
          ymax: float | None = None) -> dict[str, Any]:
    cfg: dict[str, Any] = {"foxglovePanelTitle": title, "paths": series, "showLegend": True,
                           "legendDisplay": "floating", "showPlotValuesInLegend": True,
                           "showXAxisLabels": True, "showYAxisLabels": True, "isSynced": True,
                           "xAxisVal": "timestamp", "followingViewWidth": 20, "yAxisLabel": y_label}
    if ymin is not None:
        cfg["minYValue"] = ymin
    if ymax is not None:
        cfg["maxYValue"] = ymax
    return cfg


def build_layout(estimators: list[str] | tuple[str, ...] = SHIPPED_ESTIMATORS,
                 n_joints: int = SHIPPED_JOINTS, *, streams: list[str] | None = None) -> dict[str, Any]:
    """A Foxglove layout (the app's "Import layout from file" format) for the view's topics: a 3-D
    panel (``/scene``, ``/tf``), plots of |F| and P_C per estimator, of the joint positions, and
    the health stream (raw messages) with its log."""
    three_d = {
        "foxglovePanelTitle": "wrenches and shape",
        "cameraState": {"distance": 1.0, "perspective": True, "phi": 60.0, "thetaOffset": 45.0,
                        "target": [0, 0, 0], "targetOffset": [0, 0, 0], "targetOrientation": [0, 0, 0, 1],
                        "fovy": 45.0, "near": 0.001, "far": 1000.0},
        "followMode": "follow-pose",
        "scene": {"transforms": {"showLabel": True, "axisScale": 0.5}},
        "transforms": {},
        "topics": {"/scene": {"visible": True}, "/tf": {"visible": True}},
        "layers": {"grid": {"visible": True, "layerId": "foxglove.Grid", "frameLocked": True, "size": 1,
                            "divisions": 20, "lineWidth": 1, "color": "#248eff", "position": [0, 0, 0],
                            "rotation": [0, 0, 0], "order": 1}},
        "publish": {"type": "point", "poseTopic": "/move_base_simple/goal", "pointTopic": "/clicked_point",
                    "poseEstimateTopic": "/initialpose", "poseEstimateXDeviation": 0.5,
                    "poseEstimateYDeviation": 0.5, "poseEstimateThetaDeviation": 0.26179939},
        "imageMode": {},
    }
    force = _plot("|F| (N)", [_series(f"/wrench/{e}.force_norm", f"{e} |F|", i)
                              for i, e in enumerate(estimators)], "N", ymin=0)
    if streams is None or "sim/truth/wrench" in streams:
        force["paths"].append(_series("/sim/truth/wrench.force_norm", "truth |F|", len(estimators)) |
                              {"lineStyle": "dashed"})
    p_c = _plot("P_C (contact probability)", [_series(f"/wrench/{e}.p_contact", f"{e} P_C", i)
                                              for i, e in enumerate(estimators)], "P_C", 0, 1)
    joints = _plot("joint positions (rad)", [_series(f"/joints.position[{i}]", f"q[{i}]", i)
                                             for i in range(n_joints)], "rad")
    health = {"foxglovePanelTitle": "health", "topicPath": "/health", "diffEnabled": False,
              "diffMethod": "custom", "diffTopicPath": "", "showFullMessageForDiff": False,
              "expansion": "none", "fontSize": 12}
    log = {"foxglovePanelTitle": "health log", "searchTerms": [], "minLogLevel": 1, "topicToRender": "/log"}
    ids = {"3D!gatewayd": three_d, "Plot!force": force, "Plot!pcontact": p_c, "Plot!joints": joints,
           "RawMessages!health": health, "RosOut!healthlog": log}
    layout = {
        "direction": "row", "splitPercentage": 45, "first": "3D!gatewayd",
        "second": {"direction": "column", "splitPercentage": 25, "first": "Plot!force",
                   "second": {"direction": "column", "splitPercentage": 33, "first": "Plot!pcontact",
                              "second": {"direction": "column", "splitPercentage": 50, "first": "Plot!joints",
                                         "second": {"direction": "row", "splitPercentage": 60,
                                                    "first": "RawMessages!health",
                                                    "second": "RosOut!healthlog"}}}},
    }
    return {"configById": ids, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": layout}


def shipped_layout_path() -> Path:
    """The layout shipped as package data (``gatewayd.setups``: config/foxglove/)."""
    from importlib.resources import files
    return Path(str(files("gatewayd.setups") / "foxglove" / "gatewayd-layout.json"))


# ---- the command -----------------------------------------------------------------------------

def start_server(host: str, port: int, name: str):
    """(context, server, subscriptions) of a foxglove-sdk WebSocket server on ``host:port``;
    ValueError with a one-line reason when it cannot listen there."""
    import foxglove
    ctx = foxglove.Context()
    subs = _Subscriptions()
    try:
        server = foxglove.start_server(name=name, host=host, port=port, context=ctx, server_listener=subs)
    except (RuntimeError, OSError, OverflowError, ValueError, TypeError) as e:
        reason = str(e).removeprefix("FoxgloveError: ")
        raise ValueError(f"cannot serve on {host}:{port}: {reason}") from None
    return ctx, server, subs


def status_line(view: View, subs: _Subscriptions, url: str, rates: tuple[float, float]) -> str:
    clients, n_subs = subs.counts()
    who = view.robot_prefix or f"waiting for {view.pattern}/**"
    extra = f", {view.undecodable} undecodable" if view.undecodable else ""
    return (f"gatewayd view {who}: {rates[0]:.0f} samples/s on {len(view.keys)} key(s) → "
            f"{view.channels} channel(s), {rates[1]:.0f} msg/s to {clients} client(s) "
            f"({n_subs} subscription(s)){extra} at {url}")


def run(args: Any, open_session: Any, stop: Any, out: TextIO = sys.stdout) -> int:
    """``gatewayd view`` once its options are parsed: bind the WebSocket server (a port that is
    taken is one line and exit 2, before any Zenoh session), then ``open_session()``, bridge,
    and print the status line until ``stop``."""
    import os

    from .zenohio import close_session
    prefix = args.prefix or (f"gatewayd/{args.robot}" if args.robot else "gatewayd/*")
    try:
        prefix_depth(prefix)
        if args.rate < 0 or not math.isfinite(args.rate):
            raise ValueError(f"--rate {args.rate:g}: give a rate ≥ 0 Hz (0: every sample)")
        if not args.arrow_scale > 0 or not math.isfinite(args.arrow_scale):
            raise ValueError(f"--arrow-scale {args.arrow_scale:g}: give a length per newton > 0 (m/N)")
        ctx, server, subs = start_server(args.host, args.port, f"gatewayd view ({prefix})")
    except ValueError as e:
        print(f"gatewayd view: {e}", file=sys.stderr, flush=True)
        return 2
    url = f"ws://{args.host}:{server.port}"
    session = None
    view = None
    tty = out.isatty()
    try:
        session = open_session()
        view = View(session, ctx, prefix=prefix, rate_hz=args.rate, arrow_scale=args.arrow_scale,
                    layout_out=args.layout_out)
        view.start()
        print(f"gatewayd view: serving {prefix}/** on {url} — in the Foxglove app: Open connection → "
              f"Foxglove WebSocket → {url}; layout: {shipped_layout_path()} (Ctrl-C to stop)",
              file=out, flush=True)
        last = (time.monotonic(), 0, 0)
        while not stop.wait(1.0):
            now = time.monotonic()
            dt = max(now - last[0], 1e-9)
            rates = ((view.received - last[1]) / dt, (view.sent - last[2]) / dt)
            last = (now, view.received, view.sent)
            line = status_line(view, subs, url, rates)
            if tty:
                cols = os.get_terminal_size(out.fileno()).columns
                print("\r\x1b[2K" + line[:cols - 1], end="", file=out, flush=True)
            else:
                print(line, file=out, flush=True)
    finally:
        if tty:
            print(file=out)
        if view is not None:
            view.stop()
        server.stop()
        if session is not None:
            close_session(session)
    print(f"gatewayd view: stopped ({view.received if view else 0} samples in, "
          f"{view.sent if view else 0} messages out)", file=out, flush=True)
    return 0
