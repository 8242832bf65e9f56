"""Fisherbrand balances (FPRS22) as a `Scale`, over the Ohaus-style protocol they probably speak.

UNVERIFIED: no protocol document for the FPRS22 was found. Commands, line format, the `?`
stability marker and even the serial settings are taken from neighbouring Fisherbrand/Ohaus
models (shared/reference/hardware.md). Every setting is configurable; connect logs a warning.
"""

from __future__ import annotations

from powderbot.drivers.balances import ohaus_codec as ohaus
from powderbot.drivers.balances.ohaus_codec import OhausCommand
from powderbot.drivers.balances.serial_balance import Decoded, ScaleInfo, SerialBalance
from powderbot.drivers.balances.serial_lines import SerialLines
from powderbot.drivers.protocols import Clock
from powderbot.drivers.settings import FisherbrandSettings


class FisherbrandScale(SerialBalance):
    """Polls with `IP`; tare `T` and zero `Z` are assumed to answer nothing; `stream()` uses `CP`/`0P`."""

    driver = "fisherbrand"
    unverified = (
        "Fisherbrand FPRS22 protocol UNVERIFIED: assumed Ohaus-style (IP, T, Z, CP, PSN, PV); "
        "check serial settings, replies and stability marking against the real balance"
    )
    poll_command = ohaus.encode(OhausCommand.IMMEDIATE_PRINT)
    tare_command = ohaus.encode(OhausCommand.TARE)
    zero_command = ohaus.encode(OhausCommand.ZERO)

    def __init__(
        self,
        settings: FisherbrandSettings,
        clock: Clock,
        *,
        name: str | None = None,
        lines: SerialLines | None = None,
    ) -> None:
        super().__init__(settings, clock, name=name, lines=lines)

    def decode(self, line: bytes) -> Decoded | None:
        parsed = ohaus.parse_line(line, device=self.name)
        return Decoded(parsed.mass_mg, parsed.stable)

    async def query_info(self) -> ScaleInfo:
        def text(line: bytes) -> str:
            return ohaus.parse_text(line, device=self.name)

        serial = await self.ask(ohaus.encode(OhausCommand.SERIAL), text)
        firmware = await self.ask(ohaus.encode(OhausCommand.VERSION), text)
        return ScaleInfo(model=None, serial=serial, firmware=firmware)  # the protocol has no model query

    async def start_stream(self) -> None:
        await self.lines.request_locked(ohaus.encode(OhausCommand.CONTINUOUS), reply=False)

    async def stop_stream(self) -> None:
        await self.lines.request_locked(ohaus.encode(OhausCommand.PRINT_OFF), reply=False)
