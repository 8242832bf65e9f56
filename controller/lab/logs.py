"""structlog, configured once: console rendering for the CLI, JSON lines for files and the daemon.

A JSON line carries a logged exception's traceback text (`exception`), so a daemon's log says what
failed and where, not only `"exc_info": true`; frames' local variables are never written (a token
could be one).
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import TextIO

import structlog

from powderbot.drivers.errors import ConfigError

_configured = False


def configure_logging(
    *, json: bool = False, level: str = "INFO", stream: TextIO | None = None, file: Path | None = None
) -> None:
    """Route structlog through stdlib logging so one call decides where events go and how they look."""
    global _configured
    file_handler = None if file is None else _open_log_file(file)  # a bad path fails before anything changes
    shared: list[structlog.typing.Processor] = [
        structlog.contextvars.merge_contextvars,
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
    ]
    structlog.configure(
        processors=[*shared, structlog.stdlib.ProcessorFormatter.wrap_for_formatter],
        logger_factory=structlog.stdlib.LoggerFactory(),
        wrapper_class=structlog.stdlib.BoundLogger,
        cache_logger_on_first_use=False,
    )
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    console = logging.StreamHandler(stream or sys.stderr)
    console.setFormatter(_json_formatter(shared) if json else _console_formatter(shared))
    root.addHandler(console)
    if file_handler is not None:
        file_handler.setFormatter(_json_formatter(shared))
        root.addHandler(file_handler)
    root.setLevel(level)
    for noisy in ("pymodbus", "asyncio", "matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    _configured = True


def _json_formatter(shared: list[structlog.typing.Processor]) -> logging.Formatter:
    """JSON lines; `format_exc_info` turns `exc_info` into the traceback's text before rendering."""
    return structlog.stdlib.ProcessorFormatter(
        processors=[
            structlog.stdlib.ProcessorFormatter.remove_processors_meta,
            structlog.processors.format_exc_info,
            structlog.processors.JSONRenderer(),
        ],
        foreign_pre_chain=shared,
    )


def _console_formatter(shared: list[structlog.typing.Processor]) -> logging.Formatter:
    return structlog.stdlib.ProcessorFormatter(
        processors=[
            structlog.stdlib.ProcessorFormatter.remove_processors_meta,
            # Plain tracebacks: rich's (the default when rich is installed) prints every frame's
            # locals, a token could be one, and rendering them takes most of a second.
            structlog.dev.ConsoleRenderer(colors=False, exception_formatter=structlog.dev.plain_traceback),
        ],
        foreign_pre_chain=shared,
    )


def _open_log_file(file: Path) -> logging.FileHandler:
    """The log file's handler, or a ConfigError naming the path (a directory, no permission, …)."""
    if file.is_dir():
        raise ConfigError(f"{file}: the log file is a directory")
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        return logging.FileHandler(file)
    except OSError as exc:
        raise ConfigError(f"{file}: cannot open the log file: {exc.strerror or exc}") from None


def get_logger(name: str) -> structlog.stdlib.BoundLogger:
    out: structlog.stdlib.BoundLogger = structlog.get_logger(name)
    return out
