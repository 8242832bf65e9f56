"""The options many commands share, each defined once as a parent parser, and bounded number types.

`--lab`, `--materials`, `--seed` and `--json` are each one definition here with one validation:
a lab or materials file is read and validated when the command line is parsed, so a bad file is
one line and exit 2 before anything is built, connected or moved. The command then loads the same
file again (a few milliseconds) with the same loader.

`number(lo, hi)` and `integer(lo, hi)` are argparse types for every other numeric option: a value
outside its physical range is refused as the parser refuses any bad usage.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from powderbot.controller.cli.arg_types import seed_int

if TYPE_CHECKING:
    from pydantic import BaseModel


def lab_file(text: str) -> Path:
    """An argparse type: a lab file that loads and validates (every section, every bound)."""
    from powderbot.controller.lab.config import load_lab
    from powderbot.drivers.errors import ConfigError

    path = Path(text)
    try:
        load_lab(path)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(_one_line(str(exc))) from None
    return path


def materials_file(text: str) -> Path:
    """An argparse type: a TOML of [[material]] tables that loads, and adds to the built-in library."""
    from powderbot.drivers.errors import ConfigError
    from powderbot.drivers.lab.materials import library_with

    path = Path(text)
    try:
        library_with(path)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(_one_line(str(exc))) from None
    return path


def output_file(text: str) -> Path:
    """An argparse type: a file to write (not a directory, not under a file), created with its parents."""
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a directory: give a file name")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise argparse.ArgumentTypeError(f"{path}: {parent} is a file, not a folder")
            break
    return path


def input_file(text: str) -> Path:
    """An argparse type: a file that exists and is a file."""
    path = Path(text)
    if not path.exists():
        raise argparse.ArgumentTypeError(f"{path}: no such file")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{path} is a directory, not a file")
    return path


def _one_line(message: str) -> str:
    return "; ".join(part.strip() for part in message.splitlines() if part.strip())


def lab_parent(help: str = "lab file (default: the simulated lab)") -> argparse.ArgumentParser:
    """`--lab FILE`, validated when parsed."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--lab", type=lab_file, default=None, metavar="FILE", help=help)
    return parent


def materials_parent(help: str = "TOML file with extra [[material]] tables") -> argparse.ArgumentParser:
    """`--materials FILE`, validated when parsed."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--materials", type=materials_file, default=None, metavar="FILE", help=help)
    return parent


def seed_parent(default: int | None = 0, help: str = "random seed") -> argparse.ArgumentParser:
    """`--seed N`, 0 ≤ N < 2**32."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--seed", type=seed_int, default=default, metavar="N", help=help)
    return parent


def json_parent(help: str = "print one JSON object (for machines) instead of text") -> argparse.ArgumentParser:
    """`--json`: machine output; without it every command prints for a person."""
    parent = argparse.ArgumentParser(add_help=False)
    parent.add_argument("--json", action="store_true", help=help)
    return parent


def number(
    lo: float | None = None, hi: float | None = None, *, lo_open: bool = False, hi_open: bool = False
) -> Callable[[str], float]:
    """An argparse type: a finite number within [lo, hi] (an open end with `lo_open`/`hi_open`)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        _check_range(value, text, lo, hi, lo_open, hi_open)
        return value

    parse.__name__ = "number"
    return parse


def integer(lo: int | None = None, hi: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer within [lo, hi]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        _check_range(value, text, lo, hi, False, False)
        return value

    parse.__name__ = "integer"
    return parse


def _check_range(
    value: float, text: str, lo: float | None, hi: float | None, lo_open: bool, hi_open: bool
) -> None:
    below = lo is not None and (value <= lo if lo_open else value < lo)
    above = hi is not None and (value >= hi if hi_open else value > hi)
    if below or above:
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        span = f"{left}{'-inf' if lo is None else f'{lo:g}'}, {'inf' if hi is None else f'{hi:g}'}{right}"
        raise argparse.ArgumentTypeError(f"must be in {span}, got {text}")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default shown, once: not for flags, nor where the help already names it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            action.default in (None, False, argparse.SUPPRESS)
            or "%(default)" in text
            or "default" in text.lower()
            or not action.option_strings
        ):
            return text
        return f"{text} (default: %(default)s)" if text else "(default: %(default)s)"


def finish(parser: argparse.ArgumentParser) -> None:
    """Give every command below `parser` the shared formatter and a description (its help line)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {choice.dest: choice.help for choice in action._choices_actions}
            for name, sub in action.choices.items():
                sub.formatter_class = HelpFormatter
                if not sub.description:
                    text = helps.get(name)
                    sub.description = f"{text[0].upper()}{text[1:]}." if text else None
                for option in sub._actions:  # an option with a default but no help still shows it
                    if option.help is None and option.option_strings and option.default not in (None, False):
                        option.help = "(default: %(default)s)"
                finish(sub)


def use(parser: argparse.ArgumentParser, *parents: argparse.ArgumentParser) -> None:
    """Add the shared options of `parents` to `parser` where it stands (as `parents=` would, at the end)."""
    for parent in parents:
        parser._add_container_actions(parent)


_LAB_MODELS = {  # the lab file's sections that CLI options mirror, imported only when an option is parsed
    "SimConfig": "powderbot.drivers.lab.geometry",
    "SimCameraSettings": "powderbot.drivers.settings",
    "DispenseConfig": "powderbot.controller.lab.config",
    "ScoopConfig": "powderbot.controller.lab.config",
    "FillConfig": "powderbot.controller.lab.config",
}


def schema_bounds(model: type[BaseModel], field: str) -> tuple[float | None, float | None, bool, bool]:
    """(lo, hi, lo_open, hi_open) of a numeric field as its pydantic `Field` bounds it."""
    import annotated_types as at

    lo = hi = None
    lo_open = hi_open = False
    for bound in model.model_fields[field].metadata:
        if isinstance(bound, at.Gt):
            lo, lo_open = float(bound.gt), True  # type: ignore[arg-type]
        elif isinstance(bound, at.Ge):
            lo, lo_open = float(bound.ge), False  # type: ignore[arg-type]
        elif isinstance(bound, at.Lt):
            hi, hi_open = float(bound.lt), True  # type: ignore[arg-type]
        elif isinstance(bound, at.Le):
            hi, hi_open = float(bound.le), False  # type: ignore[arg-type]
    return lo, hi, lo_open, hi_open


def from_schema(model: str, field: str) -> Callable[[str], float]:
    """An argparse type bounded as the lab file's `model.field` is: one range, defined in the schema."""
    import importlib

    if model not in _LAB_MODELS:
        raise KeyError(f"unknown lab model {model!r}")

    def parse(text: str) -> float:
        cls = getattr(importlib.import_module(_LAB_MODELS[model]), model)
        lo, hi, lo_open, hi_open = schema_bounds(cls, field)
        return number(lo, hi, lo_open=lo_open, hi_open=hi_open)(text)

    parse.__name__ = "number"
    return parse
