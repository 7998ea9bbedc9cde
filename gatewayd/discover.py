"""Finding daemons: ``gatewayd list`` and ``gatewayd top``, and echo's "why nothing came".

Every daemon holds two liveliness tokens: ``<prefix>/alive`` and the discovery token
``@gatewayd/<prefix>`` (``zenohio.discovery_key``), which one query on ``@gatewayd/**`` finds
under any prefix (a custom ``publish.prefix`` such as ``plant3/line2/arm7`` included). Its
``<prefix>/meta`` queryable then says what it is: robot, host, version, streams, rates.
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from . import codec
from .zenohio import DISCOVERY


@dataclass
class DaemonInfo:
    prefix: str
    meta: dict[str, Any] | None = None        # None: the token is there, meta did not answer
    tokens: set[str] = field(default_factory=set)

    @property
    def robot(self) -> str:
        return (self.meta or {}).get("robot") or self.prefix.rsplit("/", 1)[-1]


def prefixes(session: Any, timeout: float = 1.0, rounds: int = 1) -> list[str]:
    """Prefixes of the live daemons: discovery tokens, and ``gatewayd/*/alive`` of daemons that
    predate them (sorted, unique). ``rounds`` > 1 asks again 0.2 s apart and takes the union:
    for a one-shot answer (echo's "nothing came") that must not miss a daemon whose token reply
    was late on a loaded machine."""
    out: set[str] = set()
    for r in range(rounds):
        if r:
            time.sleep(0.2)
        for key, strip in ((f"{DISCOVERY}/**", len(DISCOVERY) + 1), ("gatewayd/*/alive", None)):
            for reply in session.liveliness().get(key, timeout=timeout):
                if reply.ok is None:
                    continue
                k = str(reply.ok.key_expr)
                out.add(k[strip:] if strip else k[: -len("/alive")])
    return sorted(out)


def prefix_of(key: str) -> str:
    """The daemon prefix of a ``gatewayd/<robot>/…`` key (its first two levels)."""
    return "/".join(key.split("/")[:2])


def fetch_meta(session: Any, prefix: str, timeout: float = 1.0) -> dict[str, Any] | None:
    for reply in session.get(f"{prefix}/meta", timeout=timeout):
        if reply.ok is not None:
            try:
                return codec.decode(reply.ok.encoding, reply.ok.payload.to_bytes())
            except codec.DecodeError:
                return None
    return None


def daemons(session: Any, timeout: float = 1.0, rounds: int = 1) -> list[DaemonInfo]:
    return [DaemonInfo(p, fetch_meta(session, p, timeout)) for p in prefixes(session, timeout, rounds)]


def list_table(found: list[DaemonInfo]) -> list[str]:
    """``gatewayd list``'s table: one row per daemon."""
    rows = [f"{'PREFIX':24s} {'ROBOT':12s} {'HOST':16s} {'VERSION':8s} {'STATE':9s} {'CYCLE':>8s}  STREAMS"]
    for d in found:
        m = d.meta
        if m is None:
            rows.append(f"{d.prefix:24s} {d.robot:12s} {'?':16s} {'?':8s} {'no meta':9s} {'':>8s}  "
                        "(its token is there, its meta does not answer: starting, or died)")
            continue
        rates = m.get("rates") or {}
        streams = sorted(k[len(d.prefix) + 1:] for k in (m.get("streams") or {}))
        cyc = rates.get("cycle_hz")
        rows.append(f"{d.prefix:24s} {m.get('robot', '?'):12s} {str(m.get('host', '?'))[:16]:16s} "
                    f"{m.get('version', '?'):8s} {rates.get('state', '?'):9s} "
                    f"{(f'{cyc:.0f} Hz' if cyc is not None else '—'):>8s}  {', '.join(streams)}")
    return rows


def nothing_came(session: Any, keyexpr: str, endpoints: list[str], waited_s: float) -> str:
    """echo's message when no sample matched: which daemons are reachable, and what they publish."""
    found = daemons(session, timeout=1.0, rounds=2)
    where = ", ".join(endpoints) or "the configured endpoints"
    if not found:
        return (f"gatewayd echo: nothing on {keyexpr!r} after {waited_s:.0f} s, and no gatewayd is reachable "
                f"at {where} (is the daemon running? --connect ENDPOINT)")
    streams = []
    for d in found:
        streams += sorted((d.meta or {}).get("streams") or [f"{d.prefix}/…"])
    more = f" (+{len(streams) - 12} more)" if len(streams) > 12 else ""
    return (f"gatewayd echo: nothing on {keyexpr!r} after {waited_s:.0f} s; reachable: "
            f"{', '.join(d.prefix for d in found)}, publishing {', '.join(streams[:12])}{more}")


class Screen:
    """Refresh a block of lines in place on a terminal; plain blocks otherwise."""

    def __init__(self, out=sys.stdout):
        self.out = out
        self.tty = out.isatty()

    def width(self) -> int | None:
        if not self.tty:
            return None
        try:
            return os.get_terminal_size(self.out.fileno()).columns
        except OSError:
            return 80

    def show(self, lines: list[str]) -> None:
        w = self.width()
        if w:
            lines = [ln if len(ln) < w else ln[: w - 2] + "…" for ln in lines]
            self.out.write("\x1b[H\x1b[2J" + "\n".join(lines) + "\n")
        else:
            self.out.write("\n".join(lines) + "\n\n")
        self.out.flush()


def top_rows(health: dict[str, tuple[dict[str, Any], float]], known: list[str], now: float) -> list[str]:
    from .status import health_table
    rows = [f"gatewayd top — {len(known)} daemon(s), {time.strftime('%H:%M:%S')}  (Ctrl-C to quit)", ""]
    for p in known:
        h, t = health.get(p, (None, None))
        rows += health_table(p, h, None if t is None else now - t)
        rows.append("")
    return rows
