"""One thin line-oriented serial transport (pyserial-asyncio) shared by the balance drivers.

It knows nothing of any protocol: it sends bytes, hands back cleaned lines, keeps exchanges from
interleaving, and reopens the port after an I/O error. `port` may be a device, a pty path or a
pyserial URL such as `socket://host:port` (a serial-to-Ethernet converter, or a test fake).
"""

from __future__ import annotations

import asyncio
import termios
from collections.abc import Callable
from contextlib import suppress

import serial
import serial_asyncio
import structlog

from powderbot.drivers.errors import DeviceNotConnected, DeviceTimeout, ProtocolError
from powderbot.drivers.protocols import Clock
from powderbot.drivers.settings import SerialSettings

log = structlog.get_logger(__name__)

_IO_ERRORS = (OSError, serial.SerialException, ConnectionError)


class LinkLost(DeviceNotConnected):
    """The port failed under us (I/O error, EOF, converter gone); `request` reopens it."""


def describe(data: bytes) -> str:
    """A command as a person reads it in an error message: b'\\x1bP\\r\\n' → 'ESC P'."""
    text = data.rstrip(b"\r\n").decode("ascii", "backslashreplace")
    return text.replace("\x1b", "ESC ").strip() or repr(data)


def clean_line(raw: bytes) -> bytes | None:
    """The line without CR LF and without anything up to its last non-printable byte.

    No balance sends control or 8-bit bytes inside a line, so such bytes are line noise (or a
    partial line glued to garbage); what follows them is the real line. None if nothing is left.
    """
    body = raw.rstrip(b"\r\n")
    cut = -1
    for index, byte in enumerate(body):
        if not 32 <= byte < 127:
            cut = index
    body = body[cut + 1 :]
    return body if body.strip() else None


