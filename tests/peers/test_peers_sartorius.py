"""Peer test: numat `sartorius` (an independent SBI client) against our SBI emulator.

It sends `ESC P`, `ESC x1_` and `ESC T` without CR LF, as the Sartorius manual allows, and reads
22-character lines. Its serial client blocks, so it runs in a worker thread with its own event
loop while the emulator serves on the test's loop. Pinned in the `test` extra.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Any

import pytest

pytest.importorskip("sartorius", reason="peer test needs numat sartorius (pinned in the test extra)")

from sartorius.driver import Scale  # noqa: E402

from powderbot.drivers.balances.emulator import BalanceEmulator  # noqa: E402


@pytest.fixture
async def emulator() -> AsyncIterator[tuple[BalanceEmulator, str]]:
    emu = BalanceEmulator("sbi", mass_mg=123_560.0, settle_s=0.0, model="ENTRIS224I-1S", serial_number="0037454321")
    try:
        yield emu, await emu.start_pty()
    finally:
        await emu.close()


def _session(port: str, steps: list[str]) -> list[Any]:
    """Run numat's client on its own loop (it blocks on serial reads): one result per step."""

    async def go() -> list[Any]:
        scale = Scale(port, parity="N", timeout=0.5)
        try:
            results: list[Any] = []
            for step in steps:
                results.append(await getattr(scale, step)())
            return results
        finally:
            scale.hw.close()

    return asyncio.run(go())


async def test_reading_info_and_zero(emulator: tuple[BalanceEmulator, str]) -> None:
    emu, port = emulator
    reading, info = await asyncio.to_thread(_session, port, ["get", "get_info"])
    assert reading == {"mass": 123.56, "units": "g", "stable": True, "measurement": "net"}
    assert info == {"model": "ENTRIS224I-1S", "serial": "0037454321", "software": "01-02-03"}
    await asyncio.to_thread(_session, port, ["zero"])
    assert emu.received[-1] == "T"
    emu.mass_mg += 1.5
    (after,) = await asyncio.to_thread(_session, port, ["get"])
    assert after["mass"] == pytest.approx(0.002) and after["stable"]


async def test_unstable_lines_have_a_blank_unit(emulator: tuple[BalanceEmulator, str]) -> None:
    emu, port = emulator
    emu.stable = False
    (reading,) = await asyncio.to_thread(_session, port, ["get"])
    assert (reading["mass"], reading["stable"]) == (123.56, False)
    assert emu.received == ["P"]  # sent as bare `ESC P`, no CR LF
