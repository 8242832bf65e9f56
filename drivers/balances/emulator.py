"""A balance emulator speaking SBI, the Ohaus-style protocol or MT-SICS over a pty or TCP.

Its behaviour is set by plain attributes (mass, stability, overload, fault line, silence) so a test
can put the driver in any situation the manuals describe. Lines are built with the codecs'
formatters, so what it prints is what the parsers were tested against with the manuals' vectors.
"""

from __future__ import annotations

import asyncio
import os
import random
import re
import tty
from collections.abc import Callable, Coroutine
from contextlib import suppress
from decimal import Decimal, InvalidOperation
from typing import Any

import structlog

from powderbot.drivers.balances import PROTOCOLS, BalanceProtocol
from powderbot.drivers.balances import mtsics_codec as mtsics
from powderbot.drivers.balances import ohaus_codec as ohaus
from powderbot.drivers.balances import sbi_codec as sbi
from powderbot.drivers.balances.mass_units import is_mass_unit, to_mg
from powderbot.drivers.clock import real_clock
from powderbot.drivers.faults import FaultsConfig
from powderbot.drivers.protocols import Clock

log = structlog.get_logger(__name__)

_DECIMALS = {"sbi": 3, "ohaus": 3, "mtsics": 4}
_INTERVAL_PRINT = re.compile(r"(\d+)P")
_SBI_SINGLE = b"PTUVKLMNORQSZ"  # format-1 commands: one letter after ESC, CR LF optional (manual)
_SBI_FORMAT2 = re.compile(rb"[xf]\d_")  # format-2 commands such as `x1_`, `f3_`
# M21 unit codes (MT-SICS reference, host unit): the mass units the codec converts
SICS_UNIT_CODES = {"0": "g", "1": "kg", "3": "mg"}
_SICS_UNIT_SHIFT = {"g": 0, "kg": 3, "mg": -3}  # decimals relative to grams
# (level, command) in the order I0 lists them. Levels as the MT-SICS reference assigns them:
# level 0 (every MT-SICS balance) @ I0–I5 S SI SIR Z ZI; level 1 D DW K SR T TA TAC TI; the
# timed SC/TC/ZC and M21 belong to the higher levels (2 here, as the reference's level-2 table).
SICS_COMMANDS: tuple[tuple[int, str], ...] = (
    (0, "I0"), (0, "I1"), (0, "I2"), (0, "I3"), (0, "I4"), (0, "I5"), (0, "S"), (0, "SI"), (0, "SIR"),
    (0, "Z"), (0, "ZI"), (0, "@"), (1, "D"), (1, "DW"), (1, "K"), (1, "SR"), (1, "T"), (1, "TA"),
    (1, "TAC"), (1, "TI"), (2, "M21"), (2, "SC"), (2, "TC"), (2, "ZC"),
)
SICS_TIMEOUT_MAX_MS = 65535  # SC/TC/ZC take a timeout in ms; the reference's range is 0…65535


def _split_lines(buffer: bytes) -> tuple[list[str], bytes]:
    """Commands ended by CR and/or LF (MT-SICS, Ohaus-style); returns them and the unfinished rest."""
    commands: list[str] = []
    while (match := re.search(rb"[\r\n]", buffer)) is not None:
        raw, buffer = buffer[: match.start()], buffer[match.end() :]
        command = raw.lstrip(b"\x1b").strip().decode("ascii", "replace")
        if command:
            commands.append(command)
    return commands, buffer


