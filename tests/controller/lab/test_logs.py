"""JSON logs (the daemon's) carry a logged exception's traceback text, not only `"exc_info": true`."""

from __future__ import annotations

import io
import json
import logging
from pathlib import Path

import pytest
import structlog

from powderbot.controller.lab.logs import configure_logging
from powderbot.drivers.errors import ConfigError

pytestmark = pytest.mark.usefixtures("restore_logging")


def _fail_deep_inside() -> None:
    raise ZeroDivisionError("the scale divided by zero")


def _lines(text: str) -> list[dict[str, object]]:
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def test_a_logged_exception_carries_its_traceback_in_the_json_line(tmp_path: Path) -> None:
    stream, file = io.StringIO(), tmp_path / "daemon.jsonl"
    configure_logging(json=True, level="INFO", stream=stream, file=file)
    secret = "do-not-log-this-token-0123456789"  # a frame's local: must not reach the log
    try:
        _fail_deep_inside()
    except ZeroDivisionError:
        structlog.get_logger("powderbot.test").exception("job_crashed", job_id="j-1", length=len(secret))
    logging.shutdown()
    for text in (stream.getvalue(), file.read_text()):
        [line] = _lines(text)
        assert line["event"] == "job_crashed" and line["job_id"] == "j-1"
        exception = str(line["exception"])
        assert exception.startswith("Traceback (most recent call last):")
        assert "_fail_deep_inside" in exception and "ZeroDivisionError: the scale divided by zero" in exception
        assert "exc_info" not in line and secret not in text


def test_a_stdlib_logger_exception_carries_its_traceback_too() -> None:
    stream = io.StringIO()
    configure_logging(json=True, level="INFO", stream=stream)
    try:
        raise ValueError("aiohttp handler blew up")
    except ValueError:
        logging.getLogger("aiohttp.server").exception("Error handling request")
    [line] = _lines(stream.getvalue())
    assert "ValueError: aiohttp handler blew up" in str(line["exception"])


def test_an_event_without_an_exception_has_no_exception_field() -> None:
    stream = io.StringIO()
    configure_logging(json=True, level="INFO", stream=stream)
    structlog.get_logger("powderbot.test").warning("job_slow", job_id="j-2")
    [line] = _lines(stream.getvalue())
    assert "exception" not in line and line["level"] == "warning"


def test_a_log_file_that_is_a_directory_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="the log file is a directory"):
        configure_logging(json=True, file=tmp_path)
