"""Laboratory balances: one sans-IO codec per wire protocol, one driver per vendor, and an emulator.

`*_codec.py` are named for the protocol (SBI, Ohaus-style lines, MT-SICS) and are pure functions of
bytes; `sartorius.py`, `fisherbrand.py`, `mettler.py` are the drivers over `serial_balance`'s
line transport; `emulator.py` speaks each protocol on a pty for tests and `powderbot emulate`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal

BalanceProtocol = Literal["sbi", "ohaus", "mtsics"]
PROTOCOLS: tuple[BalanceProtocol, ...] = ("sbi", "ohaus", "mtsics")  # the line formats the emulator speaks

if TYPE_CHECKING:
    from powderbot.drivers.protocols import Clock, Scale
    from powderbot.drivers.settings import FisherbrandSettings, MtSicsSettings, SartoriusSbiSettings


def serial_scale(
    settings: SartoriusSbiSettings | FisherbrandSettings | MtSicsSettings,
    clock: Clock | None = None,
    *,
    name: str | None = None,
) -> Scale:
    """The serial balance driver that `settings.driver` names (what a lab file's `[devices.scale]` builds)."""
    from powderbot.drivers.clock import real_clock

    clock = clock or real_clock()
    if settings.driver == "sartorius-sbi":
        from powderbot.drivers.balances.sartorius import SartoriusScale

        return SartoriusScale(settings, clock, name=name)
    if settings.driver == "fisherbrand":
        from powderbot.drivers.balances.fisherbrand import FisherbrandScale

        return FisherbrandScale(settings, clock, name=name)
    from powderbot.drivers.balances.mettler import MettlerScale

    return MettlerScale(settings, clock, name=name)