def _split_sbi(buffer: bytes) -> tuple[list[str], bytes]:
    """SBI commands: `ESC <letter>` or `ESC x1_` complete without CR LF; without ESC a CR/LF ends one."""
    commands: list[str] = []
    while buffer:
        if buffer[:1] in (b"\r", b"\n", b" "):
            buffer = buffer[1:]
        elif buffer[:1] == b"\x1b":
            body = buffer[1:]
            if not body:
                break
            if body[:1] in (b"x", b"f"):
                if len(body) < 3:
                    break
                if _SBI_FORMAT2.fullmatch(body[:3]):
                    commands.append(body[:3].decode("ascii"))
                    buffer = body[3:]
                    continue
            if body[0] in _SBI_SINGLE:
                commands.append(body[:1].decode("ascii"))
                buffer = body[1:]
                continue
            line, sep, rest = body.partition(b"\r") if b"\r" in body else body.partition(b"\n")
            if not sep:
                break
            commands.append(line.strip().decode("ascii", "replace"))
            buffer = rest
        else:
            match = re.search(rb"[\r\n\x1b]", buffer)
            if match is None:
                break
            raw, buffer = buffer[: match.start()], buffer[match.start() :]
            if raw.strip():
                commands.append(raw.strip().decode("ascii", "replace"))
    return commands, buffer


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
        software_id: str = "12121306C",
        capacity_g: float = 220.0,
        zero_range_pct: float = 2.0,
        faults: FaultsConfig | None = None,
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
        self.software_id = software_id  # MT-SICS `I5`: the software identification (material) number

        self.stable = True
        self.auto_print = False
        self.overload = False
        self.underload = False
        self.fault_line: str | None = None
        self.silent = False
        # Injected faults (drivers/faults.py), seeded: each printed line rolls for each kind.
        self.faults = faults or FaultsConfig()
        self._fault_rng = random.Random(f"balance:{self.faults.seed}")
        self._unsettled = False
        self._glitch_mg = 0.0
        self.tare_mg = 0.0
        self.zero_mg = 0.0  # MT-SICS: the load `Z` last zeroed, from the power-on zero
        self.capacity_g = capacity_g  # MT-SICS: beyond it weights read `S +`, `I2` reports it
        self.zero_range_pct = zero_range_pct  # MT-SICS: Z/ZI within ± this % of capacity of power-on zero
        self.display_text: str | None = None  # MT-SICS `D "text"`; None shows the weight (`DW`)
        self.key_mode = 1  # MT-SICS `K`
        self.received: list[str] = []
        self._sr: tuple[float | None, float | None] | None = None  # (last stable sent, preset) while SR runs
        self._sics_queue: asyncio.Queue[str] = asyncio.Queue()
        self._sics_worker: asyncio.Task[None] | None = None
        self._sics_current: asyncio.Task[None] | None = None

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
    def gross_mg(self) -> float:
        """The load relative to the last zero (MT-SICS `Z`; SBI and Ohaus fold zero into tare)."""
        return self.mass_mg - self.zero_mg

    @property
    def net_mg(self) -> float:
        return self.gross_mg - self.tare_mg + self._glitch_mg

    def is_overloaded(self) -> bool:
        """Set by a test, or the load beyond capacity (MT-SICS only knows its capacity)."""
        return self.overload or (self.protocol == "mtsics" and self.gross_mg > self.capacity_g * 1000.0)

    def is_stable(self) -> bool:
        return self.stable and not self._unsettled and self.clock.now() >= self._settled_at

    def _roll(self, kind: str) -> bool:
        rate: float = getattr(self.faults, kind)
        return rate > 0.0 and self._fault_rng.random() < rate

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
        workers = [t for t in (self._printer, self._sics_worker) if t is not None]
        for task in list(self._tasks) + workers:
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
        if self.silent or self._roll("scale_silent"):
            self.silent = True  # a silent balance stays silent
            return
        if self._roll("scale_garbled"):
            line = bytes(self._fault_rng.randrange(256) for _ in range(len(line) - 2)) + line[-2:]
        elif self._roll("scale_nan"):
            line = b"     NaN " + self.unit.encode("ascii") + line[-2:]
        data, self._garbage = self._garbage + line, b""
        self._write(data)
        self._glitch_mg = self.faults.glitch_mg if self._roll("scale_glitch") else 0.0  # the next line's
        self._unsettled = self._unsettled or self._roll("scale_unsettled")

    def _spawn(self, coro: Coroutine[Any, Any, None]) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    # -- commands -------------------------------------------------------------------------------

    def _feed(self, data: bytes) -> None:
        self._inbuf += data
        split = _split_sbi if self.protocol == "sbi" else _split_lines
        commands, self._inbuf = split(self._inbuf)
        for command in commands:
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
            self._spawn(self._print_when_stable())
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

    async def _print_when_stable(self) -> None:
        """Ohaus `SP`: print once the reading is stable (it waits as long as it takes)."""
        while not self.is_stable():
            await self.clock.sleep(min(0.02, self.print_interval_s))
        self._emit(self._ohaus_line())

    # -- MT-SICS: one command at a time, in the order received ------------------------------------

    def _on_mtsics(self, command: str) -> None:
        """`@` acts at once (cancels what is pending); everything else is answered strictly in order."""
        if command == "@":
            self._sics_cancel()
            self.auto_print, self._sr = False, None
            self.tare_mg = 0.0
            self._emit(mtsics.format_reply("I4", "A", self.serial_number))
            return
        if self._sics_worker is None or self._sics_worker.done():
            self._sics_worker = asyncio.get_running_loop().create_task(self._sics_serve())
        self._sics_queue.put_nowait(command)

    def _sics_cancel(self) -> None:
        while not self._sics_queue.empty():
            self._sics_queue.get_nowait()
        if self._sics_current is not None:
            self._sics_current.cancel()

    async def _sics_serve(self) -> None:
        while True:
            command = await self._sics_queue.get()
            self._sics_current = asyncio.get_running_loop().create_task(self._sics_execute(command))
            try:
                await self._sics_current
            except asyncio.CancelledError:
                task = asyncio.current_task()
                if task is not None and task.cancelling():
                    self._sics_current.cancel()
                    raise
            finally:
                self._sics_current = None

    async def _sics_execute(self, command: str) -> None:
        ident, _, rest = command.partition(" ")
        args = rest.split()
        if ident not in ("SIR", "SR"):
            self.auto_print, self._sr = False, None  # another command ends SIR and SR
        reply = mtsics.format_reply
        if ident == "SI" and not args:
            self._emit(self._sics_line())
        elif ident == "SIR" and not args:
            self.auto_print = True
        elif ident == "S" and not args:
            if await self._sics_wait_stable("S"):
                self._emit(self._sics_line())
        elif ident == "SR":
            self._sics_start_sr(args)
        elif ident in ("Z", "ZI") and not args:
            await self._sics_zero(ident)
        elif ident in ("T", "TI") and not args:
            await self._sics_tare(ident)
        elif ident == "TA":
            self._sics_tare_preset(args)
        elif ident == "TAC" and not args:
            self.tare_mg = 0.0
            self._emit(reply("TAC", "A"))
        elif ident == "I0" and not args:
            for index, (level, name) in enumerate(SICS_COMMANDS):
                last = index == len(SICS_COMMANDS) - 1
                self._emit(f'I0 {"A" if last else "B"} {level} "{name}"'.encode("ascii") + mtsics.CRLF)
        elif ident == "I1" and not args:
            self._emit(b'I1 A "012" "1.00" "1.00" "1.00" ""' + mtsics.CRLF)
        elif ident == "I2" and not args:
            capacity = f"{self.capacity_g:.{max(0, self._sics_decimals('g'))}f}"
            self._emit(reply("I2", "A", f"{self.model} {capacity} g"))
        elif ident in ("I3", "I4", "I5") and not args:
            text = {"I3": self.firmware, "I4": self.serial_number, "I5": self.software_id}[ident]
            self._emit(reply(ident, "A", text))
        elif ident in ("SC", "TC", "ZC"):
            await self._sics_timed(ident, args)
        elif ident == "D":
            text = rest.strip()
            ok = len(text) >= 2 and text[0] == text[-1] == '"'
            if ok:
                self.display_text = text[1:-1]
            self._emit(reply("D", "A" if ok else "L"))
        elif ident == "DW" and not args:
            self.display_text = None
            self._emit(reply("DW", "A"))
        elif ident == "K":
            ok = len(args) == 1 and args[0] in ("1", "2", "3", "4")
            if ok:
                self.key_mode = int(args[0])
            self._emit(reply("K", "A" if ok else "L"))
        elif ident == "M21":
            self._sics_unit(args)
        elif ident in {name for _, name in SICS_COMMANDS}:
            self._emit(reply(ident, "L"))  # a known command with parameters it does not take
        else:
            self._emit(b"ES" + mtsics.CRLF)

    async def _sics_wait_stable(self, ident: str, wait_s: float | None = None, *, timed: bool = False) -> bool:
        """Wait up to `wait_s` (default `stable_wait_s`) for stability; on overload answer for `ident`.

        Returns True once stable. At the timeout a plain command answers `I` and returns False; a
        timed one (`timed`, SC/TC/ZC) returns False without answering: it then acts on the dynamic value.
        """
        limit_s = self.stable_wait_s if wait_s is None else wait_s
        started = self.clock.now()
        while True:
            if self.fault_line is None and (self.is_overloaded() or self.underload):
                self._emit(mtsics.format_reply(ident, "+" if self.is_overloaded() else "-"))
                return False
            if self.is_stable():
                return True
            if self.clock.now() - started >= limit_s:
                if not timed:
                    self._emit(mtsics.format_reply(ident, "I"))
                return False
            await self.clock.sleep(min(0.02, self.print_interval_s))

    async def _sics_timed(self, ident: str, args: list[str]) -> None:
        """SC/TC/ZC [t]: as S/T/Z, but after `t` ms without stability act on the dynamic value.

        The reference: `SC S|D value unit` (a stable or, after the timeout, a dynamic weight), `TC S|D
        value unit` (the tare taken), `ZC A` (zeroed); `+`/`-` beyond the range; `L` for a bad `t`.
        Without `t` the balance's own stability timeout applies.
        """
        if len(args) > 1 or (args and not (args[0].isdigit() and int(args[0]) <= SICS_TIMEOUT_MAX_MS)):
            self._emit(mtsics.format_reply(ident, "L"))
            return
        wait_s = int(args[0]) / 1000.0 if args else self.stable_wait_s
        stable = await self._sics_wait_stable(ident, wait_s, timed=True)
        if not stable and self.fault_line is None and (self.is_overloaded() or self.underload):
            return  # `+`/`-` answered while waiting
        if self.fault_line is not None:
            self._emit(self._sics_line())
        elif ident == "SC":
            self._emit(self._sics_weight(self.net_mg, command="SC", stable=stable))
        elif ident == "TC":
            if self.gross_mg < 0:
                self._emit(mtsics.format_reply("TC", "-"))
                return
            self.tare_mg = self.gross_mg
            self._emit(self._sics_weight(self.tare_mg, command="TC", stable=stable))
        else:
            limit_mg = self.capacity_g * 1000.0 * self.zero_range_pct / 100.0
            if abs(self.mass_mg) > limit_mg:
                self._emit(mtsics.format_reply("ZC", "+" if self.mass_mg > 0 else "-"))
                return
            self.zero_mg, self.tare_mg = self.mass_mg, 0.0
            self._emit(mtsics.format_reply("ZC", "A"))

    def _sics_weight(self, mass_mg: float, *, command: str = "S", stable: bool = True) -> bytes:
        return mtsics.format_weight(
            mass_mg, unit=self.unit, decimals=self._sics_decimals(self.unit), stable=stable, command=command
        )

    def _sics_decimals(self, unit: str) -> int:
        return max(0, self.decimals + _SICS_UNIT_SHIFT.get(unit, 0))

    async def _sics_zero(self, ident: str) -> None:
        """Z waits for stability, ZI does not; both refuse beyond the zero range (`+`/`-`)."""
        if ident == "Z":
            if not await self._sics_wait_stable("Z"):
                return
        elif self.is_overloaded() or self.underload:
            self._emit(mtsics.format_reply(ident, "+" if self.is_overloaded() else "-"))
            return
        limit_mg = self.capacity_g * 1000.0 * self.zero_range_pct / 100.0
        if abs(self.mass_mg) > limit_mg:  # measured from the power-on zero, as on the balance
            self._emit(mtsics.format_reply(ident, "+" if self.mass_mg > 0 else "-"))
            return
        stable = self.is_stable()
        self.zero_mg, self.tare_mg = self.mass_mg, 0.0
        if ident == "Z":
            self._emit(mtsics.format_reply("Z", "A"))
        else:
            self._emit(mtsics.format_reply("ZI", "S" if stable else "D"))

    async def _sics_tare(self, ident: str) -> None:
        """T waits for stability, TI does not; a gross load below zero is `-`, overload `+`."""
        if ident == "T":
            if not await self._sics_wait_stable("T"):
                return
        elif self.is_overloaded() or self.underload:
            self._emit(mtsics.format_reply(ident, "+" if self.is_overloaded() else "-"))
            return
        if self.gross_mg < 0:
            self._emit(mtsics.format_reply(ident, "-"))
            return
        stable = self.is_stable()
        self.tare_mg = self.gross_mg
        self._emit(self._sics_weight(self.tare_mg, command=ident, stable=stable))

    def _sics_tare_preset(self, args: list[str]) -> None:
        if not args:
            self._emit(self._sics_weight(self.tare_mg, command="TA").replace(b"TA S", b"TA A", 1))
            return
        try:
            value, unit = Decimal(args[0]), args[1] if len(args) > 1 else self.unit
            preset_mg = to_mg(value, unit) if is_mass_unit(unit) else -1.0
        except (InvalidOperation, ValueError):
            preset_mg = -1.0
        if len(args) > 2 or not 0 <= preset_mg <= self.capacity_g * 1000.0:
            self._emit(mtsics.format_reply("TA", "L"))
            return
        self.tare_mg = preset_mg
        self._emit(self._sics_weight(preset_mg, command="TA").replace(b"TA S", b"TA A", 1))

    def _sics_unit(self, args: list[str]) -> None:
        """M21 <type> <unit>: type 0 is the host unit (what weight replies carry); M21 alone queries it."""
        if not args:
            code = next(c for c, u in SICS_UNIT_CODES.items() if u == self.unit)
            self._emit(f"M21 A 0 {code}".encode("ascii") + mtsics.CRLF)
            return
        if len(args) != 2 or args[0] not in ("0", "1") or args[1] not in SICS_UNIT_CODES:
            self._emit(mtsics.format_reply("M21", "L"))
            return
        if args[0] == "0":
            self.unit = SICS_UNIT_CODES[args[1]]
        self._emit(mtsics.format_reply("M21", "A"))

    def _sics_start_sr(self, args: list[str]) -> None:
        """SR [preset [unit]]: a stable weight now, then again after each change beyond the preset."""
        preset_mg: float | None = None
        if args:
            try:
                unit = args[1] if len(args) > 1 else self.unit
                preset_mg = to_mg(Decimal(args[0]), unit) if is_mass_unit(unit) else None
            except (InvalidOperation, ValueError):
                preset_mg = None
            if preset_mg is None or preset_mg <= 0 or len(args) > 2:
                self._emit(mtsics.format_reply("SR", "L"))
                return
        self._sr = (None, preset_mg)

    def _sr_tick(self) -> None:
        """One SR step of the print loop: stable value after a change, dynamic values during it."""
        assert self._sr is not None
        last, preset = self._sr
        if self.is_overloaded() or self.underload:
            self._emit(mtsics.format_reply("S", "+" if self.is_overloaded() else "-"))
            return
        digit_mg = 10.0 ** -self._sics_decimals("g") * 1000.0
        threshold = preset if preset is not None else max(0.125 * abs(last or 0.0), 30 * digit_mg)
        changed = last is None or abs(self.net_mg - last) >= threshold
        if self.is_stable():
            if changed:
                self._emit(self._sics_line())
                self._sr = (self.net_mg, preset)
        elif changed:
            self._emit(self._sics_line())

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
            elif self._sr is not None:
                self._sr_tick()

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
        if self.is_overloaded() or self.underload:
            return mtsics.format_reply("S", "+" if self.is_overloaded() else "-")
        return self._sics_weight(self.net_mg, stable=self.is_stable())
