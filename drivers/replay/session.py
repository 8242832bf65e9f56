"""The session folder: what a recording writes and a replay reads (format described in docs/replay.md).

```
SESSION/
  manifest.json   who, what, where: versions, lab config, job request, policy hash, frame store
  calls.jsonl     one object per driver call, in call order (`seq`)
  frames.npz      or frames.db3: the pixels of the frames the controller consumed
  result.json     the job result the controller reported (optional)
  policy.onnx     a copy of the dispensing policy used (optional)
```
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from powderbot.drivers.errors import PowderbotError
from powderbot.drivers.replay.frames import FrameReader, FrameStoreError
from powderbot.drivers.replay.kinds import UNREGISTERED, UnknownKind, known_kind

FORMAT = "powderbot-session"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CALLS = "calls.jsonl"
RESULT = "result.json"
POLICY = "policy.onnx"
LOAD_BANDS = "load_bands.json"  # the policy's load-band table, kept beside it (aim by load)
DEVICES = ("arm", "gripper", "scale", "camera", "microphone")  # the microphone only where the lab has one
_CALL_KEYS = ("seq", "device", "method", "args", "t_start", "t_end")


class SessionError(PowderbotError, ValueError):
    """A session folder that cannot be recorded into or replayed: missing, corrupt or incompatible
    files (a `PowderbotError`, so the CLI reports it as a usage error, exit 2)."""


@dataclass(frozen=True)
class CallRecord:
    """One driver call: arguments by name (defaults filled in), and the reply or the error raised."""

    seq: int
    device: str
    method: str
    args: dict[str, Any]
    reply: Any
    error: dict[str, Any] | None
    t_start: float
    t_end: float

    @property
    def label(self) -> str:
        return f"{self.device}.{self.method}"

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "seq": self.seq,
            "device": self.device,
            "method": self.method,
            "args": self.args,
        }
        if self.error is not None:
            out["error"] = self.error
        else:
            out["reply"] = self.reply
        out["t_start"] = self.t_start
        out["t_end"] = self.t_end
        return out


@dataclass
class Session:
    """A loaded, checked session folder."""

    path: Path
    manifest: dict[str, Any]
    calls: list[CallRecord]
    result: dict[str, Any] | None
    frames: FrameReader

    @classmethod
    def load(cls, path: Path | str) -> Session:
        """Read and check every file; errors name the file and, for calls, the line."""
        folder = Path(path)
        if not folder.is_dir():
            raise SessionError(f"{folder}: no such session folder")
        manifest = _read_manifest(folder / MANIFEST)
        calls = _read_calls(folder / CALLS)
        result = _read_json(folder / RESULT) if (folder / RESULT).exists() else None
        try:
            frames = FrameReader(folder, manifest.get("frames") or {"count": 0})
        except FrameStoreError as exc:
            raise SessionError(str(exc)) from None
        _check_frame_refs(folder, calls, frames.count)
        return cls(folder, manifest, calls, result, frames)

    @property
    def device_names(self) -> dict[str, str]:
        devices = self.manifest.get("devices", {})
        return {role: str(devices.get(role, {}).get("name", f"replay {role}")) for role in DEVICES}


class SessionWriter:
    """Appends call records as they finish (flushed, so a crash keeps what happened) and writes
    the manifest at the start (incomplete) and again at the end (complete, with the frame store)."""

    def __init__(self, folder: Path, manifest: dict[str, Any]) -> None:
        self.folder = folder
        if folder.exists() and not folder.is_dir():
            raise SessionError(f"{folder}: is a file; record into a folder (new, or empty)")
        if (folder / CALLS).exists():
            raise SessionError(f"{folder}: already holds a session; record into an empty folder")
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SessionError(f"{folder}: cannot create the session folder ({exc.strerror})") from None
        self.manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, **manifest, "complete": False}
        self._write_manifest()
        self._calls: IO[str] | None = (folder / CALLS).open("w", encoding="utf-8")
        self.count = 0

    def append(self, record: CallRecord) -> None:
        if self._calls is None:
            raise SessionError(f"{self.folder}: the session is already finished")
        self._calls.write(dumps(record.to_json()) + "\n")
        self._calls.flush()
        self.count += 1

    def finish(self, frames_entry: dict[str, Any]) -> None:
        """Close calls.jsonl and mark the manifest complete."""
        if self._calls is None:
            return
        self._calls.close()
        self._calls = None
        self.manifest.update(frames=frames_entry, calls=self.count, complete=True)
        self._write_manifest()

    def write_json(self, name: str, data: Any) -> None:
        (self.folder / name).write_text(dumps(data, indent=1) + "\n", encoding="utf-8")

    def _write_manifest(self) -> None:
        self.write_json(MANIFEST, self.manifest)


def dumps(data: Any, indent: int | None = None) -> str:
    """Strict JSON (NaN and infinities refused: the codec tags them) with non-ASCII kept readable."""
    return json.dumps(data, ensure_ascii=False, allow_nan=False, indent=indent)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SessionError(f"{path}: missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise SessionError(f"{path}: not valid JSON ({exc})") from None


def _read_manifest(path: Path) -> dict[str, Any]:
    manifest = _read_json(path)
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise SessionError(f'{path}: not a powderbot session manifest (no "format": "{FORMAT}")')
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise SessionError(f"{path}: session format version {version}; this powderbot reads {FORMAT_VERSION}")
    if not manifest.get("complete"):
        raise SessionError(f"{path}: the recording was not finished (devices never closed, or it crashed)")
    for key in ("lab", "request"):
        if not isinstance(manifest.get(key), dict):
            raise SessionError(f"{path}: missing the {key!r} object")
    _check_device_kinds(path, manifest.get("devices", {}))
    return manifest


def _check_device_kinds(path: Path, devices: Any) -> None:
    """Each device's kind must be a registered one (`kinds.DEVICE_KINDS`); none is imported."""
    if not isinstance(devices, dict):
        raise SessionError(f"{path}: 'devices' must be an object of roles")
    for role, entry in devices.items():
        if not isinstance(entry, dict):
            raise SessionError(f"{path}: devices.{role} must be an object")
        name = entry.get("kind", entry.get("driver", UNREGISTERED))  # "driver": a class path, before kinds
        try:
            known_kind(str(role), str(name))
        except UnknownKind as exc:
            raise SessionError(f"{path}: {exc}") from None


