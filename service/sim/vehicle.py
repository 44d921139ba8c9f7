"""The simulated PX4 vehicle: MAVLink v2 over UDP, as PX4 SITL talks to an offboard computer.

By default it binds 127.0.0.1:14580 and sends to 127.0.0.1:14540 (PX4 SITL's onboard link),
so a MAVSDK client connects with ``udpin://127.0.0.1:14540``; it also answers any address
that sends to it. The flight logic is the pure `service.sim.px4.autopilot.Px4Autopilot`;
this module only moves bytes, keeps time and offers the in-process API.

Why a thread and not the caller's asyncio loop: the service's MAVSDK calls, the closed-loop
runner and the simulator share one process, and CPU-heavy work in the loop (flow, rendering)
would stall a 50 Hz physics task scheduled on it, which PX4 never does. The simulator runs
in its own thread with its own blocking socket loop; Python releases the GIL on every socket
wait, so neither side starves the other. `truth()` returns an immutable snapshot taken
under a lock, so it is safe from any thread, and the async context manager and `wait_for`
make it comfortable in async tests.

Time: simulated time advances by 1/physics_rate_hz per tick and ticks run `speedup` times
faster than wall time, so every stream rate and every PX4 timeout (offboard loss, auto
disarm) scales with it. MAVSDK's own timers (20 Hz offboard setpoints, command retries) stay
on wall time: above a speed-up of about 4, 20 Hz setpoints become sparse in simulated time
and COM_OF_LOSS_T can trip, exactly as it would in a sped-up PX4 SITL.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import enum
import math
import selectors
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Final, Self

from pymavlink.dialects.v20 import common as mavlink

from service.cli_args import positive_number
from service.sim.px4.autopilot import AutopilotSettings, Px4Autopilot, VehicleTruth
from service.sim.px4.geo import GeoPoint
from service.sim.px4.modes import FlightMode, parse_flight_mode
from service.sim.px4.telemetry import DEFAULT_RATES_HZ, MSG_HEARTBEAT

__all__ = [
    "FlightMode",
    "OffboardLossAction",
    "SimVehicle",
    "SimVehicleConfig",
    "VehicleTruth",
    "add_arguments",
    "main",
]

#: Ticks run back to back at most this many times when the thread falls behind; beyond it,
#: simulated time slips rather than the physics bursting.
_MAX_CATCHUP_TICKS: Final = 10
_MAX_PEERS: Final = 8
_RECV_BYTES: Final = 65535


class OffboardLossAction(enum.IntEnum):
    """COM_OBL_RC_ACT: what PX4 does when offboard setpoints stop."""

    POSITION = 0
    ALTITUDE = 1
    MANUAL = 2
    RETURN = 3
    LAND = 4
    HOLD = 5


@dataclass(frozen=True)
class SimVehicleConfig:
    """How the simulated vehicle talks and flies. Validated on construction (ValueError)."""

    bind_host: str = "127.0.0.1"
    #: 0 lets the OS choose (tests); `SimVehicle.local_address` tells which.
    bind_port: int = 14580
    target_host: str = "127.0.0.1"
    target_port: int = 14540
    speedup: float = 1.0
    physics_rate_hz: float = 50.0
    heartbeat_rate_hz: float = 1.0
    home_lat_deg: float = 47.397742
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    offboard_loss_action: OffboardLossAction = OffboardLossAction.POSITION
    offboard_loss_timeout_s: float = 1.0
    takeoff_alt_m: float = 2.5
    cruise_speed_m_s: float = 5.0
    max_speed_xy_m_s: float = 10.0
    max_speed_up_m_s: float = 3.0
    max_speed_down_m_s: float = 1.5
    max_accel_m_s2: float = 3.0
    max_yaw_rate_deg_s: float = 60.0
    land_speed_m_s: float = 0.7
    rtl_return_alt_m: float = 60.0
    #: Without RC, Position/Altitude mode sinks at the land speed (PX4 without sticks).
    rc_available: bool = False
    #: Chance that a mode command is ACCEPTED and then silently not carried out.
    mode_reject_probability: float = 0.0
    mode_reject_delay_s: float = 0.005
    seed: int = 0
    #: Also emit a GCS heartbeat, as PX4 forwards QGroundControl's.
    gcs_heartbeat: bool = False
    gcs_system_id: int = 245
    gcs_component_id: int = 190
    #: Any other PX4 parameter by name; wins over the fields above.
    params: Mapping[str, float] = field(default_factory=dict)
    #: Stream rates by MAVLink message id (simulated Hz); unspecified ones keep PX4's.
    stream_rates_hz: Mapping[int, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("bind_port", "target_port"):
            port = getattr(self, name)
            if not 0 <= port <= 65535:
                raise ValueError(f"{name} must be 0..65535, got {port}")
        if self.target_port == 0:
            raise ValueError("target_port must not be 0")
        positive = (
            "speedup",
            "physics_rate_hz",
            "heartbeat_rate_hz",
            "offboard_loss_timeout_s",
            "takeoff_alt_m",
            "cruise_speed_m_s",
            "max_speed_xy_m_s",
            "max_speed_up_m_s",
            "max_speed_down_m_s",
            "max_accel_m_s2",
            "max_yaw_rate_deg_s",
            "land_speed_m_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value}")
        if self.speedup > 100:
            raise ValueError(f"speedup must be at most 100, got {self.speedup}")
        if not -90 <= self.home_lat_deg <= 90:
            raise ValueError(f"home latitude must be -90..90 deg, got {self.home_lat_deg}")
        if not -180 <= self.home_lon_deg <= 180:
            raise ValueError(f"home longitude must be -180..180 deg, got {self.home_lon_deg}")
        if not math.isfinite(self.home_alt_m):
            raise ValueError(f"home altitude must be finite, got {self.home_alt_m}")
        if not 0.0 <= self.mode_reject_probability <= 1.0:
            raise ValueError(
                f"mode_reject_probability must be 0..1, got {self.mode_reject_probability}"
            )
        for sysid in (self.gcs_system_id, self.gcs_component_id):
            if not 1 <= sysid <= 255:
                raise ValueError(f"GCS system/component ids must be 1..255, got {sysid}")

    def autopilot_settings(self) -> AutopilotSettings:
        """The pure core's settings: PX4 parameters from the fields, then `params`."""
        params: dict[str, float] = {
            "COM_OBL_RC_ACT": int(self.offboard_loss_action),
            "COM_OF_LOSS_T": self.offboard_loss_timeout_s,
            "MIS_TAKEOFF_ALT": self.takeoff_alt_m,
            "MPC_XY_CRUISE": min(self.cruise_speed_m_s, self.max_speed_xy_m_s),
            "MPC_XY_VEL_MAX": self.max_speed_xy_m_s,
            "MPC_Z_VEL_MAX_UP": self.max_speed_up_m_s,
            "MPC_Z_VEL_MAX_DN": self.max_speed_down_m_s,
            "MPC_ACC_HOR": self.max_accel_m_s2,
            "MPC_YAWRAUTO_MAX": self.max_yaw_rate_deg_s,
            "MPC_LAND_SPEED": self.land_speed_m_s,
            "RTL_RETURN_ALT": self.rtl_return_alt_m,
        }
        params.update(self.params)
        rates = dict(DEFAULT_RATES_HZ)
        rates[MSG_HEARTBEAT] = self.heartbeat_rate_hz
        rates.update(self.stream_rates_hz)
        return AutopilotSettings(
            home=GeoPoint(self.home_lat_deg, self.home_lon_deg, self.home_alt_m),
            params=params,
            rc_available=self.rc_available,
            mode_reject_probability=self.mode_reject_probability,
            mode_reject_delay_s=self.mode_reject_delay_s,
            seed=self.seed,
            stream_rates_hz=rates,
        )


