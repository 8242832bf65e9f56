"""Record a session: wrap a `Devices` bundle so every driver call lands in a session folder.

PyLabRobot's capture idea: each call's arguments, reply (or error) and clock times are written
as it finishes, camera frames the controller consumed go to a frame store, and a replay later
answers from the file while checking that the controller issues the same commands.

A session covers one controller life: wrap before the controller's first `power_on` (which
connects the devices), run one job, `record_result`, then `close()` the bundle.
"""

from __future__ import annotations

import asyncio
import platform
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

from powderbot.drivers.clock import FastForwardLoop
from powderbot.drivers.devices import Devices
from powderbot.drivers.protocols import Clock, Frame
from powderbot.drivers.replay import codec
from powderbot.drivers.replay.frames import FrameFormat, FrameWriter, Region
from powderbot.drivers.replay.kinds import kind_of
from powderbot.drivers.replay.session import RESULT, CallRecord, SessionWriter
from powderbot.drivers.replay.surface import ArmCalls, CameraCalls, GripperCalls, MicrophoneCalls, ScaleCalls

LIBRARIES = ("numpy", "opencv-python-headless", "onnxruntime", "pydantic", "transitions", "pyrealsense2")


class _Sequencer:
    """One call counter and clock per session, shared by the four wrappers (calls are globally ordered)."""

    def __init__(self, writer: SessionWriter, frames: FrameWriter, clock: Clock) -> None:
        self.writer = writer
        self.frames = frames
        self.clock = clock
        self.seq = 0
        self.t0: float | None = None  # set at the first call: times count from there

    def next(self) -> int:
        self.seq += 1
        return self.seq

    def now(self) -> float:
        if self.t0 is None:
            self.t0 = self.clock.now()
        return self.clock.now() - self.t0

    def store_frame(self, frame: Frame) -> int:
        return self.frames.add(frame)


class _Recording:
    """Forwards each call to the wrapped driver, then appends the call record."""

    def __init__(self, role: str, inner: Any, sequencer: _Sequencer) -> None:
        self.name = inner.name
        self.inner = inner
        self._role = role
        self._seq = sequencer

    async def _call(self, method: str, args: dict[str, Any]) -> Any:
        seq = self._seq.next()
        encoded = codec.encode(args)
        t_start = self._seq.now()
        try:
            reply = await getattr(self.inner, method)(*args.values())
        except BaseException as exc:
            self._append(seq, method, encoded, None, codec.encode_error(exc), t_start)
            raise
        self._append(seq, method, encoded, codec.encode(reply, self._seq.store_frame), None, t_start)
        return reply

    def _append(
        self, seq: int, method: str, args: Any, reply: Any, error: dict[str, Any] | None, t_start: float
    ) -> None:
        record = CallRecord(seq, self._role, method, args, reply, error, t_start, self._seq.now())
        self._seq.writer.append(record)


class RecordingArm(ArmCalls, _Recording):
    pass


class RecordingGripper(GripperCalls, _Recording):
    pass


class RecordingScale(ScaleCalls, _Recording):
    def __init__(self, role: str, inner: Any, sequencer: _Sequencer) -> None:
        super().__init__(role, inner, sequencer)
        self.readability_mg = inner.readability_mg


class RecordingCamera(CameraCalls, _Recording):
    pass


class RecordingMicrophone(MicrophoneCalls, _Recording):
    def __init__(self, role: str, inner: Any, sequencer: _Sequencer) -> None:
        super().__init__(role, inner, sequencer)
        self.sample_rate_hz = inner.sample_rate_hz


