"""Errors of the controller's own making (configuration, jobs), as opposed to device errors."""

from __future__ import annotations

from pathlib import Path

from pydantic import ValidationError


class PowderbotError(Exception):
    """Base class for errors a user can act on."""


class ConfigError(PowderbotError):
    """A lab or materials file, or a command-line value, is wrong; the message says where and why."""


class JobRejected(PowderbotError):
    """A job was refused before anything moved (unknown material, impossible target).

    `field` names the request field at fault, so an API can point at it.
    """

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


def format_validation_error(path: Path | str, exc: ValidationError, prefix: str = "") -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"])
        field = f"{prefix}.{loc}" if prefix and loc else (prefix or loc)
        got = err.get("input")
        got_text = "" if isinstance(got, dict) else f" (got {got!r})"
        lines.append(f"{path}: field '{field}': {err['msg']}{got_text}")
    return "\n".join(lines)
