"""JSON codec of the driver protocols' values and errors, for session files.

Dataclasses become tagged objects (`{"type": "ToolPose", "x_m": …}`) so a reply decodes back to the
same type without knowing which method produced it. A `Frame` is stored as a reference into the
session's frame store (`{"type": "Frame", "frame": k, …}`), never as pixels. Floats are written with
`repr` precision, so a value read back is bit-identical; non-finite floats become
`{"type": "float", "value": "nan"}` to keep the files strict JSON.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Callable
from dataclasses import fields, is_dataclass
from enum import Enum
from typing import Any

import numpy as np

from powderbot.drivers import errors as driver_errors
from powderbot.drivers.protocols import (
    ArmState,
    AudioBlock,
    DynamicsFactor,
    Frame,
    GripperObject,
    GripperStatus,
    ScaleReading,
    ToolPose,
    Waypoint,
)
from powderbot.drivers.replay.kinds import error_class

JSON = Any  # a value json.dumps accepts

DATACLASSES: dict[str, type] = {
    cls.__name__: cls for cls in (ToolPose, Waypoint, DynamicsFactor, ArmState, GripperStatus, ScaleReading)
}
ENUMS: dict[str, type[Enum]] = {"GripperObject": GripperObject}

FrameSink = Callable[[Frame], int]  # stores a frame's pixels, returns its index in the frame store
FrameSource = Callable[[int, Frame], Frame]  # rebuilds a frame's pixels from its index and metadata


class CodecError(ValueError):
    """A session value that cannot be decoded: unknown tag, missing field, bad frame reference."""


def encode(value: Any, frames: FrameSink | None = None) -> JSON:
    """A JSON-ready form of a protocol value; frames go to `frames` and only their index is kept."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        number = float(value)
        return number if math.isfinite(number) else {"type": "float", "value": repr(number)}
    if isinstance(value, Enum):
        return {"type": type(value).__name__, "name": value.name}
    if isinstance(value, Frame):
        if frames is None:
            raise CodecError("a Frame needs a frame store to be encoded")
        return {
            "type": "Frame",
            "frame": frames(value),
            "index": int(value.index),
            "timestamp_s": float(value.timestamp_s),
            "depth": value.depth is not None,
        }
    if isinstance(value, AudioBlock):  # the samples bit for bit (float32 little-endian, base64)
        return {
            "type": "AudioBlock",
            "start_s": float(value.start_s),
            "sample_rate_hz": int(value.sample_rate_hz),
            "samples": base64.b64encode(np.asarray(value.samples, "<f4").tobytes()).decode("ascii"),
        }
    if is_dataclass(value) and not isinstance(value, type) and type(value).__name__ in DATACLASSES:
        out: dict[str, JSON] = {"type": type(value).__name__}
        for f in fields(value):
            out[f.name] = encode(getattr(value, f.name), frames)
        return out
    if isinstance(value, (list, tuple)):
        return [encode(v, frames) for v in value]
    if isinstance(value, np.ndarray) and value.ndim == 1 and value.size <= 64:
        return [encode(v, frames) for v in value.tolist()]
    if isinstance(value, dict):
        return {str(k): encode(v, frames) for k, v in value.items()}
    raise CodecError(f"cannot encode a {type(value).__name__} for a session file: {value!r:.80}")


def decode(data: JSON, frames: FrameSource | None = None) -> Any:
    """The protocol value `encode` wrote; frame references are resolved through `frames`."""
    if isinstance(data, list):
        return [decode(v, frames) for v in data]
    if not isinstance(data, dict):
        return data
    tag = data.get("type")
    if tag is None:
        return {k: decode(v, frames) for k, v in data.items()}
    if tag == "float":
        return float(data["value"])
    if tag in ENUMS:
        try:
            return ENUMS[tag][data["name"]]
        except KeyError:
            raise CodecError(f"{tag} has no member {data.get('name')!r}") from None
    if tag == "Frame":
        return _decode_frame(data, frames)
    if tag == "AudioBlock":
        try:
            samples = np.frombuffer(base64.b64decode(data["samples"], validate=True), "<f4").astype(np.float32)
            return AudioBlock(float(data["start_s"]), int(data["sample_rate_hz"]), samples)
        except (KeyError, TypeError, ValueError) as exc:
            raise CodecError(f"bad AudioBlock: {exc}") from None
    cls = DATACLASSES.get(tag)
    if cls is None:
        raise CodecError(f"unknown value type {tag!r} (known: {', '.join(sorted(DATACLASSES))}, Frame)")
    kwargs = {}
    for f in fields(cls):
        if f.name in data:
            value = decode(data[f.name], frames)
            kwargs[f.name] = tuple(value) if isinstance(value, list) else value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise CodecError(f"bad {tag}: {exc}") from None


def _decode_frame(data: dict[str, JSON], frames: FrameSource | None) -> Frame:
    if frames is None:
        raise CodecError("a Frame reference needs the session's frame store")
    try:
        meta = Frame(int(data["index"]), float(data["timestamp_s"]), np.empty((0, 0, 3), np.uint8))
        return frames(int(data["frame"]), meta)
    except KeyError as exc:
        raise CodecError(f"Frame reference without {exc.args[0]!r}") from None


# --- errors -------------------------------------------------------------------------------------


def encode_error(exc: BaseException) -> dict[str, JSON]:
    """Type, module and message of an exception a driver raised (plus device/detail if it has them)."""
    out: dict[str, JSON] = {"type": type(exc).__name__, "module": type(exc).__module__, "message": str(exc)}
    if isinstance(exc, driver_errors.DeviceError):
        out["device"] = exc.device
        out["detail"] = exc.detail
    return out


def decode_error(data: dict[str, JSON]) -> BaseException:
    """An exception of the recorded type whose `str()` is the recorded message.

    Only the classes `kinds.error_class` knows are rebuilt (builtins, asyncio's, the drivers'
    errors); anything else comes back as a `DeviceError` with the original type name in its
    message, so a session never imports code.
    """
    cls = error_class(str(data.get("module", "")), str(data.get("type", "")))
    message = str(data.get("message", ""))
    if cls is None:
        device = str(data.get("device", "replay"))
        return driver_errors.DeviceError(device, f"{data.get('type')}: {data.get('detail', message)}")
    exc = cls.__new__(cls)
    BaseException.__init__(exc, message)
    if isinstance(exc, driver_errors.DeviceError):
        exc.device = str(data.get("device", ""))
        exc.detail = str(data.get("detail", message))
    return exc
