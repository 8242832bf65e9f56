"""Our balance drivers as PyLabRobot ScaleBackends, driven through PyLabRobot's own `Scale` frontend.

Each test runs the whole stack: `pylabrobot.scales.Scale` → `PowderbotScaleBackend` → our driver
(SBI, Fisherbrand/Ohaus or MT-SICS) → a pty → our emulator. The emulator holds the mass in mg; the
frontend must see grams.
"""

from __future__ import annotations

import json
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import pytest

pytest.importorskip("pylabrobot", reason="needs pylabrobot (pinned in the test extra)")

from pylabrobot.scales.scale import Scale as PlrScale  # type: ignore[import-untyped]  # noqa: E402
from pylabrobot.scales.scale_backend import ScaleBackend  # type: ignore[import-untyped]  # noqa: E402

from powderbot.controller.service.integrations.plr_scales import PowderbotScaleBackend, plr_scale  # noqa: E402
from powderbot.drivers.balances import BalanceProtocol
from powderbot.drivers.balances.emulator import BalanceEmulator  # noqa: E402
from powderbot.drivers.balances.fisherbrand import FisherbrandScale  # noqa: E402
from powderbot.drivers.balances.mettler import MettlerScale  # noqa: E402
from powderbot.drivers.balances.sartorius import SartoriusScale  # noqa: E402
from powderbot.drivers.balances.serial_balance import SerialBalance  # noqa: E402
from powderbot.drivers.clock import ScaledClock  # noqa: E402
from powderbot.drivers.errors import DeviceTimeout, ScaleOverload  # noqa: E402
from powderbot.drivers.settings import FisherbrandSettings, MtSicsSettings, SartoriusSbiSettings  # noqa: E402

SPEEDUP = 20.0  # robot seconds per wall second, as in test_balance_drivers.py
DRIVERS: dict[BalanceProtocol, tuple[type[SerialBalance], Any, str]] = {
    "sbi": (SartoriusScale, SartoriusSbiSettings, "sartorius-sbi"),
    "ohaus": (FisherbrandScale, FisherbrandSettings, "fisherbrand"),
    "mtsics": (MettlerScale, MtSicsSettings, "mt-sics"),
}
TARE = {"sbi": "U", "ohaus": "T", "mtsics": "T"}
ZERO = {"sbi": "V", "ohaus": "Z", "mtsics": "Z"}
ALL = pytest.mark.parametrize("protocol", list(DRIVERS))

Cell = tuple[BalanceEmulator, Any]  # the emulator and a set-up PyLabRobot Scale over our driver
Rig = Callable[..., Awaitable[Cell]]


@pytest.fixture
async def rig() -> AsyncIterator[Rig]:
    """Factory: an emulator on a pty, our driver on it, PyLabRobot's Scale over the driver.
    The backend's default timeout (600 robot s: 30 s of wall time) only guards against a hang: a
    reading that settles in 0.3 robot s must not fail because a loaded machine took 0.5 s of wall.

    Everything made is stopped afterwards, whether the test passed, failed or never got as far.
    """
    clock = ScaledClock(SPEEDUP)
    emulators: list[BalanceEmulator] = []
    frontends: list[Any] = []

    async def make(
        protocol: BalanceProtocol, *, timeout_s: float = 600.0, settings: Any = None, **emulator: Any
    ) -> Cell:
        emu = BalanceEmulator(protocol, clock=clock, print_interval_s=0.05, settle_s=0.3, **emulator)
        emulators.append(emu)
        port = await emu.start_pty()
        driver_cls, settings_cls, driver = DRIVERS[protocol]
        options = {"parity": "N", "poll_interval_s": 0.05, "reconnect_delay_s": 0.05, **(settings or {})}
        scale = driver_cls(settings_cls(driver=driver, port=port, **options), clock)
        frontend = plr_scale(scale, name=f"balance-{protocol}", size_mm=(200.0, 300.0, 90.0), timeout_s=timeout_s)
        await frontend.setup()
        frontends.append(frontend)
        return emu, frontend

    try:
        yield make
    finally:
        for frontend in frontends:
            if frontend.setup_finished:
                await frontend.stop()
        for emu in emulators:
            await emu.close()


@ALL
async def test_the_frontend_is_pylabrobots_scale_over_our_backend(rig: Rig, protocol: BalanceProtocol) -> None:
    _, scale = await rig(protocol)
    assert isinstance(scale, PlrScale) and scale.setup_finished
    assert isinstance(scale.backend, PowderbotScaleBackend) and isinstance(scale.backend, ScaleBackend)
    assert scale.name == f"balance-{protocol}"
    record = scale.backend.serialize()
    assert record["type"] == "PowderbotScaleBackend" and record["timeout_s"] == 600.0  # the rig's
    assert record["scale"]["name"] == DRIVERS[protocol][2]
    assert record["scale"]["settings"]["driver"] == DRIVERS[protocol][2]


@ALL
async def test_serialize_then_deserialize_rebuilds_a_working_scale(rig: Rig, protocol: BalanceProtocol) -> None:
    """PyLabRobot's own round trip of a backend: `serialize()` → `ScaleBackend.deserialize` → setup → read.

    (PyLabRobot 0.2.2's `Scale` frontend serializes as a Resource, without its backend, so the
    backend's record is the one that carries the device.)
    """
    emu, scale = await rig(protocol, mass_mg=1_234.0)
    assert "backend" not in scale.serialize()  # theirs, as said above: pins the reason for this path
    record = json.loads(json.dumps(scale.backend.serialize()))  # as it would be saved to a file
    copy = PlrScale(name="copy", size_x=1, size_y=1, size_z=1, backend=ScaleBackend.deserialize(record))
    assert isinstance(copy.backend, PowderbotScaleBackend) and copy.backend.scale is not scale.backend.scale
    assert type(copy.backend.scale) is DRIVERS[protocol][0]
    assert copy.backend.scale.settings == scale.backend.scale.settings
    await scale.stop()  # one client on the port at a time
    await copy.setup()
    try:
        assert await copy.read_weight() == pytest.approx(1.234)
    finally:
        await copy.stop()


