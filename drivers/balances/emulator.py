"""A balance emulator speaking SBI, the Ohaus-style protocol or MT-SICS over a pty or TCP.

Its behaviour is set by plain attributes (mass, stability, overload, fault line, silence) so a test
can put the driver in any situation the manuals describe. Lines are built with the codecs'
formatters, so what it prints is what the parsers were tested against with the manuals' vectors.
"""

from __future__ import annotations

import asyncio
import os
import re
import tty
from collections.abc import Callable, Coroutine
from contextlib import suppress
from typing import Any, Literal

import structlog

from powderbot.drivers.balances import mtsics_codec as mtsics
from powderbot.drivers.balances import ohaus_codec as ohaus
from powderbot.drivers.balances import sbi_codec as sbi
from powderbot.drivers.clock import real_clock
from powderbot.drivers.protocols import Clock

log = structlog.get_logger(__name__)

BalanceProtocol = Literal["sbi", "ohaus", "mtsics"]
PROTOCOLS: tuple[BalanceProtocol, ...] = ("sbi", "ohaus", "mtsics")
_DECIMALS = {"sbi": 3, "ohaus": 3, "mtsics": 4}
_INTERVAL_PRINT = re.compile(r"(\d+)P")


class BalanceEmulator:
    """One emulated balance; attach it with `start_pty()` and/or `start_tcp()`.

    Attributes a test may set at any time: `mass_mg` (load on the pan), `stable`, `auto_print`,
    `overload`, `underload`, `fault_line` (printed instead of every weight, e.g. `Err 101`, `ES`),
    `silent` (reads commands, answers nothing). `received` lists the commands seen.
    """

    def __init__(
        self,
        protocol: BalanceProtocol,
        *,
        clock: Clock | None = None,
        mass_mg: float = 0.0,
        unit: str = "g",
        decimals: int | None = None,
        settle_s: float = 0.3,
        print_interval_s: float = 0.1,
        stable_wait_s: float = 5.0,
        sbi_ident: bool = True,
        question_mark: bool = False,
        model: str = "EMULATED-BALANCE",
        serial_number: str = "0012345678",
        firmware: str = "01-02-03",
    ) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
        self.protocol = protocol
        self.clock = clock or real_clock()
        self.mass_mg = mass_mg
        self.unit = unit
        self.decimals = _DECIMALS[protocol] if decimals is None else decimals
        self.settle_s = settle_s  # unstable this long after tare/zero
        self.print_interval_s = print_interval_s
        self.stable_wait_s = stable_wait_s  # MT-SICS `S`/`T`/`Z` give up (`I`) after this
        self.sbi_ident = sbi_ident  # 22-character lines (with `N     `) rather than 16
        self.question_mark = question_mark  # SBI firmware that prefixes unstable lines with `?`
        self.model, self.serial_number, self.firmware = model, serial_number, firmware

        self.stable = True
        self.auto_print = False
        self.overload = False
        self.underload = False
        self.fault_line: str | None = None
        self.silent = False
        self.tare_mg = 0.0
        self.received: list[str] = []

        self._settled_at = 0.0
        self._garbage = b""
        self._inbuf = b""
        self._writers: list[Callable[[bytes], None]] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._master_fd: int | None = None
        self._slave_fd: int | None = None
        self._server: asyncio.Server | None = None
        self._clients: list[asyncio.StreamWriter] = []
        self._printer: asyncio.Task[None] | None = None

    # -- state ----------------------------------------------------------------------------------

    @property
    def net_mg(self) -> float:
        return self.mass_mg - self.tare_mg

    def is_stable(self) -> bool:
        return self.stable and self.clock.now() >= self._settled_at

    def inject(self, garbage: bytes) -> None:
        """Send `garbage` glued in front of the next line the balance prints."""
        self._garbage += garbage

    def send_raw(self, data: bytes) -> None:
        """Write bytes to the line now, framing and all (a test's hand on the wire)."""
        self._write(data)

    def _tare(self) -> None:
        self.tare_mg = self.mass_mg
        self._settled_at = self.clock.now() + self.settle_s

    # -- links ----------------------------------------------------------------------------------

    async def start_pty(self) -> str:
        """Open a pty and serve on its master; returns the slave path for the driver's `port`."""
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master_fd, self._slave_fd = master, slave  # the slave stays open so reopening works
        asyncio.get_running_loop().add_reader(master, self._on_pty_readable)
        self._writers.append(self._write_pty)
        self._start_printer()
        return os.ttyname(slave)

    async def start_tcp(self, host: str = "127.0.0.1", port: int = 0) -> str:
        """Serve on TCP (a serial-to-Ethernet converter); returns the `socket://` URL."""
        self._server = await asyncio.start_server(self._serve_client, host, port)
        bound = self._server.sockets[0].getsockname()
        self._writers.append(self._write_clients)
        self._start_printer()
        return f"socket://{bound[0]}:{bound[1]}"

    async def drop_clients(self) -> None:
        """Close every TCP connection (a converter reboot); the server keeps listening."""
        for writer in list(self._clients):
            writer.close()
            with suppress(OSError):
                await writer.wait_closed()
        self._clients.clear()

    async def stop_tcp(self) -> None:
        """Stop listening and drop the connections (the converter is gone)."""
        if self._server is not None:
            self._server.close()
            await self.drop_clients()
            await self._server.wait_closed()
            self._server = None

    async def close(self) -> None:
        await self.stop_tcp()
        for task in list(self._tasks) + ([self._printer] if self._printer else []):
            task.cancel()
            with suppress(asyncio.CancelledError):
                await task
        if self._master_fd is not None:
            asyncio.get_running_loop().remove_reader(self._master_fd)
            os.close(self._master_fd)
            assert self._slave_fd is not None
            os.close(self._slave_fd)
            self._master_fd = self._slave_fd = None
        self._writers.clear()

    def _on_pty_readable(self) -> None:
        assert self._master_fd is not None
        try:
            data = os.read(self._master_fd, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO: no slave open; cannot happen while we hold one
            return
        self._feed(data)

    def _write_pty(self, data: bytes) -> None:
        if self._master_fd is not None:
            with suppress(BlockingIOError):  # nobody reading and the pty buffer is full: drop
                os.write(self._master_fd, data)

    async def _serve_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._clients.append(writer)
        try:
            while data := await reader.read(4096):
                self._feed(data)
        except ConnectionError:
            pass
        finally:
            if writer in self._clients:
                self._clients.remove(writer)
            writer.close()

    def _write_clients(self, data: bytes) -> None:
        for writer in self._clients:
            if not writer.is_closing():
                writer.write(data)

    def _write(self, data: bytes) -> None:
        for write in self._writers:
            write(data)

    def _emit(self, line: bytes) -> None:
        if self.silent:
            return
        data, self._garbage = self._garbage + line, b""
        self._write(data)

    def _spawn(self, coro: Coroutine[Any, Any, None]) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # -- commands -------------------------------------------------------------------------------

    def _feed(self, data: bytes) -> None:
        self._inbuf += data
        while (match := re.search(rb"[\r\n]", self._inbuf)) is not None:
            raw, self._inbuf = self._inbuf[: match.start()], self._inbuf[match.end() :]
            command = raw.lstrip(b"\x1b").strip().decode("ascii", "replace")
            if command:
                self.received.append(command)
                log.debug("emulator_command", protocol=self.protocol, command=command)
                if not self.silent:
                    getattr(self, f"_on_{self.protocol}")(command)

    def _on_sbi(self, command: str) -> None:
        if command == "P":
            if self.auto_print:
                self.auto_print = False  # ESC P pauses auto-print (manual)
            self._emit(self._sbi_line())
        elif command in ("T", "U", "V", "f3_", "f4_"):
            self._tare()  # no reply, as on the balance
        elif command in ("x1_", "x2_", "x3_", "x4_"):
            text = {"x1_": self.model, "x2_": self.serial_number}.get(command, self.firmware)
            self._emit(text.encode("ascii") + sbi.CRLF)

    def _on_ohaus(self, command: str) -> None:
        command = command.upper()
        if command in ("IP", "P"):
            self._emit(self._ohaus_line())
        elif command == "SP":
            self._spawn(self._when_stable(lambda: self._emit(self._ohaus_line()), None))
        elif command == "CP":
            self.auto_print = True
        elif command == "0P" or _INTERVAL_PRINT.fullmatch(command):
            self.auto_print = command != "0P"  # xP streams at our fixed interval
        elif command in ("T", "Z"):
            self._tare()
        elif command == "PSN":
            self._emit(self.serial_number.encode("ascii") + ohaus.CRLF)
        elif command == "PV":
            self._emit(self.firmware.encode("ascii") + ohaus.CRLF)
        else:
            self._emit(b"ES" + ohaus.CRLF)

    def _on_mtsics(self, command: str) -> None:
        if command not in ("SIR",):
            self.auto_print = False  # any command ends SIR
        if command == "SI":
            self._emit(self._sics_line())
        elif command == "SIR":
            self.auto_print = True
        elif command == "S":
            self._spawn(self._when_stable(lambda: self._emit(self._sics_line()), "S"))
        elif command == "T":
            self._spawn(self._when_stable(self._sics_tare, "T"))
        elif command == "Z":
            self._spawn(self._when_stable(self._sics_zero, "Z"))
        elif command in ("I2", "I3", "I4"):
            text = {"I2": self.model, "I4": self.serial_number}.get(command, self.firmware)
            self._emit(mtsics.format_reply(command, "A", text))
        elif command == "@":
            self._emit(mtsics.format_reply("I4", "A", self.serial_number))
        else:
            self._emit(b"ES" + mtsics.CRLF)

    def _sics_tare(self) -> None:
        tare = self.mass_mg
        self._tare()
        self._settled_at = self.clock.now()  # MT-SICS answers once the tare is done and stable
        self._emit(mtsics.format_weight(tare, unit=self.unit, decimals=self.decimals, command="T"))

    def _sics_zero(self) -> None:
        self._tare()
        self._settled_at = self.clock.now()
        self._emit(mtsics.format_reply("Z", "A"))

    async def _when_stable(self, action: Callable[[], None], busy_id: str | None) -> None:
        """Run `action` once stable; MT-SICS commands answer `<ID> I` after `stable_wait_s`."""
        started = self.clock.now()
        while not self.is_stable():
            if busy_id is not None and self.clock.now() - started > self.stable_wait_s:
                self._emit(mtsics.format_reply(busy_id, "I"))
                return
            await self.clock.sleep(min(0.02, self.print_interval_s))
        action()

    # -- lines ----------------------------------------------------------------------------------

    def _start_printer(self) -> None:
        if self._printer is None:
            self._printer = asyncio.get_running_loop().create_task(self._print_loop())

    async def _print_loop(self) -> None:
        line_for = {"sbi": self._sbi_line, "ohaus": self._ohaus_line, "mtsics": self._sics_line}[
            self.protocol
        ]
        while True:
            await self.clock.sleep(self.print_interval_s)
            if self.auto_print:
                self._emit(line_for())

    def _sbi_line(self) -> bytes:
        if self.fault_line is not None:
            return self.fault_line.encode("ascii") + sbi.CRLF
        if self.overload or self.underload:
            return sbi.format_status("High" if self.overload else "Low")
        return sbi.format_weight(
            self.net_mg,
            unit=self.unit,
            decimals=self.decimals,
            stable=self.is_stable(),
            ident="N" if self.sbi_ident else None,
            question_mark=self.question_mark,
        )

    def _ohaus_line(self) -> bytes:
        if self.fault_line is not None:
            return self.fault_line.encode("ascii") + ohaus.CRLF
        if self.overload or self.underload:
            return (b"-OL-" if self.overload else b"-UL-") + ohaus.CRLF  # assumed, see drivers/balances/ohaus_codec.py
        return ohaus.format_weight(
            self.net_mg, unit=self.unit, decimals=self.decimals, stable=self.is_stable()
        )

    def _sics_line(self) -> bytes:
        if self.fault_line is not None:
            return self.fault_line.encode("ascii") + mtsics.CRLF
        if self.overload or self.underload:
            return mtsics.format_reply("S", "+" if self.overload else "-")
        return mtsics.format_weight(
            self.net_mg, unit=self.unit, decimals=self.decimals, stable=self.is_stable()
        )
