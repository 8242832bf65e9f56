"""Shared fixtures. Tests marked `simtime` run on a FastForwardLoop: robot time costs no wall time."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Mapping

import pytest

from powderbot.drivers.clock import FastForwardLoop


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "simtime: run on simulated time (drivers.clock.FastForwardLoop)")


def pytest_asyncio_loop_factories(
    config: pytest.Config, item: pytest.Item
) -> Mapping[str, Callable[[], asyncio.AbstractEventLoop]]:
    if item.get_closest_marker("simtime"):
        return {"simtime": FastForwardLoop}
    return {"asyncio": asyncio.SelectorEventLoop}