@dataclass
class RecordingDevices(Devices):
    """A `Devices` bundle whose calls are recorded; `close()` also finishes the session folder."""

    session: SessionWriter | None = field(default=None, kw_only=True)
    frame_writer: FrameWriter | None = field(default=None, kw_only=True)

    async def close(self) -> None:
        await super().close()
        self.finish()

    def finish(self) -> None:
        """Write the frame store and mark the manifest complete (idempotent)."""
        if self.session is not None and self.frame_writer is not None and "frames" not in self.session.manifest:
            self.session.finish(self.frame_writer.write(self.session.folder))

    def record_result(self, result: Any) -> None:
        """Store the controller's `JobResult` (or its `to_dict()`) as result.json, for replays to compare."""
        assert self.session is not None
        data = result.to_dict() if hasattr(result, "to_dict") else dict(result)
        self.session.write_json(RESULT, codec.encode(data))


def wrap_for_recording(
    devices: Devices,
    session_dir: Path | str,
    manifest: Mapping[str, Any],
    *,
    frames: FrameFormat = "rois",
    regions: Sequence[Region] | None = None,
) -> RecordingDevices:
    """Wrap `devices` so every call is recorded into `session_dir` (created; must not hold a session).

    `manifest` must hold `lab` (the lab config as JSON) and `request` (the job request) and may
    hold anything else (material, seed, mode, target, policy); versions, devices and the clock are
    added here. `frames` picks the frame store; `rois` keeps only `regions`, by default the spoon
    and container ROIs of `manifest["lab"]["camera"]`.
    """
    for key in ("lab", "request"):
        if not isinstance(manifest.get(key), Mapping):
            raise ValueError(f"the session manifest needs a {key!r} object (see docs/replay.md)")
    if frames == "rois" and regions is None:
        regions = _lab_rois(manifest["lab"])
    frame_writer = FrameWriter(frames, regions)
    writer = SessionWriter(Path(session_dir), {**environment(devices), **codec.encode(dict(manifest))})
    sequencer = _Sequencer(writer, frame_writer, devices.clock)
    return RecordingDevices(
        RecordingArm("arm", devices.arm, sequencer),
        RecordingGripper("gripper", devices.gripper, sequencer),
        RecordingScale("scale", devices.scale, sequencer),
        RecordingCamera("camera", devices.camera, sequencer),
        devices.clock,
        devices.sim,
        session=writer,
        frame_writer=frame_writer,
        microphone=None if (mic := devices.microphone) is None else RecordingMicrophone("microphone", mic, sequencer),
    )


def environment(devices: Devices) -> dict[str, Any]:
    """What a session says about where it was recorded: versions, devices, clock."""
    return {
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "powderbot": _version("powderbot"),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "libraries": {name: _version(name) for name in LIBRARIES},
        "devices": {
            role: {"name": device.name, "kind": kind_of(device)}
            | ({"readability_mg": devices.scale.readability_mg} if role == "scale" else {})
            for role, device in zip(("arm", "gripper", "scale", "camera"), devices.all(), strict=True)
        }
        | _microphone_entry(devices),
        "clock": {
            "type": type(devices.clock).__name__,
            "speedup": getattr(devices.clock, "speedup", 1.0),
            "simulated_time": _on_simulated_time(),
        },
    }


def _microphone_entry(devices: Devices) -> dict[str, Any]:
    mic = devices.microphone
    if mic is None:
        return {}
    return {"microphone": {"name": mic.name, "kind": kind_of(mic), "sample_rate_hz": mic.sample_rate_hz}}


def _on_simulated_time() -> bool:
    """Recorded on a FastForwardLoop: call times are exact robot times, and replay must match them."""
    try:
        return isinstance(asyncio.get_running_loop(), FastForwardLoop)
    except RuntimeError:
        return False


def _version(distribution: str) -> str | None:
    try:
        return metadata.version(distribution)
    except metadata.PackageNotFoundError:
        return None


def _lab_rois(lab: Mapping[str, Any]) -> list[Region]:
    try:
        camera = lab["camera"]
        rois = [camera[name] for name in ("spoon_roi", "container_roi")]
        return [(int(r["x"]), int(r["y"]), int(r["w"]), int(r["h"])) for r in rois]
    except (KeyError, TypeError):
        raise ValueError("frames='rois' needs regions, or the lab's camera.spoon_roi/container_roi") from None