class SerialLines:
    """Line exchanges with one serial device.

    A background task reads lines into a queue, so replies, auto-print lines and garbage are all
    seen in order; `request` drops whatever arrived before its command so a stale line is never
    taken for the reply. Every wait is in robot time through `clock`.
    """

    def __init__(
        self, device: str, settings: SerialSettings, clock: Clock, *, max_line_bytes: int = 256
    ) -> None:
        self.device = device
        self.settings = settings
        self.lock = asyncio.Lock()  # held for a whole exchange or stream
        self._clock = clock
        self._max_line_bytes = max_line_bytes
        self._wanted = False
        self._writer: asyncio.StreamWriter | None = None
        self._pump: asyncio.Task[None] | None = None
        self._queue: asyncio.Queue[bytes | LinkLost] | None = None
        self._lost: LinkLost | None = None

    @property
    def port(self) -> str:
        return self.settings.port

    @property
    def is_open(self) -> bool:
        return self._writer is not None and self._lost is None

    async def open(self) -> None:
        """Open the port; DeviceNotConnected names the port and the OS error if it cannot."""
        self._wanted = True
        if not self.is_open:
            await self._open_link()

    async def close(self) -> None:
        self._wanted = False
        await self._close_link()

    async def _open_link(self) -> None:
        await self._close_link()
        s = self.settings
        try:
            reader, writer = await serial_asyncio.open_serial_connection(
                url=s.port,
                baudrate=s.baudrate,
                bytesize=s.bytesize,
                parity=s.parity,
                stopbits=s.stopbits,
                rtscts=s.rtscts,
                limit=self._max_line_bytes,
            )
        except termios.error as exc:  # e.g. a pty refuses parity and 7 data bits
            raise DeviceNotConnected(
                self.device,
                f"{s.port}: cannot set {s.baudrate} {s.bytesize}{s.parity}{s.stopbits}: {exc} "
                "(a pty, such as the emulator's, accepts only 8N1)",
            ) from exc
        except (*_IO_ERRORS, ValueError) as exc:
            raise DeviceNotConnected(self.device, f"{s.port}: cannot open: {exc}") from exc
        self._writer, self._lost = writer, None
        self._queue = asyncio.Queue()
        self._pump = asyncio.create_task(self._read_lines(reader, self._queue), name=f"{self.device}-reader")
        log.debug("serial_open", device=self.device, port=s.port, baudrate=s.baudrate)

    async def _close_link(self) -> None:
        pump, writer = self._pump, self._writer
        self._pump = self._writer = None
        if pump is not None:
            pump.cancel()
            with suppress(asyncio.CancelledError):
                await pump
        if writer is not None:
            writer.close()
            with suppress(*_IO_ERRORS, TimeoutError):
                async with asyncio.timeout(1.0):
                    await writer.wait_closed()

    async def _read_lines(self, reader: asyncio.StreamReader, queue: asyncio.Queue[bytes | LinkLost]) -> None:
        try:
            while True:
                try:
                    raw = await reader.readuntil(b"\n")
                except asyncio.LimitOverrunError as exc:
                    dropped = await reader.readexactly(exc.consumed)
                    log.warning(
                        "serial_line_too_long", device=self.device, port=self.port, dropped=dropped[:40]
                    )
                    continue
                line = clean_line(raw)
                log.debug("serial_read", device=self.device, raw=raw)
                if line is None:
                    continue
                if len(line) != len(raw.rstrip(b"\r\n")):
                    log.info("serial_garbage_dropped", device=self.device, port=self.port, raw=raw)
                queue.put_nowait(line)
        except asyncio.IncompleteReadError:
            lost = LinkLost(self.device, f"{self.port}: port closed (end of file)")
        except _IO_ERRORS as exc:
            lost = LinkLost(self.device, f"{self.port}: I/O error: {exc}")
        log.warning("serial_link_lost", device=self.device, port=self.port, reason=lost.detail)
        self._lost = lost
        queue.put_nowait(lost)

    def discard_pending(self) -> int:
        """Drop lines received so far (stale replies, auto-print lines); returns how many."""
        dropped = 0
        queue = self._queue
        while queue is not None and not queue.empty():
            item = queue.get_nowait()
            if isinstance(item, LinkLost):
                queue.put_nowait(item)
                break
            dropped += 1
        return dropped

    def _check_open(self) -> None:
        if self._lost is not None:
            raise self._lost
        if self._writer is None:
            raise DeviceNotConnected(self.device, f"{self.port}: not connected (call connect first)")

    async def send(self, data: bytes) -> None:
        self._check_open()
        assert self._writer is not None
        log.debug("serial_write", device=self.device, data=data)
        try:
            self._writer.write(data)
            await self._writer.drain()
        except _IO_ERRORS as exc:
            self._lost = LinkLost(self.device, f"{self.port}: I/O error sending {describe(data)}: {exc}")
            raise self._lost from exc

    async def readline(
        self,
        timeout_s: float | None = None,
        *,
        command: str = "the last command",
        accept: Callable[[bytes], bool] | None = None,
    ) -> bytes:
        """The next line (the next one `accept` takes, others are dropped) within `timeout_s`.

        Raises DeviceTimeout naming device, port and `command` when nothing came, ProtocolError
        naming what did come when only lines `accept` refused arrived, or LinkLost.
        """
        self._check_open()
        assert self._queue is not None
        timeout = self.settings.timeout_s if timeout_s is None else timeout_s
        skipped: list[bytes] = []
        try:
            async with self._clock.timeout(timeout):
                while True:
                    item = await self._queue.get()
                    if isinstance(item, LinkLost):
                        self._queue.put_nowait(item)
                        raise item
                    if accept is None or accept(item):
                        return item
                    skipped.append(item)
                    log.debug("serial_line_skipped", device=self.device, line=item, waiting_for=command)
        except TimeoutError:
            if skipped:
                shown = skipped[-1].decode("ascii", "backslashreplace")
                more = f" (and {len(skipped) - 1} other lines)" if len(skipped) > 1 else ""
                raise ProtocolError(
                    self.device,
                    f"{self.port}: unexpected reply {shown!r} to {command}{more}, "
                    f"no valid reply within {timeout:g} s",
                ) from None
            raise DeviceTimeout(
                self.device, f"{self.port}: no reply to {command} within {timeout:g} s"
            ) from None

    async def request(
        self,
        data: bytes,
        *,
        timeout_s: float | None = None,
        reply: bool = True,
        accept: Callable[[bytes], bool] | None = None,
    ) -> bytes | None:
        """Send `data` and return its reply line (None when `reply` is False), holding the lock.

        After an I/O error the port is closed and reopened up to `reconnect_attempts` times and the
        command sent again; a silent device is not retried (DeviceTimeout).
        """
        async with self.lock:
            return await self.request_locked(data, timeout_s=timeout_s, reply=reply, accept=accept)

    async def request_locked(
        self,
        data: bytes,
        *,
        timeout_s: float | None = None,
        reply: bool = True,
        accept: Callable[[bytes], bool] | None = None,
    ) -> bytes | None:
        """`request` for a caller that already holds `lock`."""
        if not self._wanted:
            raise DeviceNotConnected(self.device, f"{self.port}: not connected (call connect first)")
        command = describe(data)
        attempts = self.settings.reconnect_attempts
        for attempt in range(attempts + 1):
            try:
                if not self.is_open:
                    await self._open_link()
                self.discard_pending()
                await self.send(data)
                if not reply:
                    return None
                return await self.readline(timeout_s, command=command, accept=accept)
            except DeviceNotConnected as exc:
                await self._close_link()
                if attempt == attempts:
                    raise LinkLost(
                        self.device, f"{exc.detail}; gave up on {command} after {attempts} reconnect attempts"
                    ) from exc
                log.warning(
                    "serial_reconnect",
                    device=self.device,
                    port=self.port,
                    attempt=attempt + 1,
                    reason=exc.detail,
                )
                await self._clock.sleep(self.settings.reconnect_delay_s)
        raise AssertionError("unreachable")  # pragma: no cover