class _Collector:
    """A file-like sink for pymavlink's encoder: `MAVLink.send` writes one packet here."""

    def __init__(self) -> None:
        self.packets: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.packets.append(bytes(data))


class SimVehicle:
    """A running simulated PX4 vehicle. Start it with `with`/`async with` or `start()`.

    Every public method is safe from any thread.
    """

    def __init__(self, config: SimVehicleConfig | None = None) -> None:
        self.config = config or SimVehicleConfig()
        self._core = Px4Autopilot(self.config.autopilot_settings())
        self._lock = threading.Lock()
        # Sending happens on the simulation thread and on callers' threads (pilot_set_mode);
        # the encoder's sequence number and the peer list must not interleave.
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None
        self._sim_time_s = 0.0
        self._truth = self._core.truth(0.0)
        self._error: BaseException | None = None
        self._peers: list[tuple[str, int]] = [(self.config.target_host, self.config.target_port)]
        self._parsers: dict[tuple[str, int], Any] = {}
        self._out = _Collector()
        self._encoder = mavlink.MAVLink(self._out, srcSystem=1, srcComponent=1)
        self._gcs_encoder = mavlink.MAVLink(
            self._out,
            srcSystem=self.config.gcs_system_id,
            srcComponent=self.config.gcs_component_id,
        )
        self._next_gcs_heartbeat_s = 0.0
        self._duration_s: float | None = None
        self._finished = threading.Event()

    # ------------------------------------------------------------------ lifecycle

    def start(self, duration_s: float | None = None) -> None:
        """Bind the socket (OSError if the port is taken) and start the simulation thread.

        With `duration_s` (simulated seconds) the simulation stops by itself.
        """
        if self._thread is not None:
            raise RuntimeError("SimVehicle already started")
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.config.bind_host, self.config.bind_port))
        except OSError:
            sock.close()
            raise
        sock.setblocking(False)
        self._sock = sock
        self._duration_s = duration_s
        self._thread = threading.Thread(target=self._run, name="sim-vehicle", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the thread and close the socket; re-raises a crash of the simulation thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        if self._error is not None:
            raise RuntimeError("the simulated vehicle crashed") from self._error

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    async def __aenter__(self) -> Self:
        self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await asyncio.to_thread(self.stop)

    def run(self, duration_s: float | None = None) -> None:
        """Blocking: run until `duration_s` simulated seconds pass or `request_stop()`."""
        self.start(duration_s)
        try:
            while not self.wait(0.2):
                pass
        finally:
            self.stop()

    def wait(self, timeout_s: float) -> bool:
        """Block up to `timeout_s` for the simulation to end; True once it has."""
        return self._finished.wait(timeout_s)

    def request_stop(self) -> None:
        """Ask the simulation to stop (e.g. from a signal handler); `stop()` still joins."""
        self._stop.set()

    # ------------------------------------------------------------------ in-process API

    @property
    def local_address(self) -> tuple[str, int]:
        """The bound (host, port); the real port when the config asked for 0."""
        if self._sock is None:
            return (self.config.bind_host, self.config.bind_port)
        host, port = self._sock.getsockname()[:2]
        return (str(host), int(port))

    @property
    def sim_time_s(self) -> float:
        """Simulated seconds since start."""
        return self._sim_time_s

    def truth(self) -> VehicleTruth:
        """The latest ground-truth snapshot (immutable)."""
        return self._truth

    def pilot_set_mode(self, mode: str | FlightMode) -> None:
        """Switch mode as an RC pilot would ("POSCTL", "AUTO.LOITER", "HOLD", ...).

        The pilot is assumed to hold RC with centred sticks from now on, so Position mode
        holds instead of sinking. ValueError for an unknown mode name.
        """
        flight_mode = mode if isinstance(mode, FlightMode) else parse_flight_mode(mode)
        with self._lock:
            out = self._core.pilot_set_mode(flight_mode, self._sim_time_s)
            self._truth = self._core.truth(self._sim_time_s)
        self._send(out)

    def block_offboard_setpoints(self, blocked: bool) -> None:
        """Drop (True) or pass (False) incoming offboard setpoints, as a lossy link would."""
        with self._lock:
            self._core.setpoints_blocked = blocked

    def set_param(self, name: str, value: float) -> None:
        """Change a PX4 parameter directly (KeyError if unknown, ValueError if not finite)."""
        with self._lock:
            self._core.params.set(name, value)

    def get_param(self, name: str) -> float:
        """A PX4 parameter's current value."""
        with self._lock:
            return self._core.params.get(name)

    async def wait_for(
        self,
        predicate: Callable[[VehicleTruth], bool],
        timeout_s: float,
        poll_s: float = 0.02,
    ) -> VehicleTruth:
        """Poll `truth()` until `predicate` holds; TimeoutError after `timeout_s` wall seconds."""
        async with asyncio.timeout(timeout_s):
            while True:
                if self._error is not None:
                    raise RuntimeError("the simulated vehicle crashed") from self._error
                truth = self._truth
                if predicate(truth):
                    return truth
                await asyncio.sleep(poll_s)

    # ------------------------------------------------------------------ the thread

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # the thread must report, not vanish
            self._error = exc
        finally:
            self._finished.set()

    def _loop(self) -> None:
        sock = self._sock
        assert sock is not None
        dt_s = 1.0 / self.config.physics_rate_hz
        wall_dt_s = dt_s / self.config.speedup
        selector = selectors.DefaultSelector()
        selector.register(sock, selectors.EVENT_READ)
        next_wall_s = time.monotonic()
        try:
            while not self._stop.is_set():
                now_wall = time.monotonic()
                ticks = 0
                while now_wall >= next_wall_s and ticks < _MAX_CATCHUP_TICKS:
                    self._tick(dt_s)
                    next_wall_s += wall_dt_s
                    ticks += 1
                if now_wall >= next_wall_s:
                    next_wall_s = now_wall + wall_dt_s  # too far behind: let sim time slip
                if self._duration_s is not None and self._sim_time_s >= self._duration_s:
                    return
                timeout = max(0.0, next_wall_s - time.monotonic())
                if selector.select(timeout):
                    self._receive(sock)
        finally:
            selector.close()

    def _tick(self, dt_s: float) -> None:
        with self._lock:
            self._sim_time_s += dt_s
            now_s = self._sim_time_s
            out = self._core.step(now_s, dt_s)
            self._truth = self._core.truth(now_s)
        self._send(out)
        if self.config.gcs_heartbeat and now_s >= self._next_gcs_heartbeat_s:
            self._next_gcs_heartbeat_s = now_s + 1.0
            gcs = mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_GCS,
                mavlink.MAV_AUTOPILOT_INVALID,
                0,
                0,
                mavlink.MAV_STATE_ACTIVE,
                3,
            )
            self._send([gcs], encoder=self._gcs_encoder)

    def _receive(self, sock: socket.socket) -> None:
        replies: list[Any] = []
        for _ in range(256):  # bounded, so a flood cannot starve the physics
            try:
                data, addr = sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # ICMP errors (peer not listening yet) surface here on Linux
            peer = (str(addr[0]), int(addr[1]))
            if peer not in self._peers:
                with self._send_lock:
                    self._peers.append(peer)
                    del self._peers[1:-_MAX_PEERS]
            parser = self._parsers.get(peer)
            if parser is None:
                parser = mavlink.MAVLink(None)
                parser.robust_parsing = True
                self._parsers[peer] = parser
            messages = parser.parse_buffer(data) or []
            with self._lock:
                now_s = self._sim_time_s
                for msg in messages:
                    if msg.get_type() == "BAD_DATA":
                        continue
                    replies.extend(self._core.handle(msg, now_s))
                self._truth = self._core.truth(now_s)
        self._send(replies)

    def _send(self, messages: list[Any], encoder: Any = None) -> None:
        sock = self._sock
        if sock is None or not messages:
            return
        encoder = encoder or self._encoder
        with self._send_lock:
            self._out.packets.clear()
            for msg in messages:
                encoder.send(msg)
            packets, self._out.packets = self._out.packets, []
            for packet in packets:
                for peer in self._peers:
                    with contextlib.suppress(OSError):
                        sock.sendto(packet, peer)


