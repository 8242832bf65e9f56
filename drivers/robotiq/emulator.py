"""A Robotiq 2F-85 on a serial port: a pymodbus RTU server whose registers behave like the gripper.

Point it at one end of a `socat pty,raw,echo=0,link=A pty,raw,echo=0,link=B` pair and the real
`RobotiqGripper` driver at the other, and the driver's whole Modbus path is exercised without
hardware: activation takes time, the fingers travel at a speed set by rSP, closing on an object
stops with gOBJ = 2, and faults can be injected.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusSerialServer
from pymodbus.simulator import DataType, SimData, SimDevice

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

OBJ_MOVING, OBJ_CONTACT_OPENING, OBJ_CONTACT_CLOSING, OBJ_AT_TARGET = 0, 1, 2, 3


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
    """The gripper's register behaviour, served over Modbus RTU on `port`."""

    def __init__(
        self,
        port: str,
        *,
        device_id: int = 9,
        baudrate: int = 115200,
        activation_s: float = 0.3,
        full_stroke_s: float = 0.3,
        object_position: int | None = None,
    ) -> None:
        self.port = port
        self.device_id = device_id
        self.baudrate = baudrate
        self.activation_s = activation_s
        self.full_stroke_s = full_stroke_s  # at rSP = 255; slower speeds scale up to 4× longer
        self.object_position = object_position  # gPO at which closing fingers meet an object
        self.writes: list[list[int]] = []  # every command written, for call-order assertions
        self._g = _Gripper(last_update_s=time.monotonic())
        self._fault_at: tuple[int, int] | None = None  # (gPO, gFLT): fault while the fingers pass there
        self._server: ModbusSerialServer | None = None

    # -- test controls ---------------------------------------------------------------------------

    def inject_fault(self, g_flt: int) -> None:
        """Raise a fault; a major one stops the fingers and holds until rACT is reset."""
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
        return RobotiqStatus(
            g_act=g.act,
            g_gto=g.gto,
            g_sta=g.sta,
            g_obj=g.obj,
            g_flt=g.flt,
            k_flt=0,
            g_pr=g.pr,
            g_po=round(g.po),
            g_cu=30 if g.obj == OBJ_CONTACT_CLOSING else (10 if g.obj == OBJ_MOVING else 0),
        )

    # -- server ----------------------------------------------------------------------------------

    async def start(self) -> None:
        device = SimDevice(
            id=self.device_id,
            simdata=[
                SimData(OUTPUT_ADDRESS, values=[0] * REGISTER_COUNT, datatype=DataType.REGISTERS),
                SimData(INPUT_ADDRESS, values=[0] * REGISTER_COUNT, datatype=DataType.REGISTERS),
            ],
            action=self._on_request,
        )
        self._server = ModbusSerialServer(device, port=self.port, baudrate=self.baudrate)
        await self._server.serve_forever(background=True)

    async def stop(self) -> None:
        if self._server is not None:
            await self._server.shutdown()
            self._server = None

    async def _on_request(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        values: list[int] | list[bool] | None,
    ) -> ExcCodes | None:
        out = OUTPUT_ADDRESS - start_address
        if values is not None:
            if address < OUTPUT_ADDRESS or address + count > OUTPUT_ADDRESS + REGISTER_COUNT:
                return ExcCodes.ILLEGAL_ADDRESS
            command = list(registers[out : out + REGISTER_COUNT])
            command[address - OUTPUT_ADDRESS : address - OUTPUT_ADDRESS + count] = [int(v) for v in values]
            self._command(command)
        inp = INPUT_ADDRESS - start_address
        registers[inp : inp + REGISTER_COUNT] = encode_status(self.status())
        return None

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
        if gto and not act:
            g.flt = 0x07
        elif gto and g.sta != STA_ACTIVATED:
            g.flt = 0x05
        if classify_fault(g.flt) is FaultSeverity.MAJOR:
            gto = False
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
