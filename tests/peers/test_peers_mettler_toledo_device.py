"""Peer test: janelia's `mettler-toledo-device` (an independent MT-SICS client) against our emulator.

It is a blocking pyserial client (`serial-interface`), so each session runs in a worker thread while
the emulator serves on the test's loop. It reads one line per command: a multi-line reply (`I0`)
leaves the rest in its input buffer, so `get_commands()` comes last in a session. Its constructor
sleeps 2 s for a balance's reset; the test sets that pause to 0. Pinned in the `test` extra.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest

pytest.importorskip("mettler_toledo_device", reason="peer test needs mettler-toledo-device (pinned in the test extra)")

from mettler_toledo_device import MettlerToledoDevice  # noqa: E402
from mettler_toledo_device.mettler_toledo_device import MettlerToledoError  # noqa: E402

from powderbot.drivers.balances.emulator import BalanceEmulator  # noqa: E402


class _Device(MettlerToledoDevice):  # type: ignore[misc]
    _RESET_DELAY = 0.0  # its 2 s wait for a balance's power-on reset: nothing to wait for here


@pytest.fixture
async def emulator() -> AsyncIterator[tuple[BalanceEmulator, str]]:
    emu = BalanceEmulator(
        "mtsics", mass_mg=1_234.5, settle_s=0.0, stable_wait_s=1.0, model="XS204", serial_number="B123456789",
        firmware="2.20", software_id="11671158C",
    )
    try:
        yield emu, await emu.start_pty()
    finally:
        await emu.close()


def _session(port: str, steps: list[Callable[[Any], Any]]) -> list[Any]:
    """Open janelia's device on `port`, run each step on it, close it: one result per step."""
    device = _Device(port=port)
    try:
        return [step(device) for step in steps]
    finally:
        device.close()


async def test_identification_as_a_user_reads_it(emulator: tuple[BalanceEmulator, str]) -> None:
    emu, port = emulator
    steps: list[Callable[[Any], Any]] = [
        lambda d: d.get_serial_number(),
        lambda d: d.get_balance_data(),
        lambda d: d.get_software_version(),
        lambda d: d.get_software_id(),
        lambda d: d.get_mtsics_level(),
        lambda d: d.get_commands(),  # the first line of I0 only (see the module doc)
    ]
    serial, data, version, software_id, level, first = await asyncio.to_thread(_session, port, steps)
    assert serial == "B123456789"
    assert data == ["XS204", "220.0000", "g"]
    assert version == ["2.20"]
    assert software_id == "11671158C"  # I5
    assert level[0] == "012"
    assert first == ["0", "I0"]
    assert emu.received == ["I4", "I2", "I3", "I5", "I1", "I0"]


async def test_weigh_and_zero(emulator: tuple[BalanceEmulator, str]) -> None:
    emu, port = emulator
    steps: list[Callable[[Any], Any]] = [
        lambda d: d.get_weight(),
        lambda d: d.get_weight_stable(),
        lambda d: d.zero(),  # ZI
        lambda d: d.get_weight(),
    ]
    before, stable, zero, after = await asyncio.to_thread(_session, port, steps)
    assert before == [1.2345, "g", "S"] and stable == [1.2345, "g"]
    assert zero == "S" and after == [0.0, "g", "S"]
    emu.mass_mg += 500.0
    emu.stable = False
    (dynamic,) = await asyncio.to_thread(_session, port, [lambda d: d.get_weight()])
    assert dynamic == [0.5, "g", "D"]
    (zeroed,) = await asyncio.to_thread(_session, port, [lambda d: d.zero()])
    assert zeroed == "D"  # ZI zeroes on a dynamic value and says so
    emu.stable = True
    (z_ok,) = await asyncio.to_thread(_session, port, [lambda d: d.zero_stable()])
    assert z_ok is True and emu.received[-1] == "Z"


async def test_errors_reach_the_client_as_the_reference_says(emulator: tuple[BalanceEmulator, str]) -> None:
    emu, port = emulator
    emu.mass_mg = 10_000.0  # 10 g: beyond ±2 % of 220 g from the power-on zero

    def zero_out_of_range(device: Any) -> str:
        with pytest.raises(MettlerToledoError, match="Upper limit of zero setting range exceeded"):
            device.zero()
        return "raised"

    def overload(device: Any) -> str:
        with pytest.raises(MettlerToledoError, match="overload"):
            device.get_weight()
        return "raised"

    assert await asyncio.to_thread(_session, port, [zero_out_of_range]) == ["raised"]
    (z_ok,) = await asyncio.to_thread(_session, port, [lambda d: d.zero_stable()])
    assert z_ok is False  # `Z +`: it reports False rather than raising
    emu.overload = True
    assert await asyncio.to_thread(_session, port, [overload]) == ["raised"]
