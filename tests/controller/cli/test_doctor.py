"""`powderbot doctor` against real protocol peers: a Sartorius SBI emulator on a pty and a
RealSense recording, with the simulated arm and gripper; nothing moves."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from powderbot.controller.cli.doctor import _check
from powderbot.controller.lab.config import LabConfig, default_lab_text, parse_lab
from powderbot.drivers.balances.emulator import BalanceEmulator
from powderbot.drivers.realsense.recording import write_recording


def _lab_with(scale_port: str, recording: Path) -> LabConfig:
    text = default_lab_text()
    head, _, tail = text.partition("[devices.scale]")
    _, _, rest = tail.partition("[devices.camera]")
    _, _, after_camera = rest.partition("[sim]")
    devices = (
        "[devices.scale]\n"
        f'driver = "sartorius-sbi"\nport = "{scale_port}"\nparity = "N"\ntimeout_s = 1.0\n'
        "[devices.camera]\n"
        f'driver = "realsense"\nplayback_file = "{recording}"\n'
    )
    return parse_lab(head + devices + "[sim]" + after_camera, "test-lab.toml")


async def test_doctor_reports_each_configured_device_without_motion(tmp_path: Path) -> None:
    recording = tmp_path / "frames.db3"
    frames = [np.full((480, 640, 3), i * 40, np.uint8) for i in range(3)]
    write_recording(recording, frames)
    emulator = BalanceEmulator("sbi", mass_mg=1234.0)
    port = await emulator.start_pty()
    try:
        report = await _check(_lab_with(port, recording))
    finally:
        await emulator.close()
    assert all(entry["ok"] for entry in report.values()), report
    assert report["scale"]["driver"] == "sartorius-sbi"
    assert report["scale"]["info"]["reading_mg"] == 1234.0
    assert report["camera"]["info"]["frame_shape"] == "480x640x3"
    assert report["gripper"]["info"]["activated"] is False  # doctor never activates (that moves the fingers)


async def test_doctor_names_the_device_that_does_not_answer(tmp_path: Path) -> None:
    recording = tmp_path / "frames.db3"
    write_recording(recording, [np.zeros((480, 640, 3), np.uint8)])
    emulator = BalanceEmulator("sbi", mass_mg=10.0)
    port = await emulator.start_pty()
    emulator.silent = True
    try:
        report = await _check(_lab_with(port, recording))
    finally:
        await emulator.close()
    assert report["scale"]["ok"] is False
    assert "DeviceTimeout" in report["scale"]["error"]
    assert report["arm"]["ok"] and report["camera"]["ok"]
