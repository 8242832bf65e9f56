"""`powderbot doctor`: connect to every configured device without moving anything, and report."""

from __future__ import annotations

import argparse
import inspect
import json
from dataclasses import asdict, is_dataclass
from typing import TYPE_CHECKING, Any

from powderbot.controller.cli.common import json_parent, lab_parent, use
from powderbot.controller.cli.exit_codes import EXIT_FAILED, EXIT_OK

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    from powderbot.controller.lab.config import LabConfig


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = subparsers.add_parser(
        "doctor",
        help="check every configured device (no motion)",
        description="Connect to the arm, gripper, scale, camera and microphone of a lab file and print what each "
        "reports (model, serial, firmware, status). Nothing moves: the gripper is not activated.",
    )
    use(p, lab_parent(help='lab file (default: the simulated lab)'))
    use(p, json_parent())
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from powderbot.controller.lab.config import load_lab
    from powderbot.controller.lab.logs import configure_logging

    configure_logging(json=False, level="WARNING")
    lab = load_lab(args.lab)
    report = asyncio.run(_check(lab))
    if args.json:
        print(json.dumps(report))
    else:
        for role, entry in report.items():
            mark = "ok  " if entry["ok"] else "FAIL"
            detail = entry.get("error") or ", ".join(f"{k}={v}" for k, v in entry["info"].items())
            print(f"{mark} {role:10s} {entry['driver']:14s} {detail}")
    return EXIT_OK if all(e["ok"] for e in report.values()) else EXIT_FAILED  # as the exit-code table says


async def _check(lab: LabConfig) -> dict[str, dict[str, Any]]:
    from powderbot.controller.lab.devices import build_devices
    from powderbot.drivers.clock import ScaledClock
    from powderbot.drivers.lab.materials import builtin_library

    devices = build_devices(lab, builtin_library().materials[0], ScaledClock(1.0))
    settings = lab.devices
    report: dict[str, dict[str, Any]] = {}
    roles: list[tuple[str, Any, str]] = [
        ("arm", devices.arm, settings.arm.driver),
        ("gripper", devices.gripper, settings.gripper.driver),
        ("scale", devices.scale, settings.scale.driver),
        ("camera", devices.camera, settings.camera.driver),
    ]
    if devices.microphone is not None:
        roles.append(("microphone", devices.microphone, settings.microphone.driver))
    for role, device, driver in roles:
        entry: dict[str, Any] = {"driver": driver, "name": device.name, "ok": False, "info": {}}
        try:
            await device.connect()
            entry["info"] = await _describe(role, device)
            entry["ok"] = True
        except Exception as exc:  # report every device, whatever fails
            entry["error"] = f"{type(exc).__name__}: {exc}"
        finally:
            try:
                await device.close()
            except Exception as exc:  # noqa: BLE001 - a report, not a recovery
                entry.setdefault("close_error", str(exc))
        report[role] = entry
    return report


async def _describe(role: str, device: Any) -> dict[str, Any]:
    """What each kind of device can say about itself without moving."""
    info: dict[str, Any] = {}
    if hasattr(device, "info"):
        value = device.info()
        value = await value if inspect.isawaitable(value) else value
        info.update(_plain(value))
    if role == "arm":
        state = await device.state()
        info.update(pose=_plain(state.pose), has_errors=state.has_errors)
    elif role == "gripper":
        status = await device.status()
        info.update(activated=status.activated, object=status.object_status.name, fault=status.fault_code)
    elif role == "scale":
        reading = await device.read()
        info.update(reading_mg=reading.mass_mg, stable=reading.stable)
    elif role == "camera":
        frame = await device.frame()
        info.update(frame_shape="x".join(map(str, frame.color_bgr.shape)))
    elif role == "microphone":
        block = await device.read(0.2)  # 0.2 s of the room: the level says whether the input is live
        import numpy as np

        rms = float(np.sqrt(np.mean(np.square(block.samples, dtype=np.float64)))) if len(block.samples) else 0.0
        info.update(sample_rate_hz=block.sample_rate_hz, rms_dbfs=round(20.0 * np.log10(max(rms, 1e-12)), 1))
    return info


def _plain(value: Any) -> dict[str, Any]:
    if is_dataclass(value) and not isinstance(value, type):
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(value).items()}
    if isinstance(value, dict):
        return dict(value)
    return {"info": str(value)}
