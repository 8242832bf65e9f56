"""Robotiq 2F-85: codec against the manual's frames, driver against the Modbus emulator over socat."""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymodbus.framer.rtu import FramerRTU

from powderbot.drivers.errors import DeviceFault, DeviceTimeout
from powderbot.drivers.protocols import Gripper, GripperObject
from powderbot.drivers.robotiq.emulator import RobotiqEmulator
from powderbot.drivers.robotiq.gripper import RobotiqGripper
from powderbot.drivers.robotiq.modbus_codec import (
    CLEAR,
    FaultSeverity,
    classify_fault,
    decode_status,
    encode_status,
    pack_command,
)
from powderbot.drivers.settings import RobotiqRtuSettings

# (frame from hardware.md, registers the FC16 request carries)
WRITE_FRAMES = [
    ("09 10 03 E8 00 03 06 01 00 00 00 00 00 72 E1", pack_command(activate=True, speed=0, force=0)),
    ("09 10 03 E8 00 03 06 00 00 00 00 00 00 73 30", list(CLEAR)),
    ("09 10 03 E8 00 03 06 09 00 00 FF FF FF 42 29", pack_command(activate=True, go_to=True, position=255)),
    ("09 10 03 E8 00 03 06 09 00 00 00 FF FF 72 19", pack_command(activate=True, go_to=True, position=0)),
]
OTHER_FRAMES = ["09 10 03 E8 00 03 01 30", "09 04 07 D0 00 01 30 0F", "09 04 02 31 00 4D 61"]


def frame(hex_text: str) -> bytes:
    return bytes.fromhex(hex_text)


@pytest.mark.parametrize("hex_text", [f for f, _ in WRITE_FRAMES] + OTHER_FRAMES)
def test_manual_frames_have_valid_crc(hex_text: str) -> None:
    data = frame(hex_text)
    assert FramerRTU.compute_CRC(data[:-2]) == int.from_bytes(data[-2:], "big")


@pytest.mark.parametrize(("hex_text", "registers"), WRITE_FRAMES)
def test_packed_registers_match_the_manual_frames(hex_text: str, registers: list[int]) -> None:
    payload = frame(hex_text)[7:-2]
    assert [int.from_bytes(payload[i : i + 2], "big") for i in (0, 2, 4)] == registers


def test_status_reply_decodes_as_activated_and_idle() -> None:
    status_register = int.from_bytes(frame("09 04 02 31 00 4D 61")[3:5], "big")
    status = decode_status([status_register, 0, 0])
    assert (status.g_act, status.g_sta, status.g_gto, status.g_obj) == (True, 3, False, 0)
    assert status.activated


def test_decode_splits_fault_echo_position_and_current() -> None:
    status = decode_status([0xB900, 0x2E80, 0xC814])
    assert (status.g_obj, status.g_sta, status.g_gto, status.g_act) == (2, 3, True, True)
    assert (status.k_flt, status.g_flt, status.g_pr, status.g_po, status.current_ma) == (
        2,
        0xE,
        0x80,
        200,
        200,
    )
    assert status.severity is FaultSeverity.MAJOR
    assert encode_status(status) == [0xB900, 0x2E80, 0xC814]


@pytest.mark.parametrize(
    ("code", "severity"),
    [
        (0, FaultSeverity.NONE),
        (5, FaultSeverity.PRIORITY),
        (7, FaultSeverity.PRIORITY),
        (8, FaultSeverity.MINOR),
        (9, FaultSeverity.MINOR),
        (10, FaultSeverity.MAJOR),
        (15, FaultSeverity.MAJOR),
        (3, FaultSeverity.UNKNOWN),
    ],
)
def test_faults_are_classified_as_the_manual_says(code: int, severity: FaultSeverity) -> None:
    assert classify_fault(code) is severity


def test_pack_rejects_out_of_range_bytes() -> None:
    with pytest.raises(ValueError, match="position"):
        pack_command(activate=True, position=256)


def test_decode_rejects_a_short_reply() -> None:
    with pytest.raises(ValueError):
        decode_status([0, 0])


# -- driver against the emulator ------------------------------------------------------------------


