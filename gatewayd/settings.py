"""The configuration schema and its loader.

A config is validated as a whole before anything starts: the top-level schema here, then each
source's and estimator's parameters by the plugin's own ``params_model``, then cross-references
(buses, cycle inputs). Every problem is collected and reported as ``FILE:LINE: message``
(gatewayd.yamlconf); unknown keys and duplicate keys are refused. docs/config.md documents
every key.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from . import plugins
from .yamlconf import (ConfigError, LineMap, format_problem, load_yaml,
                       problems_from_validation_error)


#: streams whose encoding `publish.encodings` may set (health and meta are always JSON)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class BusConfig(_Strict):
    interface: str = Field(description="python-can interface: socketcan, udp_multicast, virtual, pcan, kvaser, …")
    channel: str | int | None = Field(None, description="can0 / vcan0 / multicast group / virtual channel name")
    bitrate: int | None = Field(None, gt=0, description="bit/s, for interfaces that configure it")
    loopback_only: bool = Field(True, description="udp_multicast: keep traffic on 127.0.0.1")
    receive_buffer: int | None = Field(1 << 20, gt=0, description="SocketCAN SO_RCVBUF bytes")
    options: dict[str, Any] = Field(default_factory=dict, description="extra python-can keyword arguments")


class ZenohSettings(_Strict):
    mode: Literal["peer", "client", "router"] = "peer"
    listen: list[str] | None = Field(None, description="default tcp/127.0.0.1:7450, or the "
                                                       "config_file's endpoints")
    connect: list[str] | None = Field(None, description="default tcp/127.0.0.1:7447 (a local router, "
                                                        "best effort), or the config_file's; [] for none")
    multicast_scouting: bool = False
    config_file: str | None = Field(None, description="Zenoh JSON5 file (TLS, auth, access control); "
                                                      "the keys above override it")


class Ros2Mirror(_Strict):
    """``publish.ros2``: the rmw_zenoh mirror (gatewayd/publisher.py, gatewayd/ros2graph.py).
    Names follow the ROS 2 rules (rmw's validators, gatewayd.ros2graph), checked here and, for
    the topics built from the robot and estimator names, in :func:`_cross_check`."""
    enabled: bool = False
    domain_id: int = Field(0, ge=0, le=232)
    namespace: str | None = Field(None, description="ROS namespace of gatewayd's node "
                                                    "(default /<robot>)")
    node_name: str = Field("gatewayd", description="ROS node name")
    enclave: str = Field("/", description="SROS 2 enclave of the node (as rcl's default)")
    topic_prefix: str | None = Field(None, description="topics are <topic_prefix>/wrench/<name> "
                                                       "and <topic_prefix>/joint_states "
                                                       "(default: the namespace)")
    joints: bool = Field(True, description="mirror the joints stream as sensor_msgs/msg/JointState")
    depth: int = Field(10, ge=1, le=10000, description="KEEP_LAST depth announced in the "
                                                      "publisher tokens (QoS reliable, volatile)")
    humble: bool = Field(False, description="key uses TypeHashNotSupported (rmw_zenoh on Humble)")

    @model_validator(mode="after")
    def _ros_names(self) -> "Ros2Mirror":
        from .ros2graph import namespace_problem, node_name_problem
        from .yamlconf import LocatedError
        if self.namespace is not None and (p := namespace_problem(self.namespace)):
            raise LocatedError(("namespace",), f"namespace {self.namespace!r} is not a valid "
                                               f"ROS 2 namespace: it {p}")
        if p := node_name_problem(self.node_name):
            raise LocatedError(("node_name",), f"node_name {self.node_name!r} is not a valid "
                                               f"ROS 2 node name: it {p}")
        if p := namespace_problem(self.enclave):
            raise LocatedError(("enclave",), f"enclave {self.enclave!r} is not a valid ROS 2 "
                                             f"enclave name: it {p}")
        if self.topic_prefix is not None:
            fq = "/" + self.topic_prefix.strip("/")
            if p := namespace_problem(fq):
                raise LocatedError(("topic_prefix",), f"topic_prefix {self.topic_prefix!r} is "
                                                      f"not a valid ROS 2 name prefix: {fq!r} {p}")
        return self

    def node_namespace(self, robot: str) -> str:
        return self.namespace if self.namespace is not None else f"/{robot}"

    def topic(self, robot: str, relative: str) -> str:
        """The fully qualified ROS topic ``<topic_prefix or namespace>/<relative>``."""
        base = self.topic_prefix if self.topic_prefix is not None else self.node_namespace(robot)
        base = base.strip("/")
        return f"/{base}/{relative}" if base else f"/{relative}"


class PublishSettings(_Strict):
    prefix: str | None = Field(None, description="default gatewayd/<robot>")
    encoding: Literal["binary", "json"] = "binary"
    encodings: dict[str, Literal["binary", "json"]] = Field(
        default_factory=dict, description="per-stream override, e.g. {joints: json}")
    health_rate_hz: float = Field(5.0, ge=1.0, le=10.0)

    # batched by default: measured on the arm7 HIL pair, express (one TCP write and one wake-up of
    # Zenoh's tx thread per put) cost the daemon ≈ 90 µs more CPU per cycle and gave no lower p50
    express: bool = Field(False, description="Zenoh express (no batching) for cycle-rate streams")
    ros2: Ros2Mirror = Field(default_factory=Ros2Mirror)


class CycleSettings(_Strict):
    rate_hz: float = Field(1000.0, gt=0, le=10000)
    deadline_ms: float | None = Field(None, gt=0, description="fire an incomplete cycle this long "
                                                              "after it opened (default 0.9 period)")
    idle_rate_hz: float = Field(10.0, gt=0, description="rate of invalid samples when inputs are silent")
    sync_bus: str | None = Field(None, description="bus whose SYNC frames open cycles")
    sync_producer: bool = Field(False, description="gatewayd sends SYNC itself at rate_hz")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def deadline_s(self) -> float:
        return (self.deadline_ms * 1e-3) if self.deadline_ms else 0.9 * self.period_s


class RuntimeSettings(_Strict):
    gc_freeze: bool = True
    gil_switch_interval_ms: float = Field(0.5, gt=0, le=10, description="Python's GIL switch interval "
                                          "(default 5 ms): a waiting receive or cycle thread gets the "
                                          "GIL after at most this long")
    realtime_priority: int | None = Field(None, ge=1, le=99, description="SCHED_FIFO for the receive/cycle threads")
    cpu_affinity: list[int] | None = None
    lock_memory: bool = False


class SimSettings(_Strict):
    plant: str = Field(description="plant of `gatewayd sim` / `demo`, e.g. arm7")
    sync: Literal["produce", "follow"] = Field("produce", description="emulator sends SYNC or follows one")
    heartbeat_ms: float = Field(100.0, gt=0)
    rate_hz: float | None = Field(None, gt=0, description="plant step rate when no emulator steps "
                                                          "it (default: cycle.rate_hz)")
    seed: int = 0
    scenario: str = "default"
    params: dict[str, Any] = Field(default_factory=dict, description="plant-specific parameters")

    @model_validator(mode="after")
    def _known_plant(self) -> "SimSettings":
        from .sim import PLANTS, SCENARIOS
        from .yamlconf import LocatedError
        if self.plant not in PLANTS:
            raise LocatedError(("plant",), f"unknown plant {self.plant!r} (have: {', '.join(sorted(PLANTS))})")
        known = SCENARIOS.get(self.plant)
        if known is not None and self.scenario not in known:
            raise LocatedError(("scenario",), f"plant {self.plant} has no scenario {self.scenario!r} "
                                              f"(have: {', '.join(known)})")
        return self


class SourceSettings(BaseModel):
    """A source: ``name``, ``driver`` (an entry point) and the driver's own keys."""

    model_config = ConfigDict(extra="allow")
    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    driver: str
    params: Any = Field(None, exclude=True)


class EstimatorSettings(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$", description="key suffix: wrench/<name>")
    type: str = Field(description="estimator entry point, e.g. kalman")
    params: Any = Field(None, exclude=True)


class Settings(_Strict):
    robot: str = Field(pattern=r"^[A-Za-z0-9_\-]+$")
    description: str = ""
    buses: dict[str, BusConfig] = Field(default_factory=dict)
    cycle: CycleSettings = Field(default_factory=CycleSettings)
    sources: list[SourceSettings] = Field(min_length=1)
    estimators: list[EstimatorSettings] = Field(default_factory=list)
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    publish: PublishSettings = Field(default_factory=PublishSettings)
    runtime: RuntimeSettings = Field(default_factory=RuntimeSettings)
    sim: SimSettings | None = None

    # set by load_settings
    path: str = Field("", exclude=True)
    lines: Any = Field(None, exclude=True, repr=False)     # the file's LineMap

    def problem(self, loc: tuple, message: str) -> str:
        """``FILE:LINE: message`` for a location in this config (line 1 when unknown)."""
        line = self.lines.line_for(loc) if self.lines is not None else 1
        return format_problem(self.path or "<config>", line, message)

    @model_validator(mode="after")
    def _names_unique(self) -> "Settings":
        from .yamlconf import LocatedError
        seen: set[str] = set()
        for i, s in enumerate(self.sources):
            if s.name in seen:
                raise LocatedError(("sources", i, "name"), f"source name {s.name!r} used twice")
            seen.add(s.name)
        seen = set()
        for i, e in enumerate(self.estimators):
            if e.name in seen:
                raise LocatedError(("estimators", i, "name"), f"estimator name {e.name!r} used twice")
            seen.add(e.name)
        return self

    @property
    def prefix(self) -> str:
        return self.publish.prefix or f"gatewayd/{self.robot}"

    @property
    def config_dir(self) -> str:
        return str(Path(self.path).resolve().parent) if self.path else os.getcwd()

    def encoding_of(self, stream: str) -> str:
        return self.publish.encodings.get(stream, self.publish.encoding)


_SOURCE_KEYS = {"name", "driver"}
_ESTIMATOR_KEYS = {"name", "type"}


def load_settings(path: str | os.PathLike) -> Settings:
    """Load and validate a config file; raise ConfigError listing every problem."""
    path = str(path)
    data, lines = load_yaml(path)
    return validate_settings(data, lines, path)


def validate_settings(data: Any, lines: LineMap, path: str) -> Settings:
    if data is None:
        raise ConfigError([format_problem(path, 1, "file is empty")])
    if not isinstance(data, dict):
        raise ConfigError([format_problem(path, 1, "top level must be a mapping")])
    problems: list[str] = []
    settings: Settings | None = None
    try:
        settings = Settings.model_validate(data)
    except ValidationError as e:
        problems += problems_from_validation_error(e, lines, path)
    # plugin parameters, validated by each plugin's own model (also when the top level failed)
    problems += _validate_plugins(data.get("sources"), "sources", "driver", _SOURCE_KEYS,
                                  plugins.DRIVER_GROUP, lines, path,
                                  settings.sources if settings else None)
    problems += _validate_plugins(data.get("estimators"), "estimators", "type", _ESTIMATOR_KEYS,
                                  plugins.ESTIMATOR_GROUP, lines, path,
                                  settings.estimators if settings else None)
    if settings is not None and not problems:
        problems += _cross_check(settings, lines, path)
    if problems:
        raise ConfigError(sorted(set(problems), key=_line_key))
    assert settings is not None
    settings.path = path
    settings.lines = lines
    return settings


_PROBLEM = re.compile(r"^(.*?):(\d+): ")


def _line_key(problem: str) -> tuple[int, str]:
    m = _PROBLEM.match(problem)
    return (int(m.group(2)) if m else 0), problem


def _validate_plugins(items: Any, key: str, kind_key: str, own_keys: set[str], group: str,
                      lines: LineMap, path: str, targets: list | None) -> list[str]:
    if not isinstance(items, list):
        return []
    problems = []
    for i, item in enumerate(items):
        if not isinstance(item, dict) or not isinstance(item.get(kind_key), str):
            continue
        try:
            cls = plugins.load(group, item[kind_key])
        except KeyError as e:
            problems.append(format_problem(path, lines.line_for((key, i, kind_key)), str(e.args[0])))
            continue
        model = getattr(cls, "params_model", None)
        raw = {k: v for k, v in item.items() if k not in own_keys}
        if model is None:
            if raw:
                problems.append(format_problem(path, lines.line_for((key, i)),
                                               f"{item[kind_key]} takes no parameters"))
            continue
        try:
            params = model.model_validate(raw, context={"config_dir": os.path.dirname(os.path.abspath(path))})
        except ValidationError as e:
            problems += problems_from_validation_error(e, lines, path, prefix=(key, i))
            continue
        if targets is not None and i < len(targets):
            targets[i].params = params
    return problems


def _cross_check(s: Settings, lines: LineMap, path: str) -> list[str]:
    problems = []
    for i, src in enumerate(s.sources):
        bus = getattr(src.params, "bus", None)
        if bus is not None and bus not in s.buses:
            problems.append(format_problem(path, lines.line_for(("sources", i, "bus")),
                                           f"sources[{i}].bus: no bus named {bus!r} in `buses` "
                                           f"(have: {', '.join(s.buses) or 'none'})"))
    if s.cycle.sync_bus is not None and s.cycle.sync_bus not in s.buses:
        problems.append(format_problem(path, lines.line_for(("cycle", "sync_bus")),
                                       f"cycle.sync_bus: no bus named {s.cycle.sync_bus!r}"))
    problems += _ros2_names(s, lines, path)
    if s.cycle.deadline_ms is not None and s.cycle.deadline_s >= 2 * s.cycle.period_s:
        problems.append(format_problem(path, lines.line_for(("cycle", "deadline_ms")),
                                       "cycle.deadline_ms must be shorter than two cycle periods"))
    return problems


def _ros2_names(s: Settings, lines: LineMap, path: str) -> list[str]:
    """With ``publish.ros2`` on, the node namespace and the mirrored topics built from the
    robot and estimator names must be valid ROS 2 names (a '-' is not)."""
    from .ros2graph import namespace_problem, topic_name_problem
    r = s.publish.ros2
    if not r.enabled:
        return []
    problems = []
    if r.namespace is None and (p := namespace_problem(r.node_namespace(s.robot))):
        problems.append(format_problem(path, lines.line_for(("robot",)),
                                       f"publish.ros2: the default namespace "
                                       f"{r.node_namespace(s.robot)!r} (from robot) is not a "
                                       f"valid ROS 2 namespace: it {p}; set "
                                       f"publish.ros2.namespace"))
        return problems
    topics = [(("estimators", i, "name"), r.topic(s.robot, f"wrench/{e.name}"))
              for i, e in enumerate(s.estimators)]
    if r.joints:
        topics.append((("publish", "ros2", "joints"), r.topic(s.robot, "joint_states")))
    for loc, topic in topics:
        if p := topic_name_problem(topic):
            problems.append(format_problem(path, lines.line_for(loc),
                                           f"publish.ros2: topic {topic!r} is not a valid ROS 2 "
                                           f"topic name: it {p}"))
    return problems


def apply_bus_overrides(settings: Settings, specs: list[str] | None) -> Settings:
    """Apply ``--bus NAME=INTERFACE[:CHANNEL]`` overrides (e.g. ``can0=socketcan:vcan0``)."""
    for spec in specs or []:
        name, sep, rest = spec.partition("=")
        if not sep or not rest:
            raise ConfigError([f"--bus {spec}: expected NAME=INTERFACE[:CHANNEL]"])
        if name not in settings.buses:
            raise ConfigError([f"--bus {spec}: no bus named {name!r} in {settings.path} "
                               f"(have: {', '.join(settings.buses)})"])
        interface, _, channel = rest.partition(":")
        settings.buses[name] = settings.buses[name].model_copy(
            update={"interface": interface, "channel": channel or None})
    return settings
