"""structlog set up once for the whole service: JSON lines under systemd, a console on a TTY.

Stages bind ``frame_id`` and ``state`` with ``structlog.contextvars`` and every line carries
them. Records from the standard library (aiohttp, asyncio, mavsdk) go through the same
renderer, so the journal holds one format.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from typing import Literal, TextIO

import structlog
from structlog.typing import Processor

from service.config import LoggingConfig

LogFormat = Literal["json", "console"]

_LEVELS = {
    "debug": logging.DEBUG,
    "info": logging.INFO,
    "warning": logging.WARNING,
    "error": logging.ERROR,
}


class _SidestepHandler(logging.StreamHandler[TextIO]):
    """Marks the root handler we installed, so that configuring again replaces it."""


def choose_format(
    cfg: LoggingConfig,
    stream: TextIO,
    force_format: str | None = None,
    environ: Mapping[str, str] | None = None,
) -> LogFormat:
    """JSON under systemd (``JOURNAL_STREAM`` set) or when ``stream`` is not a TTY."""
    wanted = force_format or cfg.format
    if wanted in ("json", "console"):
        return "json" if wanted == "json" else "console"
    if wanted != "auto":
        raise ValueError(f"unknown log format {wanted!r}: expected json, console or auto")
    env = os.environ if environ is None else environ
    isatty = getattr(stream, "isatty", None)
    if env.get("JOURNAL_STREAM") or not (callable(isatty) and isatty()):
        return "json"
    return "console"


def configure_logging(
    cfg: LoggingConfig,
    *,
    stream: TextIO = sys.stdout,
    force_format: str | None = None,
    environ: Mapping[str, str] | None = None,
) -> LogFormat:
    """Configure structlog and the stdlib root logger; returns the format chosen.

    Calling it again reconfigures (tests do); the service calls it once, first thing.
    """
    fmt = choose_format(cfg, stream, force_format, environ)
    level = _LEVELS[cfg.level]
    shared: list[Processor] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        structlog.processors.StackInfoRenderer(),
    ]
    renderer: Processor
    if fmt == "json":
        # Tracebacks become structured data: one JSON object per line, even for a crash.
        shared.append(structlog.processors.dict_tracebacks)
        renderer = structlog.processors.JSONRenderer()
    else:
        isatty = getattr(stream, "isatty", None)
        renderer = structlog.dev.ConsoleRenderer(colors=callable(isatty) and bool(isatty()))

    structlog.configure(
        processors=[*shared, renderer],
        wrapper_class=structlog.make_filtering_bound_logger(level),
        logger_factory=structlog.WriteLoggerFactory(file=stream),
        # Not cached: the service logs on change, not per frame, and an uncached logger
        # follows a later configure() or capture_logs() in tests.
        cache_logger_on_first_use=False,
    )

    handler = _SidestepHandler(stream)
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            foreign_pre_chain=[structlog.stdlib.add_logger_name, *shared],
            processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, renderer],
        )
    )
    root = logging.getLogger()
    for old in [h for h in root.handlers if isinstance(h, _SidestepHandler)]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    return fmt
