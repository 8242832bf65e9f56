"""The type check follows calls between the rooms: a wrong call into the package is an error.

With a plain editable install mypy could not resolve `powderbot.*` and typed every first-party
import as Any; the strict editable install (Makefile) links the modules where mypy finds them.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests import REPO

ROOT = REPO


def mypy_errors(tmp_path: Path, source: str) -> str:
    snippet = tmp_path / "snippet.py"
    snippet.write_text(source)
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "mypy",
            "--config-file",
            str(ROOT / "pyproject.toml"),
            "--follow-imports=silent",
            "--cache-dir",
            str(tmp_path / ".mypy_cache"),
            str(snippet),
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=240,
    )
    return result.stdout + result.stderr


def test_a_wrong_call_into_the_package_is_reported(tmp_path: Path) -> None:
    out = mypy_errors(
        tmp_path,
        "from powderbot.controller.scoop_loop import corrected\n"
        "from powderbot.drivers.lab.materials import builtin_library\n"
        "corrected(1, 2, 3)\n"
        "builtin_library().get(42)\n",
    )
    assert 'Argument 1 to "corrected" has incompatible type "int"; expected "ScoopParams"' in out
    assert 'Argument 1 to "get" of "MaterialLibrary" has incompatible type "int"; expected "str"' in out


def test_a_right_call_passes(tmp_path: Path) -> None:
    out = mypy_errors(
        tmp_path,
        "from powderbot.controller.lab.config import ScoopConfig\n"
        "from powderbot.controller.scoop_loop import ScoopParams, ScoopVerdict, corrected\n"
        "p: ScoopParams = corrected(ScoopParams(40.0, 15.0), ScoopVerdict.UNDER, ScoopConfig())\n",
    )
    assert "Success: no issues found" in out, out


def test_a_wrapped_device_is_typed_as_its_protocol_not_any(tmp_path: Path) -> None:
    """The forwarding bases type every protocol call; a driver's extras are not reachable by accident."""
    out = mypy_errors(
        tmp_path,
        "from powderbot.drivers.faults import FaultyArm, PlausibleScale\n"
        "async def f(arm: FaultyArm, scale: PlausibleScale) -> None:\n"
        "    arm.path_log\n"
        "    await scale.read_stable('10')\n",
    )
    assert '"FaultyArm" has no attribute "path_log"' in out, out
    assert 'Argument 1 to "read_stable" of "PlausibleScale" has incompatible type "str"' in out, out