def _read_calls(path: Path) -> list[CallRecord]:
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except FileNotFoundError:
        raise SessionError(f"{path}: missing") from None
    calls = [_parse_call(path, n, line) for n, line in enumerate(lines, 1) if line.strip()]
    calls.sort(key=lambda c: c.seq)
    for expected, call in enumerate(calls, 1):
        if call.seq != expected:
            raise SessionError(f"{path}: call seq {expected} is missing (next is {call.seq})")
    return calls


def _parse_call(path: Path, line_no: int, line: str) -> CallRecord:
    where = f"{path}:{line_no}"
    try:
        data = json.loads(line)
    except json.JSONDecodeError as exc:
        raise SessionError(f"{where}: not valid JSON ({exc.msg})") from None
    if not isinstance(data, dict):
        raise SessionError(f"{where}: expected a JSON object")
    missing = [k for k in _CALL_KEYS if k not in data]
    if missing or ("reply" not in data and "error" not in data):
        raise SessionError(f"{where}: call record lacks {', '.join(missing) or 'reply/error'}")
    if data["device"] not in DEVICES:
        raise SessionError(f"{where}: unknown device {data['device']!r} (one of {', '.join(DEVICES)})")
    try:
        times = float(data["t_start"]), float(data["t_end"])
        seq = int(data["seq"])
    except (TypeError, ValueError):
        raise SessionError(f"{where}: seq, t_start and t_end must be numbers") from None
    if not all(math.isfinite(t) for t in times) or times[1] < times[0]:
        raise SessionError(f"{where}: bad times t_start={times[0]}, t_end={times[1]}")
    error = data.get("error")
    if error is not None and not (isinstance(error, dict) and "type" in error):
        raise SessionError(f"{where}: error must be an object with a 'type'")
    return CallRecord(seq, data["device"], str(data["method"]), dict(data["args"]), data.get("reply"), error, *times)


def _check_frame_refs(folder: Path, calls: list[CallRecord], count: int) -> None:
    for call in calls:
        reply = call.reply
        if isinstance(reply, dict) and reply.get("type") == "Frame":
            k = reply.get("frame")
            if not isinstance(k, int) or not 0 <= k < count:
                raise SessionError(
                    f"{folder / CALLS}: call {call.seq} ({call.label}) refers to frame {k}, "
                    f"but the frame store holds {count}"
                )
