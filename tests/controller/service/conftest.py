"""Fixtures of the service's tests: a started daemon on a bench of fakes (tests/controller/service/bay.py)."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import pytest

from tests.controller.service.bay import Bay, bay_daemon


@pytest.fixture
async def bay(monkeypatch: pytest.MonkeyPatch) -> AsyncIterator[Bay]:
    """A started daemon on fake devices and an in-memory store; stopped even when the test fails."""
    bay = bay_daemon(monkeypatch)
    daemon, store = bay.daemon, bay.store
    real_keep = daemon.stock.keep if daemon.stock is not None else None

    def keep(world: Any) -> None:
        bay.settle_worlds()
        assert real_keep is not None
        real_keep(world)

    if daemon.stock is not None:
        monkeypatch.setattr(daemon.stock, "keep", keep)
    await daemon.start()
    try:
        yield bay
    finally:
        await asyncio.wait_for(daemon.stop(), 3600)  # simulated seconds: a stuck job fails the test, not the run
        store.close()
