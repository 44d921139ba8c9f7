"""structlog configuration: JSON under systemd, console on a TTY, contextvars, level filter."""

from __future__ import annotations

import io
import json
import logging
from collections.abc import Iterator
from datetime import datetime

import pytest
import structlog
from structlog.testing import capture_logs

from service.config import LoggingConfig
from service.logs import choose_format, configure_logging


class TtyStream(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture(autouse=True)
def _reset_logging() -> Iterator[None]:
    yield
    structlog.contextvars.clear_contextvars()
    structlog.reset_defaults()
    root = logging.getLogger()
    for handler in list(root.handlers):
        if type(handler).__name__ == "_SidestepHandler":
            root.removeHandler(handler)


def lines(stream: io.StringIO) -> list[dict[str, object]]:
    return [json.loads(line) for line in stream.getvalue().splitlines()]


def test_json_lines_carry_context_and_iso_time() -> None:
    """A JSON line has event, level, an ISO timestamp and the bound frame_id and state."""
    stream = io.StringIO()
    configure_logging(LoggingConfig(), stream=stream, force_format="json")
    structlog.contextvars.bind_contextvars(frame_id=42, state="AVOID")
    structlog.get_logger("t").info("state changed", old="CRUISE", new="AVOID")
    (record,) = lines(stream)
    assert record["event"] == "state changed"
    assert record["level"] == "info"
    assert (record["frame_id"], record["state"], record["old"]) == (42, "AVOID", "CRUISE")
    assert datetime.fromisoformat(str(record["timestamp"])).tzinfo is not None


def test_level_filter_drops_debug() -> None:
    """At level info, debug lines are not written; warnings are."""
    stream = io.StringIO()
    configure_logging(LoggingConfig(level="info"), stream=stream, force_format="json")
    log = structlog.get_logger("t")
    log.debug("per frame noise")
    log.warning("camera lost")
    assert [r["event"] for r in lines(stream)] == ["camera lost"]


def test_stdlib_records_use_the_same_renderer() -> None:
    """A stdlib logger (aiohttp, mavsdk) comes out as the same JSON."""
    stream = io.StringIO()
    configure_logging(LoggingConfig(), stream=stream, force_format="json")
    logging.getLogger("aiohttp.server").warning("bad request from %s", "127.0.0.1")
    (record,) = lines(stream)
    assert record["event"] == "bad request from 127.0.0.1"
    assert record["logger"] == "aiohttp.server"


def test_configuring_twice_does_not_duplicate_lines() -> None:
    """Reconfiguring replaces our stdlib handler instead of adding another."""
    stream = io.StringIO()
    configure_logging(LoggingConfig(), stream=stream, force_format="json")
    configure_logging(LoggingConfig(), stream=stream, force_format="json")
    logging.getLogger("x").warning("once")
    assert len(lines(stream)) == 1


def test_console_on_a_tty() -> None:
    """Auto picks the console renderer on a TTY, outside systemd."""
    stream = TtyStream()
    assert configure_logging(LoggingConfig(), stream=stream, environ={}) == "console"
    structlog.get_logger("t").info("hello", frame_id=1)
    text = stream.getvalue()
    assert "hello" in text
    assert not text.lstrip().startswith("{")


@pytest.mark.parametrize(
    ("tty", "environ", "expected"),
    [
        (True, {}, "console"),
        (True, {"JOURNAL_STREAM": "8:12345"}, "json"),
        (False, {}, "json"),
    ],
)
def test_auto_format(tty: bool, environ: dict[str, str], expected: str) -> None:
    """JSON when JOURNAL_STREAM is set or the stream is not a TTY."""
    stream = TtyStream() if tty else io.StringIO()
    assert choose_format(LoggingConfig(), stream, environ=environ) == expected


def test_config_format_overrides_auto() -> None:
    """An explicit format in the config wins over the TTY check."""
    assert choose_format(LoggingConfig(format="json"), TtyStream(), environ={}) == "json"
    with pytest.raises(ValueError, match="unknown log format"):
        choose_format(LoggingConfig(), io.StringIO(), force_format="xml")


def test_capture_logs_sees_events() -> None:
    """Tests can assert on events with capture_logs after configure_logging."""
    configure_logging(LoggingConfig(), stream=io.StringIO(), force_format="json")
    log = structlog.get_logger("t")
    with capture_logs() as logs:
        log.info("command sent", kind="hold")
    assert logs == [{"event": "command sent", "kind": "hold", "log_level": "info"}]
