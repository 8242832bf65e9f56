"""Peer test: pyrobotiqgripper (an independent Modbus RTU client) against `powderbot emulate gripper`.

The emulator runs as the CLI runs it, in its own process on a pty; the client (synchronous,
pymodbus underneath, FC03/04/16/23) runs in a worker thread. Pinned in the `test` extra.
"""

from __future__ import annotations

import asyncio
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("pyrobotiqgripper", reason="peer test needs pyrobotiqgripper (pinned in the test extra)")

import pyrobotiqgripper  # noqa: E402

POWDERBOT = str(Path(sys.executable).with_name("powderbot"))


@pytest.fixture
def emulated_gripper() -> Iterator[str]:
    """`powderbot emulate gripper --object-position 140` in a subprocess; yields its pty path."""
    proc = subprocess.Popen(
        [POWDERBOT, "emulate", "gripper", "--object-position", "140"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        match = re.search(r"emulator on (\S+) ", line)
        if match is None:
            proc.kill()
            pytest.fail(f"emulate gripper printed {line!r}; stderr: {proc.stderr.read() if proc.stderr else ''}")
        yield match.group(1)
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


def _session(port: str) -> dict[str, Any]:
    gripper = pyrobotiqgripper.RobotiqGripper(com_port=port, device_id=9)
    try:
        seen: dict[str, Any] = {}
        gripper.activate()
        seen["activated"] = gripper.isActivated()
        gripper.open()
        seen["open_position"] = gripper.position()
        gripper.close()
        seen["closed_position"] = gripper.position()
        seen["object"] = gripper.objectDetection()
        gripper.open()
        gripper.move(100)
        seen["moved_to"] = gripper.position()
        gripper.stop()
        seen["status"] = gripper.status()
        return seen
    finally:
        gripper.disconnect()


async def test_activate_open_close_on_object_move_and_stop(emulated_gripper: str) -> None:
    seen = await asyncio.to_thread(_session, emulated_gripper)
    assert seen["activated"]
    assert seen["open_position"] == 0
    assert seen["closed_position"] == 140  # stopped on the object
    assert seen["moved_to"] == 100
    assert seen["object"] == 2  # gOBJ: contact while closing
    status = seen["status"]
    assert (status["gGTO"], status["gSTA"], status["gFLT"], status["gCU"]) == (0, 3, 0, 0)  # stopped, idle


def _robotiq2f_session(port: str) -> dict[str, Any]:
    """robotiq2f 0.2.0 as its README drives a 2F-85: reset (deactivate, activate), go_to, status.

    It finds its port by a udev serial number; here its finder is handed the pty instead. Its
    synchronous mode (`async_control=False`) waits for each motion to end by polling the status,
    but it caches a status for 1/200 s: a `go_to` within 5 ms of the last read sees the old "not
    moving" and returns before the fingers move (theirs; seen here). `go_to` below drops that
    cache first, as a careful user of it would.
    """
    import robotiq2f.robotiq2f as r2f

    finder = r2f.LinuxFindTTYWithSerialNumber
    original = finder.find
    finder.find = lambda self, serial_number: port if serial_number == "EMULATED" else None
    try:
        gripper = r2f.Robotiq2F85(serial_number="EMULATED", async_control=False)
    finally:
        finder.find = original

    def go_to(opening: float, speed: float, force: float) -> None:
        gripper._last_status_time = None  # see the docstring: its cache would end the wait at once
        gripper.go_to(opening=opening, speed=speed, force=force)

    try:
        seen: dict[str, Any] = {}
        gripper.reset()
        seen["activated"] = gripper.is_activated
        go_to(r2f.Robotiq2F85.MAX_OPENING, 150, 235)
        seen["open_mm"] = gripper.opening
        go_to(0, 150, 100)
        status = gripper.read_status_sync()
        seen["closed_mm"], seen["object"], seen["moving"] = status.opening, status.obj_detected, status.moving
        seen["fault"] = gripper.in_fault
        go_to(60, 20, 20)
        seen["goal_mm"], seen["at_mm"] = gripper.goal_opening, gripper.opening
        gripper.deactivate()
        seen["reset_after"] = gripper.is_reset
        return seen
    finally:
        gripper.close()


async def test_robotiq2f_resets_opens_closes_on_the_object_and_moves(emulated_gripper: str) -> None:
    seen = await asyncio.to_thread(_robotiq2f_session, emulated_gripper)
    assert seen["activated"]
    # its own count→mm map, (230 − count) × 0.39 clamped to 85 mm: fully open asks count 12 (85.02 mm)
    assert seen["open_mm"] == 85.0
    assert seen["closed_mm"] == pytest.approx((230 - 140) * 0.39)  # stopped on the object at 140
    assert seen["object"] and not seen["moving"] and not seen["fault"]
    assert seen["goal_mm"] == pytest.approx((230 - 76) * 0.39) == seen["at_mm"]  # 60 mm → count 76, short of it
    assert seen["reset_after"]
