"""Every package folder is in the wheel (and so in the type check and the import contracts)."""

from __future__ import annotations

import tomllib

from tests import REPO

ROOT = REPO
ROOMS = ("controller", "statecharts", "models", "drivers")


def test_every_package_folder_is_packaged() -> None:
    """A subpackage missing from pyproject's list would vanish from the wheel and the type check."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        "powderbot." + init.parent.relative_to(ROOT).as_posix().replace("/", ".")
        for room in ROOMS
        for init in (ROOT / room).rglob("__init__.py")
    }
    assert found == listed
    assert all((ROOT / room / "py.typed").exists() for room in ROOMS)
