"""argparse types and options the commands share: a bad value is a usage error (exit 2) naming it.

Checked here, before a command starts, a bad URL, port or token file is one line, not a traceback
from deep inside the first request or bind."""

from __future__ import annotations

import argparse
import math


def finite_float(text: str) -> float:
    """An argparse type: a finite number (no NaN, no infinity)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value


def seed_int(text: str) -> int:
    """An argparse type: a seed, 0 ≤ seed < 2**32."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= value < 2**32:
        raise argparse.ArgumentTypeError(f"a seed must be in [0, 2**32), got {value}")
    return value


def positive_int(text: str) -> int:
    """An argparse type: an integer ≥ 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def port_number(text: str) -> int:
    """An argparse type: a TCP port, 0 ≤ port ≤ 65535 (0: the system picks a free one)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"a port must be in [0, 65535], got {value}")
    return value


def daemon_url(text: str) -> str:
    """An argparse type: an http(s) URL with a host, checked before any request is made.

    urllib would otherwise fail deep inside the first request ("unknown url type") with a traceback."""
    import urllib.parse

    try:
        parts = urllib.parse.urlsplit(text)
        port = parts.port  # raises on a port that is not a number in range
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a daemon URL: {text!r}: {exc}") from None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise argparse.ArgumentTypeError(f"not a daemon URL: {text!r}: expected http(s)://HOST[:PORT]")
    if port == 0:
        raise argparse.ArgumentTypeError(f"not a daemon URL: {text!r}: port 0")
    return text


def token_file(text: str) -> str:
    """An argparse type: the bearer token read from a file (one line), so it is not in the process list."""
    from pathlib import Path

    path = Path(text)
    try:
        token = path.read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        raise argparse.ArgumentTypeError(f"{path}: token file not found") from None
    except IsADirectoryError:
        raise argparse.ArgumentTypeError(f"{path}: the token file is a directory") from None
    except UnicodeDecodeError:
        raise argparse.ArgumentTypeError(f"{path}: the token file is not UTF-8 text") from None
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{path}: cannot read the token file: {exc.strerror or exc}") from None
    if not token:
        raise argparse.ArgumentTypeError(f"{path}: the token file is empty")
    try:
        return bearer_token(token)
    except argparse.ArgumentTypeError as exc:
        raise argparse.ArgumentTypeError(f"{path}: {exc}") from None


def bearer_token(text: str) -> str:
    """An argparse type: a token that fits an HTTP header (printable ASCII, no spaces); never echoed."""
    if not text or not all(c.isascii() and c.isprintable() and not c.isspace() for c in text):
        raise argparse.ArgumentTypeError("a token must be printable ASCII without spaces (one line)")
    return text


def token_args(p: argparse.ArgumentParser, *, default: str | None, fallback: str) -> None:
    """`--token` or `--token-file` (one of them) into `args.token`; `default` when neither is given."""
    group = p.add_mutually_exclusive_group()
    group.add_argument(  # first: its default is the one argparse keeps (and checks, as a token)
        "--token",
        dest="token",
        type=bearer_token,
        default=default,
        metavar="TOKEN",
        help=f"bearer token (default: {fallback}); visible to other users in the process list "
        "(/proc/PID/cmdline): prefer --token-file or POWDERBOT_TOKEN",
    )
    group.add_argument(
        "--token-file",
        dest="token",
        type=token_file,
        metavar="PATH",
        help="read the bearer token from this file (one line; keep it readable by you only)",
    )
