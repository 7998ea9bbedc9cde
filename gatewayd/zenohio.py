"""Zenoh session set-up and publishing (eclipse-zenoh 1.x).

Defaults (SPEC §4): peer mode, listen on ``DEFAULT_ENDPOINT`` (tcp/127.0.0.1:7450 — not 7447,
which a Zenoh router or ``rmw_zenohd`` owns on the same host), connect to ``LOCAL_ROUTER``
(tcp/127.0.0.1:7447) so that a local router, when one runs, reaches the daemon and the daemon
the rest of the system through it (non-fatal and retried in the background when none runs),
multicast scouting off. A Zenoh JSON5 file named in the config is the base (TLS,
user/password, access control); the config's keys and the command line's ``--listen/--connect``
override it. Sessions are opened after any
fork and closed with undeclared subscribers; nothing here calls Zenoh from a Zenoh callback.
"""
from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any, Callable

import zenoh

from .settings import ZenohSettings

log = logging.getLogger("gatewayd.zenoh")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7450"    # the daemon's listen default
LOCAL_ROUTER = "tcp/127.0.0.1:7447"        # a Zenoh router / rmw_zenohd on this host, when one runs
DISCOVERY = "@gatewayd"                    # liveliness tokens @gatewayd/<prefix>: `gatewayd list`


def discovery_key(prefix: str) -> str:
    """The daemon's discovery token, outside its prefix: a fleet's daemons under any prefixes are
    found with one liveliness query on ``@gatewayd/**`` (a verbatim chunk: ``**`` subscribers of
    the data do not match it)."""
    return f"{DISCOVERY}/{prefix}"


def open_session(cfg: zenoh.Config) -> zenoh.Session:
    """``zenoh.open`` with a one-line error (``SessionError``) for the usual causes — a listen
    port that is taken, an endpoint that does not parse — instead of Zenoh's multi-line report."""
    try:
        return zenoh.open(cfg)
    except Exception as e:           # zenoh.ZError: the Rust error chain as text
        raise SessionError(_session_problem(cfg, str(e))) from None


class SessionError(RuntimeError):
    """A Zenoh session could not be opened; the message is one line, for the user."""


def _session_problem(cfg: zenoh.Config, text: str) -> str:
    low = text.lower()
    listen = ", ".join(endpoints(cfg, "listen")) or "(none)"
    if "address already in use" in low or "addrinuse" in low or "os error 98" in low:
        return (f"cannot listen on {listen}: the port is taken (another gatewayd, a Zenoh router or "
                f"rmw_zenohd?); choose another with --listen tcp/127.0.0.1:PORT or zenoh.listen")
    if "cannot assign requested address" in low or "os error 99" in low:
        return f"cannot listen on {listen}: no such local address"
    first = next((ln.strip() for ln in text.splitlines() if ln.strip()), text)
    return f"cannot open the Zenoh session (listen {listen}): {first[:200]}"


def build_config(zs: ZenohSettings | None = None, *, listen: list[str] | None = None,
                 connect: list[str] | None = None, config_dir: str = ".",
                 role: str = "daemon") -> zenoh.Config:
    """A zenoh.Config for ``role``: ``daemon`` listens; ``client`` tools (echo, sim) connect.

    Tools connect to the daemon's listen endpoints and, for ``sim``, listen on an ephemeral
    loopback port so that gossip lets subscribers reach the simulator's own publications.
    """
    zs = zs or ZenohSettings()
    if zs.config_file:
        path = Path(os.path.expandvars(zs.config_file))
        if not path.is_absolute():
            path = Path(config_dir) / path
        cfg = zenoh.Config.from_file(str(path))
    else:
        cfg = zenoh.Config()
    mode = zs.mode if role == "daemon" else ("client" if zs.mode == "client" else "peer")
    cfg.insert_json5("mode", json.dumps(mode))
    # the daemon's endpoints: command line, then config keys, then the JSON5 file, then defaults
    daemon_listen = listen if listen is not None else zs.listen
    if daemon_listen is None:
        daemon_listen = endpoints(cfg, "listen") if zs.config_file else [DEFAULT_ENDPOINT]
    if role == "daemon":
        lst = daemon_listen
        con = connect if connect is not None else zs.connect
        if con is None and zs.config_file:
            con = endpoints(cfg, "connect")
        elif con is None:
            # the local router is optional: do not wait for it at open (it is retried in the
            # background and joins when it starts)
            con = [LOCAL_ROUTER]
            cfg.insert_json5("open/return_conditions/connect_scouted", "false")
    else:
        extra = zs.connect if zs.connect is not None else ([] if zs.config_file else [LOCAL_ROUTER])
        con = connect if connect is not None else list(daemon_listen) + [e for e in extra if e not in daemon_listen]
        # the simulator listens on an ephemeral loopback port (gossip lets subscribers reach its
        # truth streams directly); not under a JSON5 profile, whose links may be TLS only
        lst = ["tcp/127.0.0.1:0"] if role == "sim" and mode == "peer" and not zs.config_file else []
    cfg.insert_json5("listen/endpoints", json.dumps(lst))
    cfg.insert_json5("connect/endpoints", json.dumps(con))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(zs.multicast_scouting)))
    if role != "daemon":
        # tools start before or after the daemon: keep retrying the connection
        cfg.insert_json5("connect/timeout_ms", "-1" if mode == "peer" else "0")
    if zs.config_file:
        check_protocols(cfg, str(zs.config_file))
    return cfg


