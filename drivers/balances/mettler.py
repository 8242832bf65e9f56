"""Mettler Toledo balances speaking MT-SICS as a `Scale`.

Never run against a real balance: commands and replies are MT-SICS level 0/1 as documented
(shared/reference/hardware.md). Polls with `SI`; `T` and `Z` answer once done (`T S …`, `Z A`),
after which the driver still waits for a stable reading near zero like the other balances.
"""

from __future__ import annotations

import re
from collections.abc import Callable

from powderbot.drivers.balances import mtsics_codec as mtsics
from powderbot.drivers.balances.mtsics_codec import SicsBusy, SicsCommand, SicsReply, SicsWeight
from powderbot.drivers.balances.serial_balance import Decoded, ScaleInfo, SerialBalance
from powderbot.drivers.balances.serial_lines import SerialLines, describe
from powderbot.drivers.errors import DeviceTimeout
from powderbot.drivers.protocols import Clock
from powderbot.drivers.settings import MtSicsSettings

_ERROR_LINES = (b"ES", b"ET", b"EL")
_REPLY_HEAD = re.compile(rb"(?:[A-Z][A-Z0-9]{0,3}|@) ")


# IDs that may answer a command: the reference answers every weight command with `S`; other
# implementations echo the command (`SI S …`), which is harmless and accepted.
_REPLY_IDS = {b"S": (b"S",), b"SI": (b"S", b"SI"), b"SIR": (b"S", b"SIR")}
BUSY_RETRY_MAX_S = 2.0  # the longest pause between two tries of a command that answered `I`


def _reply_ids(command: bytes) -> tuple[bytes, ...]:
    """The IDs a reply to `command` may start with."""
    ident = command.strip().split(b" ")[0]
    return _REPLY_IDS.get(ident, (ident,))


class MettlerScale(SerialBalance):
    """MT-SICS over a serial line; `stream()` uses `SIR` and stops it with `SI`."""

    driver = "mt-sics"
    unverified = "MT-SICS driver never checked on a real Mettler balance; replies are from the manual"
    poll_command = mtsics.encode(SicsCommand.WEIGHT_NOW)
    tare_command = mtsics.encode(SicsCommand.TARE)
    zero_command = mtsics.encode(SicsCommand.ZERO)

    def __init__(
        self,
        settings: MtSicsSettings,
        clock: Clock,
        *,
        name: str | None = None,
        lines: SerialLines | None = None,
    ) -> None:
        super().__init__(settings, clock, name=name, lines=lines)

    def parse(self, line: bytes) -> SicsReply:
        return mtsics.parse_reply(line, device=self.name)

    def decode(self, line: bytes) -> Decoded | None:
        reply = self.parse(line)
        if isinstance(reply, SicsWeight):
            return Decoded(reply.mass_mg, reply.stable)
        return None  # `S I`: busy, ask again

    def reply_filter(self, command: bytes) -> Callable[[bytes], bool] | None:
        prefixes = tuple(ident + b" " for ident in _reply_ids(command))

        def accept(line: bytes) -> bool:
            # skip only what is clearly another command's reply (a late SIR line, say); take
            # garbage, so the caller sees it is garbled and asks again instead of timing out
            other = _REPLY_HEAD.match(line) is not None and not line.startswith(prefixes)
            return not other or line.strip() in _ERROR_LINES

        return accept

    async def issue(self, command: bytes, timeout_s: float) -> None:
        """Tare/zero reply once done. `I` (busy: not stable, another command running) is asked again
        with a growing pause, up to `BUSY_RETRY_MAX_S`, until `timeout_s` has passed; then
        DeviceTimeout says what the balance answered, how often and for how long.
        """
        started = self.clock.now()
        pause = self.settings.poll_interval_s
        tries = 0
        while True:
            remaining = timeout_s - (self.clock.now() - started)
            reply = await self.ask(command, self.parse, timeout_s=max(remaining, self.settings.timeout_s))
            tries += 1
            if not isinstance(reply, SicsBusy):
                return
            elapsed = self.clock.now() - started
            if elapsed + pause > timeout_s:
                raise DeviceTimeout(
                    self.name,
                    f"{self.port}: {describe(command)} answered '{reply.command} I' (busy: not executable "
                    f"now) {tries} times over {elapsed:.1f} s; gave up after {timeout_s:g} s",
                )
            await self.clock.sleep(pause)
            pause = min(2 * pause, BUSY_RETRY_MAX_S)

    async def query_info(self) -> ScaleInfo:
        def text(line: bytes) -> str | None:
            reply = self.parse(line)
            return reply.text if isinstance(reply, mtsics.SicsAck) else None

        kind = await self.ask(mtsics.encode(SicsCommand.MODEL), text)
        model = mtsics.split_balance_type(kind)[0] if kind is not None else None
        serial = await self.ask(mtsics.encode(SicsCommand.SERIAL), text)
        firmware = await self.ask(mtsics.encode(SicsCommand.SOFTWARE), text)
        return ScaleInfo(model=model, serial=serial, firmware=firmware)

    async def start_stream(self) -> None:
        await self.lines.request_locked(mtsics.encode(SicsCommand.WEIGHT_REPEAT), reply=False)

    async def stop_stream(self) -> None:
        await self.lines.request_locked(
            mtsics.encode(SicsCommand.WEIGHT_NOW), accept=self.reply_filter(b"SI")
        )
        self.lines.discard_pending()