# ---------------------------------------------------------------------- CLI


def _host_port(text: str, *, allow_zero: bool = False) -> tuple[str, int]:
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port must be an integer, got {port_text!r}") from None
    if not (0 if allow_zero else 1) <= port <= 65535:
        raise argparse.ArgumentTypeError(f"port must be 1..65535, got {port}")
    return host, port


def _bind_host_port(text: str) -> tuple[str, int]:
    """Like `_host_port`, but port 0 (let the OS choose) is allowed for the local side."""
    return _host_port(text, allow_zero=True)


def _home(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT, got {text!r}")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"LAT,LON,ALT must be numbers, got {text!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
        raise argparse.ArgumentTypeError(f"home out of range: {text!r}")
    return lat, lon, alt


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1, got {text!r}")
    return value


_LOSS_ACTION_NAMES: Final = {
    "position": OffboardLossAction.POSITION,
    "hold": OffboardLossAction.HOLD,
    "land": OffboardLossAction.LAND,
    "return": OffboardLossAction.RETURN,
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `sidestep sim-vehicle`."""
    defaults = SimVehicleConfig()
    parser.add_argument(
        "--bind",
        type=_bind_host_port,
        default=(defaults.bind_host, defaults.bind_port),
        metavar="HOST:PORT",
        help="local address to send from and listen on (default 127.0.0.1:14580, as PX4 SITL)",
    )
    parser.add_argument(
        "--target",
        type=_host_port,
        default=(defaults.target_host, defaults.target_port),
        metavar="HOST:PORT",
        help="where to send MAVLink (default 127.0.0.1:14540, the offboard API port)",
    )
    parser.add_argument(
        "--speedup",
        type=positive_number(),
        default=1.0,
        metavar="X",
        help="simulated time runs X times faster than wall time (default 1)",
    )
    parser.add_argument(
        "--duration",
        type=positive_number(),
        default=None,
        metavar="S",
        help="stop after S simulated seconds (default: run until interrupted)",
    )
    parser.add_argument(
        "--loss-action",
        choices=sorted(_LOSS_ACTION_NAMES),
        default="position",
        help="COM_OBL_RC_ACT when offboard setpoints stop (default position, as PX4)",
    )
    parser.add_argument(
        "--home",
        type=_home,
        default=(defaults.home_lat_deg, defaults.home_lon_deg, defaults.home_alt_m),
        metavar="LAT,LON,ALT",
        help="home position, degrees and metres AMSL (default PX4 SITL's Zurich home)",
    )
    parser.add_argument(
        "--gcs-heartbeat",
        action="store_true",
        help="also emit a GCS heartbeat (sys 245, comp 190) as PX4 forwards one",
    )
    parser.add_argument(
        "--mode-reject-probability",
        type=_probability,
        default=0.0,
        metavar="P",
        help="chance a mode command is ACCEPTED and then not carried out (default 0)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed for the random quirks")


def main(args: argparse.Namespace) -> int:
    """Run the simulated vehicle until interrupted or `--duration` elapses."""
    try:
        (bind_host, bind_port), (target_host, target_port) = args.bind, args.target
        lat, lon, alt = args.home
        config = SimVehicleConfig(
            bind_host=bind_host,
            bind_port=bind_port,
            target_host=target_host,
            target_port=target_port,
            speedup=args.speedup,
            home_lat_deg=lat,
            home_lon_deg=lon,
            home_alt_m=alt,
            offboard_loss_action=_LOSS_ACTION_NAMES[args.loss_action],
            gcs_heartbeat=args.gcs_heartbeat,
            mode_reject_probability=args.mode_reject_probability,
            seed=args.seed,
        )
    except (ValueError, KeyError) as exc:
        print(f"sidestep sim-vehicle: error: {exc}", file=sys.stderr)
        return 2
    sim = SimVehicle(config)
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, lambda *_: sim.request_stop())
    try:
        try:
            sim.start(args.duration)
        except OSError as exc:
            print(
                f"sidestep sim-vehicle: error: cannot bind {bind_host}:{bind_port}: {exc.strerror}",
                file=sys.stderr,
            )
            return 1
        local_host, local_port = sim.local_address
        print(
            f"sim-vehicle: simulated PX4 (sys 1, comp 1) sending MAVLink from "
            f"{local_host}:{local_port} to {target_host}:{target_port}, "
            f"speed-up x{config.speedup:g}; connect with udpin://{target_host}:{target_port}",
            flush=True,
        )
        try:
            while not sim.wait(0.2):
                pass
        except KeyboardInterrupt:
            pass
        sim.stop()
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0