def tool_config(path: str, *, listen: list[str] | None = None,
                connect: list[str] | None = None) -> zenoh.Config:
    """A tool's own Zenoh identity (``--zenoh-config FILE``: sim, echo): the JSON5 file as it is
    — its mode, endpoints, TLS certificate and key — with only ``--listen/--connect`` applied.
    The secure profile gives the simulator and each operator a file of their own
    (config/zenoh-sim.json5, config/zenoh-operator.json5), so that the daemon's access control
    tells them apart by certificate."""
    p = Path(os.path.expandvars(path))
    try:
        cfg = zenoh.Config.from_file(str(p))
    except Exception as e:
        raise ValueError(f"{p}: not a Zenoh JSON5 configuration: {e}") from None
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    check_protocols(cfg, str(p))
    return cfg


def check_protocols(cfg: zenoh.Config, source: str) -> None:
    """Refuse endpoints of a protocol the file's ``transport/link/protocols`` does not allow (a
    plain-TCP listener beside a TLS-only profile is the hole the secure profile closes)."""
    try:
        allowed = json.loads(cfg.get_json("transport/link/protocols"))
    except Exception:
        allowed = None
    if not allowed:
        return
    for which in ("listen", "connect"):
        for ep in endpoints(cfg, which):
            proto = ep.split("/", 1)[0]
            if proto not in allowed:
                raise ValueError(f"{source}: {which} endpoint {ep!r} uses {proto}, but "
                                 f"transport.link.protocols allows only {', '.join(allowed)}")


def endpoints(cfg: zenoh.Config, which: str) -> list[str]:
    """A config's ``listen`` or ``connect`` endpoints (the per-mode form resolved by its mode)."""
    try:
        v = json.loads(cfg.get_json(f"{which}/endpoints"))
    except Exception:
        return []
    if isinstance(v, dict):          # per-mode form {"peer": [...], "router": [...]}
        try:
            mode = json.loads(cfg.get_json("mode")) or "peer"
        except Exception:
            mode = "peer"
        v = v.get(mode, [])                # (no entry: that mode has none, e.g. client listen)
    return list(v or [])


