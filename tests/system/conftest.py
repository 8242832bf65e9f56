"""Fixtures of the whole-system tests: an HTTP session for talking to daemon subprocesses."""

from __future__ import annotations

from collections.abc import AsyncIterator

import aiohttp
import pytest

from tests.lab_processes import WAIT_S


@pytest.fixture
async def http() -> AsyncIterator[aiohttp.ClientSession]:
    """An aiohttp session whose requests give up only after the hang guard."""
    async with aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=WAIT_S)) as session:
        yield session
