"""The exception tree of sidestep: what can go wrong, named for who must act on it.

    SidestepError                 base of every error sidestep raises on purpose
    ├── InputError(ValueError)    bad input from a user: a frame, a file, a flag; message names it
    │   ├── FrameError            a frame of the wrong dtype, channel count, size or with NaN
    │   └── SourceError           a video, folder or camera that cannot be opened or read
    ├── ConfigError(ValueError)   a configuration that fails validation; carries every problem
    ├── VehicleError              the autopilot link or a command failed
    │   ├── VehicleTimeout        an await on the autopilot ran out of time
    │   └── CommandRejected       the autopilot refused, or telemetry never confirmed, a command
    └── StageFault                a pipeline stage died; exit non-zero (systemd restarts it)

User mistakes (InputError, ConfigError) are reported by the CLI as one clear line and a non-zero
exit, without a traceback; everything else is a bug or a fault and propagates.
"""

from __future__ import annotations

from collections.abc import Sequence


class SidestepError(Exception):
    """Base of every error sidestep raises on purpose."""


class InputError(SidestepError, ValueError):
    """Bad input from a user; the message names the input and what is wrong with it."""


class FrameError(InputError):
    """A frame that the vision core cannot take (dtype, channels, size change, NaN)."""


class SourceError(InputError):
    """A video file, image folder or camera that cannot be opened or read."""


class ConfigError(SidestepError, ValueError):
    """A configuration that fails validation.

    ``problems`` holds one ``(toml_path, value, reason)`` per error so that a user sees every
    mistake at once, not one per run.
    """

    def __init__(self, source: str, problems: Sequence[tuple[str, object, str]]) -> None:
        self.source = source
        self.problems = tuple(problems)
        lines = [f"{source}: {len(self.problems)} configuration error(s)"]
        lines += [f"  {path}: {value!r}: {reason}" for path, value, reason in self.problems]
        super().__init__("\n".join(lines))


class VehicleError(SidestepError):
    """The autopilot link or a command to it failed."""


class VehicleTimeout(VehicleError):
    """An await on the autopilot did not finish within its timeout."""


class CommandRejected(VehicleError):
    """The autopilot refused a command, or telemetry never confirmed that it took effect."""


class StageFault(SidestepError):
    """A pipeline stage died; the service leaves the vehicle safe and exits non-zero."""
