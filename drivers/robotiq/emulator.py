"""A Robotiq 2F-85 on a serial line: a Modbus RTU device whose registers behave like the gripper.

`start()` serves on a pty of its own (and returns the path a client opens) or on a port it is given,
such as one end of a `socat pty,raw,echo=0,link=A pty,raw,echo=0,link=B` pair. It speaks RTU itself,
as the manual describes the gripper: FC03/FC04 read, FC06/FC16 write, FC23 read/write; 8 output
registers at 0x03E8 and 8 input registers at 0x07D0 (bytes 6–15 reserved, read as 0); a request
for another device id gets no answer (a multi-drop bus), a broadcast (id 0) is obeyed silently,
and a frame with a bad CRC is ignored. Activation takes time, the fingers travel at a speed set by
rSP, closing on an object stops with gOBJ = 2, and faults can be injected; a major fault stays
in gFLT until a new rising edge of rACT, whatever else is written.
"""

from __future__ import annotations

import asyncio
import os
import random
import time
import tty
from contextlib import suppress
from dataclasses import dataclass

import structlog

from powderbot.drivers.faults import FaultsConfig
from powderbot.drivers.robotiq.modbus_codec import (
    INPUT_ADDRESS,
    OUTPUT_ADDRESS,
    R_ACT,
    R_GTO,
    REGISTER_COUNT,
    STA_ACTIVATED,
    STA_ACTIVATING,
    STA_RESET,
    FaultSeverity,
    RobotiqStatus,
    classify_fault,
    encode_status,
)

log = structlog.get_logger(__name__)

BLOCK_REGISTERS = 8  # 16 bytes each way (manual); only the first three carry fields
ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE = 0x01, 0x02, 0x03
IDLE_CURRENT, MOVING_CURRENT = 0, 10  # gCU counts of 10 mA: none at rest; moving is an assumption


