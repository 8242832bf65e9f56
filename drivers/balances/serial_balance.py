"""What the serial balance drivers share: polling for stability, tare/zero settling, streaming.

A subclass supplies only its protocol (which bytes to send, how to decode a line); the waiting
logic lives here once, so every balance gets the same contract: no fixed sleeps, a timeout on
every wait, and errors that name the device, the port and the condition.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import AsyncGenerator, Callable
from dataclasses import dataclass
from typing import ClassVar, TypeVar

import structlog

from powderbot.drivers.balances.serial_lines import SerialLines, describe
from powderbot.drivers.errors import DeviceError, DeviceTimeout, ProtocolError
from powderbot.drivers.protocols import Clock, ScaleReading
from powderbot.drivers.settings import BalanceSettings

log = structlog.get_logger(__name__)
_T = TypeVar("_T")

GARBLED_RETRIES = 2  # read() asks again this often when a reply is garbled or a status line


@dataclass(frozen=True)
class ScaleInfo:
    """Identity for `powderbot doctor`; None where the protocol has no query for it."""

    model: str | None
    serial: str | None
    firmware: str | None


@dataclass(frozen=True)
class Decoded:
    mass_mg: float
    stable: bool


class SerialBalance(ABC):
    """A `Scale` over one serial line. Subclasses set the class variables and the decode hook."""

    driver: ClassVar[str]
    unverified: ClassVar[str]  # what has never been checked on real hardware, for the connect warning
    poll_command: ClassVar[bytes]
    tare_command: ClassVar[bytes]
    zero_command: ClassVar[bytes]

    def __init__(
        self,
        settings: BalanceSettings,
        clock: Clock,
        *,
        name: str | None = None,
        lines: SerialLines | None = None,
    ) -> None:
        self.name = name or self.driver
        self.readability_mg = settings.readability_mg
        self.settings = settings
        self.clock = clock
        self.lines = lines or SerialLines(self.name, settings, clock)

    @property
    def port(self) -> str:
        return self.settings.port

    # -- protocol hooks -------------------------------------------------------------------------

    @abstractmethod
    def decode(self, line: bytes) -> Decoded | None:
        """A weight line as mass and stability; None for a harmless status line; raise on faults."""

    @abstractmethod
    async def query_info(self) -> ScaleInfo: ...

    async def issue(self, command: bytes, timeout_s: float) -> None:
        """Send a tare/zero command. SBI and Ohaus answer nothing; MT-SICS overrides to read its reply."""
        await self.lines.request(command, reply=False)

    async def start_stream(self) -> None:  # noqa: B027 - optional hook; SBI has nothing to send
        """Make the balance print continuously (lock held). SBI: auto-print is a menu setting."""

    async def stop_stream(self) -> None:  # noqa: B027 - optional hook
        """Undo `start_stream` (lock held)."""

    # -- Scale --------------------------------------------------------------------------------

    async def connect(self) -> None:
        await self.lines.open()
        log.warning(
            "balance_driver_unverified",
            device=self.name,
            port=self.port,
            driver=self.driver,
            unverified=self.unverified,
        )

    async def close(self) -> None:
        await self.lines.close()

    async def info(self) -> ScaleInfo:
        """Model, serial number and firmware, for `powderbot doctor`."""
        return await self.query_info()

    async def read(self) -> ScaleReading:
        """The immediate reading, stable or not; a garbled reply is asked again a few times."""
        last: bytes | None = None
        for _ in range(GARBLED_RETRIES + 1):
            line = await self._poll()
            decoded = self._decode_or_none(line)
            if decoded is not None:
                return self._reading(decoded)
            last = line
        raise ProtocolError(
            self.name,
            f"{self.port}: no readable weight in {GARBLED_RETRIES + 1} replies to "
            f"{describe(self.poll_command)} (last {last!r})",
        )

    async def read_stable(self, timeout_s: float = 10.0) -> ScaleReading:
        """Poll until the balance flags a reading stable; DeviceTimeout says what it last saw."""
        return await self._wait_for(lambda d: d.stable, timeout_s, "no stable reading")

    async def tare(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self._settle_to_zero(self.tare_command, timeout_s)

    async def zero(self, timeout_s: float = 10.0) -> ScaleReading:
        return await self._settle_to_zero(self.zero_command, timeout_s)

    async def stream(self) -> AsyncGenerator[ScaleReading, None]:
        """Readings as the balance prints them, until the caller stops iterating.

        Holds the line for the whole stream (other commands wait), so close it promptly:
        `async with contextlib.aclosing(scale.stream()) as readings: ...`. A gap longer than
        `stream_timeout_s` raises DeviceTimeout.
        """
        async with self.lines.lock:
            await self.start_stream()
            try:
                while True:
                    line = await self.lines.readline(
                        self.settings.stream_timeout_s,
                        command="auto-print (is it on?)",
                        accept=self.reply_filter(self.poll_command),
                    )
                    decoded = self._decode_or_none(line)
                    if decoded is not None:
                        yield self._reading(decoded)
            finally:
                try:
                    await self.stop_stream()
                except DeviceError as exc:
                    log.warning("balance_stream_stop_failed", device=self.name, error=str(exc))

    # -- shared machinery -----------------------------------------------------------------------

    async def _poll(self) -> bytes:
        line = await self.lines.request(self.poll_command, accept=self.reply_filter(self.poll_command))
        assert line is not None
        return line

    def _reading(self, decoded: Decoded) -> ScaleReading:
        return ScaleReading(decoded.mass_mg, decoded.stable, self.clock.now())

    def _decode_or_none(self, line: bytes) -> Decoded | None:
        """Decode, prefixing the port to codec errors; garbled lines are logged and give None."""
        try:
            return self.decode(line)
        except ProtocolError as exc:
            log.info("balance_line_garbled", device=self.name, port=self.port, line=line, error=exc.detail)
            return None
        except DeviceError as exc:
            raise self.with_port(exc) from None

    async def ask(
        self, command: bytes, parse: Callable[[bytes], _T], *, timeout_s: float | None = None
    ) -> _T:
        """Send `command`, parse its reply line; codec errors come back naming the port."""
        line = await self.lines.request(command, timeout_s=timeout_s, accept=self.reply_filter(command))
        assert line is not None
        try:
            return parse(line)
        except DeviceError as exc:
            raise self.with_port(exc) from None

    def reply_filter(self, command: bytes) -> Callable[[bytes], bool] | None:
        """Which lines can answer `command` (None: the next line); MT-SICS matches reply IDs."""
        return None

    def with_port(self, exc: DeviceError) -> DeviceError:
        """A codec's error (which knows no port) re-made to name this device and its port."""
        return type(exc)(self.name, f"{self.port}: {exc.detail}")

    async def _wait_for(
        self,
        done: Callable[[Decoded], bool],
        timeout_s: float,
        failure: str,
        after: str = "",
        *,
        budget_s: float | None = None,
    ) -> ScaleReading:
        """Poll until `done`; `budget_s` (default `timeout_s`) is what is left of the caller's timeout."""
        last: Decoded | None = None
        try:
            async with self.clock.timeout(timeout_s if budget_s is None else budget_s):
                while True:
                    decoded = self._decode_or_none(await self._poll())
                    if decoded is not None:
                        last = decoded
                        if done(decoded):
                            return self._reading(decoded)
                    await self.clock.sleep(self.settings.poll_interval_s)
        except TimeoutError:
            seen = (
                f"{last.mass_mg:g} mg, {'stable' if last.stable else 'unstable'}"
                if last
                else "nothing readable"
            )
            raise DeviceTimeout(
                self.name, f"{self.port}: {failure} within {timeout_s:g} s{after} (last: {seen})"
            ) from None

    async def _settle_to_zero(self, command: bytes, timeout_s: float) -> ScaleReading:
        """Tare/zero answer nothing (or only an ack): wait for the next stable reading near zero."""
        started = self.clock.now()
        await self.issue(command, timeout_s)
        band_mg = self.settings.zero_band_mg()
        remaining = max(0.0, timeout_s - (self.clock.now() - started))
        reading = await self._wait_for(
            lambda d: d.stable and abs(d.mass_mg) <= band_mg,
            timeout_s,
            f"no stable reading near zero (±{band_mg:g} mg)",
            f" after {describe(command)}",
            budget_s=remaining,
        )
        log.info("balance_settled", device=self.name, command=describe(command), mass_mg=reading.mass_mg)
        return reading