class Streams:
    """Declared publishers of one robot prefix; ``put(name, payload)`` on ``<prefix>/<name>``."""

    def __init__(self, session: zenoh.Session, prefix: str, *, express: bool = False):
        self.session = session
        self.prefix = prefix
        self.express = express
        self._pubs: dict[str, Any] = {}
        self.errors = 0
        self.puts = 0

    def declare(self, name: str, encoding: str, *, realtime: bool = True) -> None:
        self._pubs[name] = self.session.declare_publisher(
            f"{self.prefix}/{name}", encoding=zenoh.Encoding(encoding),
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME if realtime else zenoh.Priority.DATA,
            express=self.express if realtime else False)

    def put(self, name: str, payload: bytes, attachment: bytes | None = None) -> None:
        try:
            if attachment is None:
                self._pubs[name].put(payload)
            else:
                self._pubs[name].put(payload, attachment=attachment)
            self.puts += 1
        except Exception as e:   # a Zenoh hiccup must not stop the cycle
            self.errors += 1
            log.debug("put %s failed: %s", name, e)

    def put_many(self, items: list[tuple[str, bytes]], attachment: bytes | None) -> None:
        """:meth:`put` of each ``(name, payload)``, back to back (one cycle's burst)."""
        pubs = self._pubs
        for name, payload in items:
            try:
                pubs[name].put(payload, attachment=attachment)
                self.puts += 1
            except Exception as e:   # a Zenoh hiccup must not stop the cycle
                self.errors += 1
                log.debug("put %s failed: %s", name, e)

    def raw_publisher(self, key: str, encoding: str):
        """A publisher on a key outside the prefix (the ROS 2 mirror), closed with the others."""
        p = self.session.declare_publisher(key, encoding=zenoh.Encoding(encoding),
                                           congestion_control=zenoh.CongestionControl.DROP,
                                           express=self.express)
        self._pubs[f"raw:{key}"] = p
        return p

    def close(self) -> None:
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self._pubs.clear()


def prefix_in_use(session: zenoh.Session, prefix: str, *, timeout: float = 1.0,
                  attempts: int = 3, settle_s: float = 0.3) -> str | None:
    """Whether another daemon publishes under ``prefix``: "live" (its ``alive`` token is there
    and its ``meta`` answers), "lingering" (a token but no answer: a daemon that died without
    closing its session, whose token lasts until its Zenoh lease expires), or None.

    A session that has just opened may not know a router's tokens yet (a second daemon behind
    the same router then started and interleaved, measured): without an answer the query is
    asked ``attempts`` times, ``settle_s`` apart."""
    found = False
    for i in range(attempts):
        try:
            tokens = list(session.liveliness().get(f"{prefix}/alive", timeout=timeout))
        except Exception as e:
            log.debug("liveliness query %s/alive: %s", prefix, e)
            tokens = []
        if any(getattr(r, "ok", None) is not None for r in tokens):
            found = True
            break
        if i + 1 < attempts:
            time.sleep(settle_s)
    if not found:
        return None
    try:
        replies = list(session.get(f"{prefix}/meta", timeout=timeout))
    except Exception:
        replies = []
    return "live" if any(getattr(r, "ok", None) is not None for r in replies) else "lingering"


def lease_s(cfg: zenoh.Config) -> float:
    """The session's Zenoh lease (``transport/link/tx/lease``, default 10 s), in s."""
    try:
        return float(json.loads(cfg.get_json("transport/link/tx/lease"))) / 1000.0
    except Exception:
        return 10.0


class MetaServer:
    """Serves ``<prefix>/meta`` from a normal thread (never inside a Zenoh callback)."""

    def __init__(self, session: zenoh.Session, key: str, payload: Callable[[], bytes]):
        self._q = session.declare_queryable(key)
        self._key = key
        self._payload = payload
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="gatewayd-meta", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                query = self._q.try_recv() if hasattr(self._q, "try_recv") else None
            except Exception:
                query = None
            if query is None:
                self._stop.wait(0.02)
                continue
            try:
                query.reply(self._key, self._payload(), encoding=zenoh.Encoding("application/json"))
            except Exception as e:
                log.warning("meta reply failed: %s", e)
            finally:
                try:
                    query.drop()
                except Exception:
                    pass

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        try:
            self._q.undeclare()
        except Exception:
            pass


#: close threads that outlived their bound (see :func:`sessions_left_closing`)
_LEFT_CLOSING: list[threading.Thread] = []


def close_session(session: zenoh.Session, timeout_s: float = 1.0) -> bool:
    """Close with a bound on the time it may take (close can hang in rare cases: it waits for
    in-flight callbacks). True when the close finished within the bound."""
    t = threading.Thread(target=session.close, daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        _LEFT_CLOSING.append(t)
        return False
    return True


def sessions_left_closing() -> int:
    """How many :func:`close_session` calls are still closing after their bound. Such a session
    can block the interpreter's exit (a CLI tool would then hang after its work is done)."""
    return sum(t.is_alive() for t in _LEFT_CLOSING)