@pytest.fixture
def pty_pair(tmp_path: Path) -> Iterator[tuple[str, str]]:
    socat = shutil.which("socat")
    assert socat, "socat is required for the Robotiq transport tests"
    a, b = tmp_path / "gripper", tmp_path / "driver"
    proc = subprocess.Popen(
        [socat, f"pty,raw,echo=0,link={a}", f"pty,raw,echo=0,link={b}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        for _ in range(200):
            if a.exists() and b.exists():
                break
            if proc.poll() is not None:
                pytest.fail(f"socat exited: {proc.stderr.read().decode() if proc.stderr else ''}")
            subprocess.run(["sleep", "0.01"], check=True)  # waiting for socat's links, not for time
        yield str(a), str(b)
    finally:
        proc.terminate()
        proc.wait(timeout=5)


@pytest.fixture
async def emulator(pty_pair: tuple[str, str]) -> AsyncIterator[RobotiqEmulator]:
    emu = RobotiqEmulator(pty_pair[0], activation_s=0.1, full_stroke_s=0.1, object_position=140)
    await emu.start()
    yield emu
    await emu.stop()


@pytest.fixture
async def gripper(emulator: RobotiqEmulator, pty_pair: tuple[str, str]) -> AsyncIterator[RobotiqGripper]:
    settings = RobotiqRtuSettings(
        driver="robotiq-rtu", port=pty_pair[1], timeout_s=0.3, activation_timeout_s=2, motion_timeout_s=2
    )
    g = RobotiqGripper(settings)
    await g.connect()
    yield g
    await g.close()


async def test_activation_clears_then_sets_ract_and_waits_for_gsta_3(
    gripper: RobotiqGripper, emulator: RobotiqEmulator
) -> None:
    assert isinstance(gripper, Gripper)
    assert not (await gripper.status()).activated
    status = await gripper.activate()
    assert status.activated
    assert emulator.writes[:2] == [list(CLEAR), pack_command(activate=True, speed=0, force=0)]


async def test_grip_stops_on_contact_with_the_object(gripper: RobotiqGripper) -> None:
    await gripper.activate()
    status = await gripper.grip(speed=200, force=100)
    assert status.object_status is GripperObject.CONTACT_CLOSING
    assert status.holding
    assert status.position == 140


async def test_grip_without_an_object_closes_fully(
    gripper: RobotiqGripper, emulator: RobotiqEmulator
) -> None:
    emulator.object_position = None
    await gripper.activate()
    status = await gripper.grip()
    assert (status.object_status, status.position, status.holding) == (GripperObject.AT_TARGET, 255, False)
    opened = await gripper.open()
    assert (opened.object_status, opened.position) == (GripperObject.AT_TARGET, 0)


async def test_major_fault_mid_grip_fails_the_grip_naming_the_fault(
    gripper: RobotiqGripper, emulator: RobotiqEmulator
) -> None:
    emulator.full_stroke_s = 0.5
    await gripper.activate()
    emulator.inject_fault_at(60, 0x0E)
    with pytest.raises(DeviceFault, match=r"robotiq on .*driver: .*fault 0x0E: overcurrent"):
        await gripper.grip(speed=255)
    assert 60 <= (await gripper.status()).position < 140


async def test_grip_after_a_major_fault_reactivates_first(
    gripper: RobotiqGripper, emulator: RobotiqEmulator
) -> None:
    await gripper.activate()
    emulator.inject_fault(0x0E)
    faulted = await gripper.status()
    assert (faulted.fault_code, faulted.activated) == (0x0E, False)
    status = await gripper.grip()
    assert (status.fault_code, status.holding) == (0, True)
    assert emulator.writes[-3:-1] == [list(CLEAR), pack_command(activate=True, speed=0, force=0)]


async def test_motion_before_activation_is_refused(gripper: RobotiqGripper) -> None:
    with pytest.raises(DeviceFault, match="not activated"):
        await gripper.grip()


async def test_silent_gripper_times_out_naming_the_port(
    gripper: RobotiqGripper, emulator: RobotiqEmulator
) -> None:
    await emulator.stop()
    with pytest.raises(DeviceTimeout, match=r"robotiq on .*driver"):
        await gripper.status()


# -- the emulator as the manual describes the gripper --------------------------------------------


@pytest.fixture
async def own_pty() -> AsyncIterator[tuple[RobotiqEmulator, str]]:
    emu = RobotiqEmulator(activation_s=0.05, full_stroke_s=0.05)
    try:
        yield emu, await emu.start()
    finally:
        await emu.stop()


def _client(port: str) -> Any:
    from pymodbus.client import AsyncModbusSerialClient

    return AsyncModbusSerialClient(port=port, baudrate=115200, timeout=0.3, retries=0)


async def test_a_major_fault_stays_visible_until_a_new_rising_edge_of_ract(
    gripper: RobotiqGripper, emulator: RobotiqEmulator
) -> None:
    await gripper.activate()
    emulator.inject_fault(0x0E)
    emulator._command(pack_command(activate=True, go_to=True, position=255))  # a go-to does not mask it
    assert emulator.status().g_flt == 0x0E
    emulator._command(list(CLEAR))  # rACT = 0 alone does not clear a major fault
    assert emulator.status().g_flt == 0x0E
    emulator._command(pack_command(activate=True, speed=0, force=0))
    assert emulator.status().g_flt == 0


async def test_idle_current_is_zero(gripper: RobotiqGripper, emulator: RobotiqEmulator) -> None:
    await gripper.activate()
    assert emulator.status().current_ma == 0


async def test_other_device_ids_get_silence_and_the_map_is_eight_registers_each_way(
    own_pty: tuple[RobotiqEmulator, str],
) -> None:
    emu, port = own_pty
    client = _client(port)
    await client.connect()
    try:
        replies = await client.read_input_registers(0x07D0, count=8, device_id=9)
        assert not replies.isError() and len(replies.registers) == 8 and replies.registers[3:] == [0] * 5
        beyond = await client.read_input_registers(0x07D0, count=9, device_id=9)
        assert beyond.isError() and beyond.exception_code == 0x02
        echo = await client.write_registers(0x03E8, [0x0100, 0, 0, 0, 0, 0, 0, 0], device_id=9)
        assert not echo.isError()
        read_back = await client.read_holding_registers(0x03E8, count=3, device_id=9)
        assert read_back.registers == [0x0100, 0, 0]
        bad_write = await client.write_register(0x07D0, 1, device_id=9)
        assert bad_write.isError() and bad_write.exception_code == 0x02
        with pytest.raises(Exception):  # noqa: B017 - pymodbus raises its own timeout type
            await client.read_input_registers(0x07D0, count=3, device_id=10)
        assert (10, 0x04) in emu.requests
    finally:
        client.close()


def test_emulate_gripper_command_parses() -> None:
    import argparse

    from powderbot.controller.cli import emulate as cli_emulate

    parser = argparse.ArgumentParser(prog="powderbot")
    cli_emulate.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["emulate", "gripper", "--device-id", "3"])
    assert (args.device, args.device_id, args.object_position) == ("gripper", 3, None)
    assert callable(args.func)
