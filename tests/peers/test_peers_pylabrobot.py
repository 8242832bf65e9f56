"""Peer test: PyLabRobot's Mettler Toledo backend (independent MT-SICS client) against our emulator.

The backend is third-party code written from the MT-SICS reference, so where it and our emulator
agree the emulator does not merely agree with our own driver. PyLabRobot is pinned in the `test`
extra; the skip below only fires in a venv installed without it.
"""

from __future__ import annotations

from collections.abc import AsyncIterator

import pytest

pytest.importorskip("pylabrobot", reason="peer test needs pylabrobot (pinned in the test extra)")

from pylabrobot.scales.mettler_toledo_backend import (  # type: ignore[import-untyped]  # noqa: E402
    MettlerToledoError,
    MettlerToledoWXS205SDUBackend,
)

from powderbot.drivers.balances.emulator import BalanceEmulator  # noqa: E402


@pytest.fixture
async def emulator() -> AsyncIterator[BalanceEmulator]:
    emu = BalanceEmulator("mtsics", mass_mg=12_345.6, settle_s=0.05, stable_wait_s=1.0, serial_number="B021002593")
    try:
        yield emu
    finally:
        await emu.close()


@pytest.fixture
async def backend(emulator: BalanceEmulator) -> AsyncIterator[MettlerToledoWXS205SDUBackend]:
    port = await emulator.start_pty()
    plr = MettlerToledoWXS205SDUBackend(port=port)
    plr.io.timeout = 0.2  # its readline timeout; our emulator answers well within it
    await plr.setup()
    try:
        yield plr
    finally:
        await plr.stop()


async def test_setup_sets_grams_and_reads_the_serial_number(
    backend: MettlerToledoWXS205SDUBackend, emulator: BalanceEmulator
) -> None:
    assert backend.serial_number == "B021002593"
    assert emulator.received[:2] == ["M21 0 0", "I4"]
    assert emulator.unit == "g"


async def test_read_tare_and_zero_in_grams(backend: MettlerToledoWXS205SDUBackend, emulator: BalanceEmulator) -> None:
    assert await backend.read_weight() == pytest.approx(12.3456)  # S: stable weight
    assert await backend.read_weight(timeout=0) == pytest.approx(12.3456)  # SI
    await backend.tare()
    assert await backend.request_tare_weight() == pytest.approx(12.3456)  # TA
    emulator.mass_mg += 250.0
    assert await backend.read_weight() == pytest.approx(0.25)
    await backend.clear_tare()  # TAC
    assert await backend.read_weight(timeout=0) == pytest.approx(12.5956)
    emulator.mass_mg = 1.5  # within the zero range (2 % of 220 g)
    await backend.zero()  # Z
    assert await backend.read_weight() == pytest.approx(0.0)
    await backend.zero(timeout=0)  # ZI
    await backend.tare(timeout=0)  # TI
    assert await backend.set_display_text("dosing") and emulator.display_text == "dosing"
    await backend.set_weight_display()
    assert emulator.display_text is None


async def test_a_balance_set_to_mg_is_switched_to_grams_by_setup() -> None:
    emu = BalanceEmulator("mtsics", mass_mg=250.3, unit="mg", settle_s=0.0)
    try:
        port = await emu.start_pty()
        plr = MettlerToledoWXS205SDUBackend(port=port)
        plr.io.timeout = 0.2
        before = (await _raw(plr, port, "SI"))
        await plr.setup()
        try:
            assert before == ["S", "S", "250.3", "mg"]
            assert await plr.read_weight() == pytest.approx(0.2503)
        finally:
            await plr.stop()
    finally:
        await emu.close()


async def _raw(plr: MettlerToledoWXS205SDUBackend, port: str, command: str) -> list[str]:
    """One command through PyLabRobot's own I/O before its setup() changes the unit."""
    await plr.io.setup()
    try:
        lines: list[str] = await plr.send_command(command)
        return lines
    finally:
        await plr.io.stop()


async def test_overload_and_zero_range_reach_the_client_as_the_reference_says(
    backend: MettlerToledoWXS205SDUBackend, emulator: BalanceEmulator
) -> None:
    with pytest.raises(MettlerToledoError, match="Balance in overload range"):
        await backend.zero()  # 12.3 g on the pan is beyond ±2 % of 220 g: `Z +`
    emulator.overload = True
    with pytest.raises(MettlerToledoError, match="Balance in overload range"):
        await backend.tare()  # `T +`
    with pytest.raises(MettlerToledoError, match="overload"):
        await backend.read_weight(timeout=0)  # `S +`


async def test_timed_read_tare_and_zero(backend: MettlerToledoWXS205SDUBackend, emulator: BalanceEmulator) -> None:
    """`read_weight(timeout=2)` sends `SC 2000`, `tare(timeout=2)` `TC 2000`, `zero(timeout=2)` `ZC 2000`."""
    assert await backend.read_weight(timeout=2) == pytest.approx(12.3456)  # stable: `SC S`
    emulator.stable = False
    emulator.mass_mg = 12_400.0
    assert await backend.read_weight(timeout=0.05) == pytest.approx(12.4)  # dynamic after the timeout: `SC D`
    assert await backend.tare(timeout=0.05) == ["TC", "D", "12.4000", "g"]
    assert emulator.tare_mg == pytest.approx(12_400.0)
    emulator.stable, emulator.mass_mg = True, 1.0
    assert await backend.zero(timeout=2) == ["ZC", "A"]
    assert await backend.read_weight(timeout=2) == pytest.approx(0.0)
    assert emulator.received[-5:] == ["SC 2000", "SC 50", "TC 50", "ZC 2000", "SC 2000"]
