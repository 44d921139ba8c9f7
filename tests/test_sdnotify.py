"""sd_notify over a real unix datagram socket: READY, STOPPING, and a watchdog gated on frames."""

from __future__ import annotations

import asyncio
import os
import socket
from pathlib import Path

import pytest

from service.channels import Heartbeat
from service.sdnotify import Notifier, watchdog_interval_s, watchdog_loop

TIMEOUT_S = 5.0
STAGES = ["capture", "flow", "decide"]


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


async def receive(receiver: socket.socket) -> dict[str, str]:
    data = await asyncio.get_running_loop().sock_recv(receiver, 4096)
    return dict(line.split("=", 1) for line in data.decode().splitlines())


async def receive_until(receiver: socket.socket, key: str, present: bool) -> dict[str, str]:
    while True:
        message = await receive(receiver)
        if (key in message) == present:
            return message


async def test_ready_and_stopping_are_received(notify_socket: tuple[socket.socket, str]) -> None:
    """READY=1 (with a status) and STOPPING=1 arrive at NOTIFY_SOCKET."""
    receiver, path = notify_socket
    notifier = Notifier.from_env({"NOTIFY_SOCKET": path})
    assert notifier.enabled
    async with asyncio.timeout(TIMEOUT_S):
        assert notifier.ready("waiting for frames")
        assert await receive(receiver) == {"READY": "1", "STATUS": "waiting for frames"}
        assert notifier.stopping()
        assert await receive(receiver) == {"STOPPING": "1"}
    notifier.close()


async def test_abstract_socket() -> None:
    """An '@name' NOTIFY_SOCKET is the abstract namespace."""
    name = f"sidestep-test-{os.getpid()}"
    receiver = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    receiver.bind("\0" + name)
    receiver.setblocking(False)
    try:
        notifier = Notifier(f"@{name}")
        async with asyncio.timeout(TIMEOUT_S):
            assert notifier.status("hello")
            assert await receive(receiver) == {"STATUS": "hello"}
        notifier.close()
    finally:
        receiver.close()


def test_no_socket_is_a_no_op() -> None:
    """Without NOTIFY_SOCKET nothing is sent and nothing fails."""
    notifier = Notifier.from_env({})
    assert not notifier.enabled
    assert not notifier.ready()
    assert not notifier.watchdog()


def test_vanished_socket_does_not_raise(tmp_path: Path) -> None:
    """A NOTIFY_SOCKET nobody listens on loses the message, quietly."""
    notifier = Notifier(str(tmp_path / "gone"))
    assert not notifier.watchdog()
    notifier.close()


@pytest.mark.parametrize(
    ("environ", "expected"),
    [
        ({"WATCHDOG_USEC": "5000000"}, 2.5),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": str(os.getpid())}, 2.5),
        ({"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "1"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "soon"}, None),
        ({}, None),
    ],
)
def test_watchdog_interval(environ: dict[str, str], expected: float | None) -> None:
    """Half of WATCHDOG_USEC, and only for this process."""
    assert watchdog_interval_s(environ) == expected


async def test_watchdog_stops_on_stall_and_resumes(
    notify_socket: tuple[socket.socket, str],
) -> None:
    """WATCHDOG=1 flows while every stage beats, stops when one stalls, resumes when it beats."""
    receiver, path = notify_socket
    clock = FakeClock()
    heartbeat = Heartbeat(STAGES, clock=clock)
    for stage in STAGES:
        heartbeat.beat(stage)
    notifier = Notifier(path)
    async with asyncio.timeout(TIMEOUT_S), asyncio.TaskGroup() as tg:
        task = tg.create_task(
            watchdog_loop(
                notifier, heartbeat, STAGES, 1.0, interval_s=0.005, summary=lambda: "CRUISE"
            )
        )
        first = await receive(receiver)
        assert (first["READY"], first["WATCHDOG"]) == ("1", "1")
        assert first["STATUS"].endswith("| CRUISE")

        clock.t += 5.0  # flow stops beating; the others go on
        heartbeat.beat("capture")
        heartbeat.beat("decide")
        starved = await receive_until(receiver, "WATCHDOG", present=False)
        assert "stalled: flow" in starved["STATUS"]
        for _ in range(3):  # it stays starved while the stage is stalled
            assert "WATCHDOG" not in await receive(receiver)

        heartbeat.beat("flow")
        resumed = await receive_until(receiver, "WATCHDOG", present=True)
        assert "READY" not in resumed  # READY is sent once
        assert "flow" in resumed["STATUS"]
        task.cancel()
    notifier.close()


async def test_ready_waits_for_first_frames(notify_socket: tuple[socket.socket, str]) -> None:
    """Before every stage has beaten once: STATUS only, no READY and no WATCHDOG."""
    receiver, path = notify_socket
    heartbeat = Heartbeat(STAGES, clock=FakeClock())
    notifier = Notifier(path)
    async with asyncio.timeout(TIMEOUT_S), asyncio.TaskGroup() as tg:
        task = tg.create_task(watchdog_loop(notifier, heartbeat, STAGES, 1.0, interval_s=0.005))
        waiting = await receive(receiver)
        assert set(waiting) == {"STATUS"}
        assert "no beat yet" in waiting["STATUS"]
        for stage in STAGES:
            heartbeat.beat(stage)
        ready = await receive_until(receiver, "READY", present=True)
        assert ready["WATCHDOG"] == "1"
        task.cancel()
    notifier.close()


async def test_excuse_keeps_the_watchdog_fed(notify_socket: tuple[socket.socket, str]) -> None:
    """A known reason (camera reconnecting) feeds the watchdog through a stall."""
    receiver, path = notify_socket
    clock = FakeClock()
    heartbeat = Heartbeat(STAGES, clock=clock)
    for stage in STAGES:
        heartbeat.beat(stage)
    notifier = Notifier(path)
    lost: list[str] = []
    async with asyncio.timeout(TIMEOUT_S), asyncio.TaskGroup() as tg:
        task = tg.create_task(
            watchdog_loop(
                notifier,
                heartbeat,
                STAGES,
                1.0,
                interval_s=0.005,
                excuse=lambda: lost[0] if lost else None,
            )
        )
        await receive_until(receiver, "WATCHDOG", present=True)
        lost.append("camera lost")
        clock.t += 5.0
        message = await receive_until(receiver, "STATUS", present=True)
        while "stalled" not in message["STATUS"]:
            message = await receive(receiver)
        assert message["WATCHDOG"] == "1"
        assert message["STATUS"].startswith("camera lost")
        task.cancel()
    notifier.close()


async def test_disabled_notifier_returns_at_once() -> None:
    """Not under systemd, the watchdog task has nothing to do and ends."""
    async with asyncio.timeout(TIMEOUT_S):
        await watchdog_loop(Notifier(None), Heartbeat(STAGES), STAGES, 1.0)