def test_a_record_without_serial_settings_is_refused_in_one_line() -> None:
    with pytest.raises(ValueError, match="'sim-scale': its record has no serial settings"):
        PowderbotScaleBackend.deserialize({"type": "PowderbotScaleBackend", "scale": {"name": "sim-scale"}})
    with pytest.raises(ValueError, match="bad settings in its record"):
        PowderbotScaleBackend({"name": "x", "settings": {"driver": "mt-sics", "baudrate": "fast"}})


@ALL
async def test_read_weight_is_in_grams(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=12_345.0)
    assert await scale.read_weight() == pytest.approx(12.345, abs=1e-9)
    assert scale.backend.last_reading.mass_mg == 12_345.0 and scale.backend.last_reading.stable
    emu.mass_mg = 7.0
    assert await scale.read_weight(timeout=0) == pytest.approx(0.007, abs=1e-9)


@ALL
async def test_tare_then_added_powder_reads_in_grams(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=20_000.0)  # an empty 20 g vial
    await scale.tare()
    assert TARE[protocol] in emu.received
    assert scale.backend.last_reading.stable and scale.backend.last_reading.mass_mg == 0.0
    assert await scale.read_weight() == 0.0
    emu.mass_mg += 250.0  # 250 mg of powder
    assert await scale.read_weight() == pytest.approx(0.25, abs=1e-9)


@ALL
async def test_zero_clears_a_small_offset(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=3.0)
    assert await scale.read_weight() == pytest.approx(0.003, abs=1e-9)
    await scale.zero()
    assert ZERO[protocol] in emu.received
    assert await scale.read_weight() == 0.0
    emu.mass_mg += 1_500.0
    assert await scale.read_weight() == pytest.approx(1.5, abs=1e-9)


@ALL
async def test_read_weight_timeouts_follow_pylabrobots_meaning(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=500.0, timeout_s=1.0)
    emu.stable = False
    assert await scale.read_weight(timeout=0) == pytest.approx(0.5, abs=1e-9)  # immediate, unstable
    assert scale.backend.last_reading.stable is False
    # A number: stable within that long, else the reading at that moment (MT-SICS `SC`).
    assert await scale.read_weight(timeout=0.5) == pytest.approx(0.5, abs=1e-9)
    assert scale.backend.last_reading.stable is False
    with pytest.raises(DeviceTimeout, match="no stable reading within 1 s"):  # "stable": the backend's timeout_s
        await scale.read_weight()


@ALL
async def test_tare_and_zero_take_a_timeout_but_refuse_an_immediate_one(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=2_000.0)
    await scale.tare(timeout=600.0)  # a hang guard (30 s of wall time), not a verdict
    assert await scale.read_weight(timeout=0) == 0.0
    with pytest.raises(ValueError, match="cannot tare without waiting"):
        await scale.tare(timeout=0)
    with pytest.raises(ValueError, match="cannot zero without waiting"):
        await scale.zero(timeout=0)
    with pytest.raises(ValueError, match=">= 0"):
        await scale.read_weight(timeout=-1)
    with pytest.raises(TypeError, match="'stable'"):
        await scale.read_weight(timeout="soon")


@ALL
async def test_our_errors_reach_the_pylabrobot_caller(rig: Rig, protocol: BalanceProtocol) -> None:
    emu, scale = await rig(protocol, mass_mg=100.0)
    emu.overload = True
    with pytest.raises(ScaleOverload) as info:
        await scale.read_weight()
    assert info.value.device == DRIVERS[protocol][2]


@pytest.mark.parametrize(("protocol", "settings"), [("sbi", {"display_unit": "mg"}), ("mtsics", {})])
async def test_a_balance_displaying_mg_still_reads_grams(
    rig: Rig, protocol: BalanceProtocol, settings: dict[str, Any]
) -> None:
    emu, scale = await rig(protocol, mass_mg=15_250.0, unit="mg", decimals=1, settings=settings)
    assert await scale.read_weight() == pytest.approx(15.25, abs=1e-9)


async def test_stop_closes_the_driver_and_setup_reconnects(rig: Rig) -> None:
    emu, scale = await rig("mtsics", mass_mg=42.0)
    await scale.stop()
    assert not scale.setup_finished
    with pytest.raises(RuntimeError, match="setup has not finished"):
        await scale.stop()
    await scale.setup()
    assert await scale.read_weight() == pytest.approx(0.042, abs=1e-9)


async def test_an_externally_owned_driver_is_left_connected(rig: Rig) -> None:
    emu, owned = await rig("ohaus", mass_mg=42.0)
    driver = owned.backend.scale
    borrowed = PlrScale(
        name="borrowed",
        size_x=0,
        size_y=0,
        size_z=0,
        backend=PowderbotScaleBackend(driver, manage_connection=False),
    )
    await borrowed.setup()
    assert await borrowed.read_weight() == pytest.approx(0.042, abs=1e-9)
    await borrowed.stop()
    assert await owned.read_weight() == pytest.approx(0.042, abs=1e-9)  # still connected


def test_backend_rejects_a_non_positive_timeout() -> None:
    with pytest.raises(ValueError, match="timeout_s must be > 0"):
        PowderbotScaleBackend(object(), timeout_s=0)  # type: ignore[arg-type]
