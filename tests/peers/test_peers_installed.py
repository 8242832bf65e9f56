"""Every third-party peer pinned in the `test` extra is installed at its pin, so no peer test skips.

The peer tests skip (naming the package) in a venv made without the extra; this one fails there
instead, so a CI or `make test` run cannot go green with peers silently left out.
"""

from __future__ import annotations

import importlib.metadata
import re
import tomllib

import pytest

from tests import REPO

PYPROJECT = REPO / "pyproject.toml"
PEERS = (
    "pylabrobot", "pin", "sartorius", "pyrobotiqgripper", "robotiq2f", "mt-sics-emulator", "mettler-toledo-device",
    "serial-interface", "openapi-spec-validator", "openapi-python-client",
)


def _pins() -> dict[str, str]:
    extra = tomllib.loads(PYPROJECT.read_text())["project"]["optional-dependencies"]["test"]
    pins = {}
    for requirement in extra:
        match = re.fullmatch(r"([A-Za-z0-9_.\-]+)(?:\[[^\]]*\])?==([^;\s]+)", requirement)
        if match:
            pins[match.group(1).lower()] = match.group(2)
    return pins


@pytest.mark.parametrize("peer", PEERS)
def test_each_peer_is_pinned_and_installed_at_its_pin(peer: str) -> None:
    pins = _pins()
    assert peer in pins, f"{peer} is not pinned (==) in the test extra"
    assert importlib.metadata.version(peer) == pins[peer], f"{peer} installed is not the pinned {pins[peer]}"