def crc16(data: bytes) -> bytes:
    """Modbus RTU CRC-16 (polynomial 0xA001), low byte first as it goes on the wire."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
    return crc.to_bytes(2, "little")


def _request_length(frame: bytes) -> int | None:
    """Length of the RTU request starting `frame` (None: cannot tell yet or unknown function)."""
    if len(frame) < 2:
        return None
    function = frame[1]
    if function in (0x03, 0x04, 0x06):
        return 8
    if function == 0x10:
        return 9 + frame[6] if len(frame) >= 7 else None
    if function == 0x17:
        return 13 + frame[10] if len(frame) >= 11 else None
    return None


OBJ_MOVING, OBJ_CONTACT_OPENING, OBJ_CONTACT_CLOSING, OBJ_AT_TARGET = 0, 1, 2, 3


class _ModbusError(Exception):
    """A request the gripper answers with a Modbus exception `code`."""

    def __init__(self, code: int) -> None:
        super().__init__(code)
        self.code = code


@dataclass
class _Gripper:
    act: bool = False
    gto: bool = False
    pr: int = 0
    sp: int = 0
    fr: int = 0
    sta: int = STA_RESET
    obj: int = OBJ_MOVING
    flt: int = 0
    po: float = 0.0
    activation_done_s: float = 0.0
    last_update_s: float = 0.0


class RobotiqEmulator:
    """The gripper's register behaviour, served over Modbus RTU on `port` (None: a pty of its own)."""

    def __init__(
        self,
        port: str | None = None,
        *,
        device_id: int = 9,
        baudrate: int = 115200,
        activation_s: float = 0.3,
        full_stroke_s: float = 0.3,
        object_position: int | None = None,
        faults: FaultsConfig | None = None,
    ) -> None:
        """`faults.gripper_fault` is the chance that a command raises gFLT 0x0E (overcurrent, major)."""
        self.port = port
        self.faults = faults or FaultsConfig()
        self._fault_rng = random.Random(f"gripper:{self.faults.seed}")
        self.device_id = device_id
        self.baudrate = baudrate  # a pty ignores it; kept for the record
        self.activation_s = activation_s
        self.full_stroke_s = full_stroke_s  # at rSP = 255; slower speeds scale up to 4× longer
        self.object_position = object_position  # gPO at which closing fingers meet an object
        self.writes: list[list[int]] = []  # every command written, for call-order assertions
        self.requests: list[tuple[int, int]] = []  # (device id, function code) of every valid frame
        self._g = _Gripper(last_update_s=time.monotonic())
        self._output = [0] * BLOCK_REGISTERS
        self._fault_at: tuple[int, int] | None = None  # (gPO, gFLT): fault while the fingers pass there
        self._fd: int | None = None
        self._keep_fd: int | None = None  # our pty's slave, held open so clients can come and go
        self._inbuf = b""
        self._stale: asyncio.TimerHandle | None = None

    # -- test controls ---------------------------------------------------------------------------

    def inject_fault(self, g_flt: int) -> None:
        """Raise a fault; a major one stops the fingers and holds until a new rising edge of rACT."""
        self._advance()
        self._g.flt = g_flt
        if classify_fault(g_flt) is FaultSeverity.MAJOR:
            self._g.gto = False
            self._g.sta = STA_RESET

    def inject_fault_at(self, position: int, g_flt: int) -> None:
        """Raise `g_flt` once the moving fingers pass `position`: a fault in mid-motion."""
        self._fault_at = (position, g_flt)

    def clear_minor_fault(self) -> None:
        if classify_fault(self._g.flt) is not FaultSeverity.MAJOR:
            self._g.flt = 0

    def status(self) -> RobotiqStatus:
        self._advance()
        g = self._g
        moving = g.sta == STA_ACTIVATED and g.gto and g.obj == OBJ_MOVING
        holding = g.obj in (OBJ_CONTACT_CLOSING, OBJ_CONTACT_OPENING)
        current = MOVING_CURRENT if moving else (round(5 + 25 * g.fr / 255) if holding else IDLE_CURRENT)
        return RobotiqStatus(
            g_act=g.act,
            g_gto=g.gto,
            g_sta=g.sta,
            g_obj=g.obj,
            g_flt=g.flt,
            k_flt=0,
            g_pr=g.pr,
            g_po=round(g.po),
            g_cu=current,
        )

    # -- serial line -----------------------------------------------------------------------------

    async def start(self) -> str:
        """Serve on `port` (or a new pty); returns the path a Modbus client should open."""
        if self.port is None:
            master, slave = os.openpty()
            tty.setraw(slave)
            self._fd, self._keep_fd = master, slave
            path = os.ttyname(slave)
        else:
            self._fd = os.open(self.port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            tty.setraw(self._fd)
            path = self.port
        os.set_blocking(self._fd, False)
        asyncio.get_running_loop().add_reader(self._fd, self._on_readable)
        return path

    async def stop(self) -> None:
        """Stop answering and close the line (idempotent)."""
        if self._stale is not None:
            self._stale.cancel()
        if self._fd is not None:
            asyncio.get_running_loop().remove_reader(self._fd)
            os.close(self._fd)
            self._fd = None
        if self._keep_fd is not None:
            os.close(self._keep_fd)
            self._keep_fd = None

    def _on_readable(self) -> None:
        assert self._fd is not None
        try:
            data = os.read(self._fd, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:  # EIO on a socat pty whose other end is gone for a moment
            return
        self._inbuf += data
        self._process()
        if self._stale is not None:
            self._stale.cancel()
        if self._inbuf:  # an unfinished or unknown frame: drop it after a silent interval
            self._stale = asyncio.get_running_loop().call_later(0.05, self._drop_stale)

    def _drop_stale(self) -> None:
        if self._inbuf:
            log.debug("robotiq_emulator_dropped", data=self._inbuf.hex(" "))
        self._inbuf = b""

    def _process(self) -> None:
        while len(self._inbuf) >= 4:
            length = _request_length(self._inbuf)
            if length is None:
                length = self._unknown_function_length()
                if length is None:
                    return
            if len(self._inbuf) < length:
                return
            frame, rest = self._inbuf[:length], self._inbuf[length:]
            if crc16(frame[:-2]) != frame[-2:]:
                self._inbuf = self._inbuf[1:]  # noise: resynchronise one byte on (a device stays silent)
                continue
            self._inbuf = rest
            reply = self._handle(frame[:-2])
            if reply is not None and self._fd is not None:
                with suppress(BlockingIOError, OSError):
                    os.write(self._fd, reply + crc16(reply))

    def _unknown_function_length(self) -> int | None:
        """For a function the gripper lacks: the shortest prefix with a valid CRC, if any."""
        for length in range(4, len(self._inbuf) + 1):
            if crc16(self._inbuf[: length - 2]) == self._inbuf[length - 2 : length]:
                return length
        return None

    def _handle(self, pdu: bytes) -> bytes | None:
        """Answer one request (id + function + data, CRC stripped); None: stay silent."""
        unit, function = pdu[0], pdu[1]
        self.requests.append((unit, function))
        if unit not in (self.device_id, 0):
            return None  # another device on the bus
        try:
            data = self._execute(function, pdu[2:])
        except _ModbusError as exc:
            data = bytes([function | 0x80, exc.code])
        return None if unit == 0 else bytes([unit]) + data

    def _execute(self, function: int, body: bytes) -> bytes:
        def word(i: int) -> int:
            """The big-endian 16-bit field at byte `i` of the request body."""
            return int.from_bytes(body[i : i + 2], "big")

        if function in (0x03, 0x04):
            address, count = word(0), word(2)
            values = self._read(address, count)
            return bytes([function, 2 * count]) + b"".join(v.to_bytes(2, "big") for v in values)
        if function == 0x06:
            address, value = word(0), word(2)
            self._write(address, [value])
            return bytes([function]) + body[:4]
        if function == 0x10:
            address, count, size = word(0), word(2), body[4]
            if not 1 <= count <= 123 or size != 2 * count:
                raise _ModbusError(ILLEGAL_VALUE)
            self._write(address, [word(5 + 2 * i) for i in range(count)])
            return bytes([function]) + body[:4]
        if function == 0x17:
            read_at, read_count, write_at, write_count, size = word(0), word(2), word(4), word(6), body[8]
            if not 1 <= write_count <= 121 or size != 2 * write_count:
                raise _ModbusError(ILLEGAL_VALUE)
            self._write(write_at, [word(9 + 2 * i) for i in range(write_count)])  # the write comes first
            values = self._read(read_at, read_count)
            return bytes([function, 2 * read_count]) + b"".join(v.to_bytes(2, "big") for v in values)
        raise _ModbusError(ILLEGAL_FUNCTION)

    def _read(self, address: int, count: int) -> list[int]:
        if not 1 <= count <= 125:
            raise _ModbusError(ILLEGAL_VALUE)
        for base, block in ((OUTPUT_ADDRESS, self._output), (INPUT_ADDRESS, self._input_block())):
            if base <= address and address + count <= base + BLOCK_REGISTERS:
                return block[address - base : address - base + count]
        raise _ModbusError(ILLEGAL_ADDRESS)

    def _write(self, address: int, values: list[int]) -> None:
        if not (OUTPUT_ADDRESS <= address and address + len(values) <= OUTPUT_ADDRESS + BLOCK_REGISTERS):
            raise _ModbusError(ILLEGAL_ADDRESS)
        offset = address - OUTPUT_ADDRESS
        self._output[offset : offset + len(values)] = values
        if offset < REGISTER_COUNT:
            self._command(list(self._output[:REGISTER_COUNT]))
        rate = self.faults.gripper_fault
        if rate > 0.0 and self._fault_rng.random() < rate:
            self.inject_fault(0x0E)  # injected: overcurrent, held until a new rising edge of rACT

    def _input_block(self) -> list[int]:
        return encode_status(self.status()) + [0] * (BLOCK_REGISTERS - REGISTER_COUNT)

    # -- behaviour -------------------------------------------------------------------------------

    def _command(self, regs: list[int]) -> None:
        self._advance()
        self.writes.append(regs)
        g = self._g
        action = regs[0] >> 8
        act, gto = bool(action & R_ACT), bool(action & R_GTO)
        if act and not g.act:  # rising edge: (re)activate, clearing any fault
            g.flt = 0
            g.sta = STA_ACTIVATING
            g.activation_done_s = time.monotonic() + self.activation_s
        elif not act:
            g.sta = STA_RESET
            if classify_fault(g.flt) is not FaultSeverity.MAJOR:
                g.flt = 0
        g.act = act
        g.pr, g.sp, g.fr = regs[1] & 0xFF, regs[2] >> 8, regs[2] & 0xFF
        if classify_fault(g.flt) is FaultSeverity.MAJOR:
            g.gto = False  # nothing moves, and nothing overwrites the fault, until a new rising edge
            return
        if gto and not act:
            g.flt = 0x07
        elif gto and g.sta != STA_ACTIVATED:
            g.flt = 0x05
        elif classify_fault(g.flt) is FaultSeverity.PRIORITY:
            g.flt = 0  # a valid command clears a priority fault
        if gto and (not g.gto or g.obj != OBJ_MOVING):
            g.obj = OBJ_MOVING
        g.gto = gto

    def _advance(self) -> None:
        """Bring activation and finger travel up to the present moment."""
        g = self._g
        now = time.monotonic()
        dt, g.last_update_s = now - g.last_update_s, now
        if g.sta == STA_ACTIVATING and now >= g.activation_done_s:
            g.sta, g.po = STA_ACTIVATED, 0.0
            if g.flt == 0x05:
                g.flt = 0
        if g.sta != STA_ACTIVATED or not g.gto or g.obj != OBJ_MOVING:
            return
        rate = 255.0 / self.full_stroke_s * (0.25 + 0.75 * g.sp / 255.0)  # counts per second
        step = rate * dt
        start = g.po
        if g.pr > g.po:
            stop_at = float(g.pr)
            if self.object_position is not None and g.po <= self.object_position <= g.pr:
                stop_at = float(self.object_position)
            g.po = min(stop_at, g.po + step)
            if g.po >= stop_at:
                g.obj = OBJ_CONTACT_CLOSING if stop_at < g.pr else OBJ_AT_TARGET
        else:
            g.po = max(float(g.pr), g.po - step)
            if g.po <= g.pr:
                g.obj = OBJ_AT_TARGET
        if self._fault_at is not None and min(start, g.po) <= self._fault_at[0] <= max(start, g.po):
            code, self._fault_at = self._fault_at[1], None
            self.inject_fault(code)
