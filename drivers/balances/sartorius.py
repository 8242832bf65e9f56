"""Sartorius balances (Entris II and others speaking SBI) as a `Scale`.

Never run against a real balance: the line formats and commands come from the manual and
public drivers (shared/reference/hardware.md). Serial settings are menu-settable on the balance,
so every one of them is configurable; tare uses the tare key (`ESC U`), zero the zero key (`ESC V`).
"""

from __future__ import annotations

import structlog

from powderbot.drivers.balances import sbi_codec as sbi
from powderbot.drivers.balances.sbi_codec import SbiCommand, SbiStatus
from powderbot.drivers.balances.serial_balance import Decoded, ScaleInfo, SerialBalance
from powderbot.drivers.balances.serial_lines import SerialLines
from powderbot.drivers.protocols import Clock
from powderbot.drivers.settings import SartoriusSbiSettings

log = structlog.get_logger(__name__)


class SartoriusScale(SerialBalance):
    """SBI over a serial line. Stability comes from the line itself (blank unit or `?`).

    Auto-print must be switched on in the balance menu for `stream()`; `ESC P` while it runs
    pauses the stream (manual), so `stream()` only listens.
    """

    driver = "sartorius-sbi"
    unverified = "Sartorius SBI driver never checked on a real balance; formats are from the manual"
    poll_command = sbi.encode(SbiCommand.PRINT)
    tare_command = sbi.encode(SbiCommand.TARE)
    zero_command = sbi.encode(SbiCommand.ZERO)

    def __init__(
        self,
        settings: SartoriusSbiSettings,
        clock: Clock,
        *,
        name: str | None = None,
        lines: SerialLines | None = None,
    ) -> None:
        super().__init__(settings, clock, name=name, lines=lines)
        self._unit: str = settings.display_unit  # for unstable lines, which carry no unit

    def decode(self, line: bytes) -> Decoded | None:
        parsed = sbi.parse_line(line, default_unit=self._unit, device=self.name)
        if isinstance(parsed, SbiStatus):
            log.info("balance_status", device=self.name, port=self.port, status=parsed.text)
            return None
        if parsed.unit and parsed.unit != self._unit:
            log.warning(
                "balance_unit_changed", device=self.name, port=self.port, was=self._unit, now=parsed.unit
            )
            self._unit = parsed.unit
        return Decoded(parsed.mass_mg, parsed.stable)

    async def query_info(self) -> ScaleInfo:
        def text(line: bytes) -> str:
            return sbi.parse_text(line, device=self.name)

        model = await self.ask(sbi.encode(SbiCommand.MODEL), text)
        serial = await self.ask(sbi.encode(SbiCommand.SERIAL), text)
        firmware = await self.ask(sbi.encode(SbiCommand.SOFTWARE), text)
        return ScaleInfo(model=model, serial=serial, firmware=firmware)
