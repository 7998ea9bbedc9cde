"""sd_notify(3) for gatewayd, without libsystemd.

systemd passes an AF_UNIX datagram address in ``$NOTIFY_SOCKET``; a service reports its
state by sending newline-separated ``KEY=VALUE`` assignments to it (``READY=1``,
``STATUS=...``, ``WATCHDOG=1``, ``STOPPING=1``, ``RELOADING=1``). A leading ``@`` in the
address denotes the Linux abstract namespace.

Everything here is best-effort: when ``$NOTIFY_SOCKET`` is unset the notifier is a no-op, and
send errors are counted, never raised, so a missing or busy systemd can never take the gateway
down.

Typical use::

    notifier = Notifier.from_env()
    hb = LoopHeartbeat()
    period = watchdog_interval()
    if period is not None:
        wd = Watchdog(notifier, period, lambda: hb.alive(2 * period))
        wd.start()
    ...                       # open buses; the cycle loop calls hb.tick() every cycle
    notifier.ready(status="running")
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Mapping

__all__ = [
    "LoopHeartbeat",
    "Notifier",
    "Watchdog",
    "monotonic_usec",
    "watchdog_interval",
]

_SEND_FLAGS = getattr(socket, "MSG_DONTWAIT", 0) | getattr(socket, "MSG_NOSIGNAL", 0)


def monotonic_usec() -> int:
    """CLOCK_MONOTONIC in microseconds, as systemd expects in ``MONOTONIC_USEC=``."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000


def _one_line(text: object) -> str:
    """Collapse ``text`` to a single line (sd_notify values must not contain newlines)."""
    return " ".join(str(text).splitlines()).strip()


def _socket_address(raw: str | None) -> str | bytes | None:
    """Translate a ``$NOTIFY_SOCKET`` value into a ``sendto`` address, or None if unusable."""
    if not raw:
        return None
    if raw[0] == "@":
        if len(raw) < 2:
            return None
        return b"\0" + raw[1:].encode("utf-8", "surrogateescape")
    if raw[0] == "/":
        return raw
    # vsock:... and relative paths are not supported: treat as "not under systemd".
    return None


class Notifier:
    """Best-effort sender of sd_notify datagrams; thread-safe.

    ``enabled`` is False when there is no (usable) ``$NOTIFY_SOCKET``; every method is then a
    cheap no-op returning False. Send failures increment ``errors`` and return False.
    """

    __slots__ = ("address", "errors", "sent", "_addr", "_sock", "_lock")

    def __init__(self, address: str | None) -> None:
        """Create a notifier for the raw ``$NOTIFY_SOCKET`` value ``address`` (None: disabled)."""
        self.address: str | None = address or None
        self.errors = 0
        self.sent = 0
        self._lock = threading.Lock()
        self._addr = _socket_address(address)
        self._sock: socket.socket | None = None
        if self._addr is not None:
            try:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                sock.setblocking(False)
                self._sock = sock
            except OSError:
                self.errors += 1
                self._addr = None

    @classmethod
    def from_env(
        cls, environ: Mapping[str, str] | None = None, *, unset: bool = False
    ) -> "Notifier":
        """Build from ``environ`` (default ``os.environ``).

        With ``unset=True`` remove ``NOTIFY_SOCKET`` (and the watchdog variables) from a
        mutable ``environ`` so that child processes do not inherit them.
        """
        env = os.environ if environ is None else environ
        notifier = cls(env.get("NOTIFY_SOCKET"))
        if unset and hasattr(env, "pop"):
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                env.pop(key, None)  # type: ignore[attr-defined]
        return notifier

    @property
    def enabled(self) -> bool:
        """True if a notification socket is configured and open."""
        return self._sock is not None

    def send_raw(self, text: str) -> bool:
        """Send ``text`` as one datagram; True on success. Never raises."""
        sock = self._sock
        if sock is None:
            return False
        data = text.encode("utf-8", "replace")
        with self._lock:
            sock = self._sock  # may have been closed meanwhile
            if sock is None:
                return False
            try:
                sock.sendto(data, _SEND_FLAGS, self._addr)
            except (OSError, ValueError, TypeError):
                self.errors += 1
                return False
            self.sent += 1
            return True

    def send(self, **fields: object) -> bool:
        """Send ``KEY=VALUE`` assignments, e.g. ``send(READY=1, STATUS="ok")``.

        Values are converted with ``str`` and collapsed to one line.
        """
        if self._sock is None or not fields:
            return False
        return self.send_raw("\n".join(f"{k}={_one_line(v)}" for k, v in fields.items()))

    def ready(self, status: str | None = None) -> bool:
        """Report start-up (or reload) finished: ``READY=1`` plus an optional ``STATUS=``."""
        if status is None:
            return self.send_raw("READY=1")
        return self.send(READY=1, STATUS=status)

    def status(self, text: str) -> bool:
        """Send a one-line ``STATUS=`` (newlines are replaced by spaces)."""
        return self.send(STATUS=text)

    def watchdog(self) -> bool:
        """Send a keep-alive ``WATCHDOG=1``."""
        return self.send_raw("WATCHDOG=1")

    def stopping(self) -> bool:
        """Report that shutdown has begun: ``STOPPING=1``."""
        return self.send_raw("STOPPING=1")

    def reloading(self) -> bool:
        """Report a reload start: ``RELOADING=1`` with ``MONOTONIC_USEC=`` (notify-reload).

        Send ``ready()`` when the reload has completed.
        """
        if self._sock is None:
            return False
        return self.send_raw(f"RELOADING=1\nMONOTONIC_USEC={monotonic_usec()}")

    def close(self) -> None:
        """Close the socket; further sends are no-ops. Idempotent."""
        with self._lock:
            sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> "Notifier":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"Notifier(address={self.address!r}, enabled={self.enabled}, "
            f"sent={self.sent}, errors={self.errors})"
        )


