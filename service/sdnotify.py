"""sd_notify for Type=notify: READY, STATUS, STOPPING and a watchdog that proves frames flow.

The watchdog is only fed while every watched stage has beaten recently, so a pipeline that
stalls (a hung camera read, a stuck thread) stops the WATCHDOG=1 pings and systemd restarts the
service after WatchdogSec, instead of systemd seeing a live event loop and nothing else.
Without NOTIFY_SOCKET (not under systemd, tests) every call is a no-op.
"""

from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import Callable, Mapping, Sequence

import structlog

from service.channels import Heartbeat

log = structlog.get_logger(__name__)

DEFAULT_STATUS_INTERVAL_S = 2.0  # STATUS= refresh when systemd asked for no watchdog


class Notifier:
    """Sends sd_notify datagrams to ``NOTIFY_SOCKET``; does nothing when it is unset.

    Abstract socket names ('@name') are supported. Sending never blocks and never raises: a
    full or vanished socket only loses that one message (systemd then acts on the silence).
    """

    def __init__(self, address: str | None) -> None:
        self._address: str | None = None
        self._socket: socket.socket | None = None
        self._failing = False
        if address:
            # '@' marks the Linux abstract namespace, spelt with a leading NUL on the wire.
            self._address = "\0" + address[1:] if address.startswith("@") else address
            self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._socket.setblocking(False)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> Notifier:
        """The notifier systemd asked for through ``NOTIFY_SOCKET`` (a no-op one if unset)."""
        env = os.environ if environ is None else environ
        return cls(env.get("NOTIFY_SOCKET") or None)

    @property
    def enabled(self) -> bool:
        return self._socket is not None

    def notify(self, *assignments: str) -> bool:
        """Send ``KEY=value`` lines in one datagram; True if it was sent."""
        if self._socket is None or self._address is None or not assignments:
            return False
        try:
            self._socket.sendto("\n".join(assignments).encode(), self._address)
        except OSError as exc:
            if not self._failing:  # log on change: the watchdog would repeat it every tick
                log.warning("sd_notify failed", error=str(exc), message=assignments[0])
            self._failing = True
            return False
        if self._failing:
            log.info("sd_notify works again")
            self._failing = False
        return True

    def ready(self, status: str | None = None) -> bool:
        """Start-up is complete: systemd starts the watchdog clock from here."""
        return self.notify("READY=1", *(() if status is None else (f"STATUS={status}",)))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        """One line for ``systemctl status``."""
        return self.notify(f"STATUS={text}")

    def stopping(self, status: str | None = None) -> bool:
        """Shutdown has begun (send on SIGTERM, before leaving the vehicle safe)."""
        return self.notify("STOPPING=1", *(() if status is None else (f"STATUS={status}",)))

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None


def watchdog_interval_s(environ: Mapping[str, str] | None = None) -> float | None:
    """How often to ping: half of ``WATCHDOG_USEC``, as sd_watchdog_enabled(3) advises.

    None when systemd asked for no watchdog, or asked another process (``WATCHDOG_PID``).
    """
    env = os.environ if environ is None else environ
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    return usec / 2e6 if usec > 0 else None


def status_line(
    heartbeat: Heartbeat, stages: Sequence[str], stale: Mapping[str, str], started: bool = True
) -> str:
    """'capture 25.0 fps, flow 24.9 fps, ...' or what stalled, for ``systemctl status``."""
    if stale:
        head = "stalled: " if started else "starting, waiting for: "
        return head + "; ".join(f"{stage} {why}" for stage, why in stale.items())
    beats = heartbeat.snapshot()
    return ", ".join(f"{s} {beats[s].fps:.1f} fps" for s in stages if s in beats)


async def watchdog_loop(
    notifier: Notifier,
    heartbeat: Heartbeat,
    stages: Sequence[str],
    max_age_s: float,
    *,
    interval_s: float | None = None,
    send_ready: bool = True,
    summary: Callable[[], str] | None = None,
    excuse: Callable[[], str | None] | None = None,
) -> None:
    """Feed the systemd watchdog while frames flow through every stage in ``stages``.

    Every ``interval_s`` (default: ``watchdog_interval_s()``, else a STATUS-only refresh) it
    sends WATCHDOG=1 plus STATUS (per-stage fps, then ``summary()``, e.g. the decision state)
    if no stage in ``stages`` is older than ``max_age_s``, and STATUS alone naming the stalled
    stages otherwise. With ``send_ready`` it sends READY=1 the first time all are fresh, so
    systemd's start-up timeout covers waiting for the first frame through the pipeline.
    ``excuse()``, if given, may return a reason the frames are known not to flow (the camera
    is lost and being reconnected): while it does, the watchdog is fed anyway, so that an
    unplugged camera is handled in-process instead of by a restart. Runs until cancelled;
    returns at once when the notifier is disabled.
    """
    if not notifier.enabled:
        return
    period_s = interval_s or watchdog_interval_s() or DEFAULT_STATUS_INTERVAL_S
    feed = interval_s is not None or watchdog_interval_s() is not None
    ready_sent = not send_ready
    was_stale = True  # start-up is not a stall: the first change logged is "flowing"
    while True:
        stale = heartbeat.stale(max_age_s, stages)
        reason = excuse() if excuse is not None else None
        text = status_line(heartbeat, stages, stale, started=ready_sent)
        if reason is not None:
            text = f"{reason}; {text}"
        if summary is not None:
            text = f"{text} | {summary()}"
        lines: list[str] = []
        if not stale and not ready_sent:
            lines.append("READY=1")
            ready_sent = True
        if feed and ready_sent and (not stale or reason is not None):
            lines.append("WATCHDOG=1")
        lines.append(f"STATUS={text}")
        if bool(stale) != was_stale:
            # Log on change only: the watchdog ticks every couple of seconds.
            if stale:
                log.warning("pipeline stalled, watchdog starved", stale=stale, excuse=reason)
            else:
                log.info("pipeline flowing, watchdog fed")
            was_stale = bool(stale)
        notifier.notify(*lines)
        await asyncio.sleep(period_s)
