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
