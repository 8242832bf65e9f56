"""Robotiq 2F-85 over Modbus RTU (pymodbus): activate, open, grip until contact, status.

Every exchange has a timeout and every error names the gripper and its port. Register packing is
in `robotiq_codec`; this module is only the transport and the polling sequences of the manual.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

import structlog
from pymodbus.client import AsyncModbusSerialClient
from pymodbus.exceptions import ModbusException

from powderbot.drivers.errors import (
    DeviceFault,
    DeviceNotConnected,
    DeviceTimeout,
    ProtocolError,
)
from powderbot.drivers.protocols import GripperObject, GripperStatus
from powderbot.drivers.robotiq.modbus_codec import (
    CLEAR,
    INPUT_ADDRESS,
    OUTPUT_ADDRESS,
    REGISTER_COUNT,
    FaultSeverity,
    RobotiqStatus,
    decode_status,
    describe_fault,
    pack_command,
)
from powderbot.drivers.settings import RobotiqRtuSettings

log = structlog.get_logger(__name__)

POLL_INTERVAL_S = 0.02
OPEN, CLOSED = 0, 255


class RobotiqGripper:
    """The `Gripper` protocol on a Robotiq 2F-85 (RS-485, Modbus RTU)."""

    def __init__(self, settings: RobotiqRtuSettings, name: str = "robotiq") -> None:
        self.name = name
        self.settings = settings
        self._label = f"{name} on {settings.port}"
        self._client: AsyncModbusSerialClient | None = None

    # -- transport -----------------------------------------------------------------------------

    async def connect(self) -> None:
        log.warning(
            "robotiq_driver_untested_on_hardware",
            device=self.name,
            port=self.settings.port,
            detail="RobotiqGripper was only tested against the Modbus emulator over a pty",
        )
        s = self.settings
        client = AsyncModbusSerialClient(
            s.port, baudrate=s.baudrate, bytesize=8, parity="N", stopbits=1, timeout=s.timeout_s, retries=1
        )
        try:
            ok = await asyncio.wait_for(client.connect(), s.timeout_s * 2)
        except TimeoutError:
            ok = False
        if not ok:
            client.close()
            raise DeviceTimeout(self._label, f"could not open the port within {s.timeout_s * 2} s")
        self._client = client

    async def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    def _client_or_raise(self) -> AsyncModbusSerialClient:
        if self._client is None:
            raise DeviceNotConnected(self._label, "not connected")
        return self._client

    async def _exchange(self, what: str, request: Awaitable[Any]) -> Any:
        budget = self.settings.timeout_s * 3  # pymodbus' own timeout plus one retry
        try:
            reply = await asyncio.wait_for(request, budget)
        except TimeoutError:
            raise DeviceTimeout(self._label, f"no reply to {what} within {budget} s") from None
        except ModbusException as exc:
            raise DeviceTimeout(self._label, f"{what}: {exc}") from exc
        if reply.isError():
            raise ProtocolError(self._label, f"{what}: Modbus exception reply {reply}")
        return reply

    async def write_command(self, registers: Sequence[int]) -> None:
        """FC16 to the three output registers."""
        client = self._client_or_raise()
        request = client.write_registers(OUTPUT_ADDRESS, list(registers), device_id=self.settings.device_id)
        await self._exchange(f"write {list(registers)}", request)

    async def read_status(self) -> RobotiqStatus:
        """FC04 of the three input registers, decoded."""
        client = self._client_or_raise()
        request = client.read_input_registers(
            INPUT_ADDRESS, count=REGISTER_COUNT, device_id=self.settings.device_id
        )
        reply = await self._exchange("read status", request)
        try:
            return decode_status(reply.registers)
        except ValueError as exc:
            raise ProtocolError(self._label, f"status: {exc}") from exc

    # -- sequences -----------------------------------------------------------------------------

    async def activate(self) -> GripperStatus:
        """Clear, set rACT, and wait for gSTA == 3 (the fingers open and close once)."""
        await self.write_command(CLEAR)
        await self.write_command(pack_command(activate=True, speed=0, force=0))  # [0x0100, 0, 0]
        status = await self._poll(
            lambda s: s.activated, self.settings.activation_timeout_s, "activation (gSTA == 3)"
        )
        log.info("gripper_activated", device=self.name)
        return _public(status)

    async def open(self, speed: int = 255, force: int = 128) -> GripperStatus:
        return await self._move(OPEN, speed, force)

    async def grip(self, speed: int = 255, force: int = 128) -> GripperStatus:
        """Close until contact or fully closed; `holding` tells which."""
        status = await self._move(CLOSED, speed, force)
        log.info("gripper_closed", device=self.name, holding=status.holding, position=status.position)
        return status

    async def status(self) -> GripperStatus:
        return _public(await self.read_status())

    async def _move(self, position: int, speed: int, force: int) -> GripperStatus:
        current = await self.read_status()
        if current.severity is FaultSeverity.MAJOR:
            log.warning("gripper_reactivating", device=self.name, fault=describe_fault(current.g_flt))
            await self.activate()
        elif not current.activated:
            raise DeviceFault(self._label, "not activated: call activate() first")
        command = pack_command(activate=True, go_to=True, position=position, speed=speed, force=force)
        await self.write_command(command)
        # gOBJ reads 'moving' only once the new request is taken: wait for the echo of rPR first.
        status = await self._poll(
            lambda s: s.g_gto and s.g_pr == position and s.g_obj != 0,
            self.settings.motion_timeout_s,
            f"move to {position}",
        )
        return _public(status)

    async def _poll(
        self, done: Callable[[RobotiqStatus], bool], timeout_s: float, what: str
    ) -> RobotiqStatus:
        deadline = time.monotonic() + timeout_s
        while True:
            status = await self.read_status()
            if status.severity in (FaultSeverity.MAJOR, FaultSeverity.UNKNOWN):
                fault = f"fault 0x{status.g_flt:02X}: {describe_fault(status.g_flt)}"
                raise DeviceFault(self._label, f"{what}: {fault}")
            if done(status):
                return status
            if time.monotonic() > deadline:
                raise DeviceTimeout(self._label, f"{what} not done within {timeout_s} s (last {status})")
            await asyncio.sleep(POLL_INTERVAL_S)


def _public(s: RobotiqStatus) -> GripperStatus:
    return GripperStatus(
        activated=s.activated, object_status=GripperObject(s.g_obj), position=s.g_po, fault_code=s.g_flt
    )