def watchdog_interval(environ: Mapping[str, str] | None = None) -> float | None:
    """Seconds between ``WATCHDOG=1`` pings (half of ``$WATCHDOG_USEC``), or None.

    None when the watchdog is not enabled, the value is invalid, or ``$WATCHDOG_PID`` is set
    and names another process.
    """
    env = os.environ if environ is None else environ
    raw = env.get("WATCHDOG_USEC")
    if not raw:
        return None
    try:
        usec = int(raw)
    except ValueError:
        return None
    if usec <= 0:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    return usec / 2_000_000.0


class LoopHeartbeat:
    """Liveness marker: the cycle loop calls ``tick()``; the watchdog asks ``alive()``.

    ``tick()`` is a single attribute store (no lock, no allocation beyond one float), safe to
    call every cycle from the real-time loop. Before the first tick ``alive()`` is False.
    """

    __slots__ = ("_last",)

    def __init__(self) -> None:
        self._last: float | None = None

    def tick(self) -> None:
        """Record that the loop made progress now (``time.monotonic()``)."""
        self._last = time.monotonic()

    @property
    def last(self) -> float | None:
        """``time.monotonic()`` of the last tick, or None."""
        return self._last

    def age(self) -> float | None:
        """Seconds since the last tick, or None if never ticked."""
        last = self._last
        return None if last is None else time.monotonic() - last

    def alive(self, max_silence_s: float) -> bool:
        """True if the loop ticked within the last ``max_silence_s`` seconds."""
        last = self._last
        return last is not None and (time.monotonic() - last) <= max_silence_s


class Watchdog:
    """Daemon thread that sends ``WATCHDOG=1`` every ``interval_s`` while ``is_alive()``.

    When ``is_alive()`` returns False (or raises) the ping is skipped, so systemd's
    ``WatchdogSec=`` fires and restarts a stalled gateway. ``pings`` and ``skipped`` count the
    outcomes of the checks.
    """

    def __init__(
        self,
        notifier: Notifier,
        interval_s: float,
        is_alive: Callable[[], bool],
        *,
        name: str = "gatewayd-watchdog",
    ) -> None:
        if not interval_s > 0:
            raise ValueError(f"interval_s must be > 0, got {interval_s!r}")
        self.notifier = notifier
        self.interval_s = float(interval_s)
        self.is_alive = is_alive
        self.name = name
        self.pings = 0
        self.skipped = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    @property
    def running(self) -> bool:
        """True while the thread is alive."""
        t = self._thread
        return t is not None and t.is_alive()

    def start(self) -> None:
        """Start the thread (no-op if already running)."""
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return
            self._stop = stop = threading.Event()
            self._thread = threading.Thread(
                target=self._run, args=(stop,), name=self.name, daemon=True
            )
            self._thread.start()

    def stop(self, timeout: float | None = 5.0) -> None:
        """Stop the thread and wait up to ``timeout`` seconds for it. Idempotent."""
        with self._lock:
            self._stop.set()
            t, self._thread = self._thread, None
        if t is not None and t is not threading.current_thread():
            t.join(timeout)

    def check_once(self) -> bool:
        """Run one check: ping if alive. Returns whether a ping was sent successfully."""
        try:
            alive = bool(self.is_alive())
        except Exception:
            alive = False
        if not alive:
            self.skipped += 1
            return False
        self.pings += 1
        return self.notifier.watchdog()

    def _run(self, stop: threading.Event) -> None:
        interval = self.interval_s
        while not stop.wait(interval):
            self.check_once()

    def __enter__(self) -> "Watchdog":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
