"""Start recording a weighing job as a session: the manifest the controller side knows, then the wrap.

`drivers.replay.recorder.wrap_for_recording` records any bundle; this module adds what only the
controller knows (lab config, material, job request, which policy and its hash), for
`powderbot weigh --record`, the daemon's `record` option and `tests/sessions/make_golden.py`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import shutil
from pathlib import Path
from typing import Any

from powderbot.controller.lab.config import LabConfig
from powderbot.controller.policies import bands_file, policy_file
from powderbot.controller.results import JobRequest
from powderbot.drivers.devices import Devices
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.replay.frames import FrameFormat
from powderbot.drivers.replay.recorder import RecordingDevices, wrap_for_recording
from powderbot.drivers.replay.session import LOAD_BANDS, POLICY

SECRET_KEYS = frozenset({"token", "password", "secret", "api_key"})


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def policy_identity(spec: str, lab_dir: Path | None = None) -> dict[str, Any]:
    """`{"spec", "sha256"}` of a policy: the hash tells a replay whether the same model decides."""
    path = policy_file(spec, lab_dir)
    return {"spec": spec, "sha256": sha256_of(path) if path is not None and path.is_file() else None}


def build_manifest(
    lab: LabConfig,
    material: Material,
    request: JobRequest,
    policy_spec: str,
    lab_dir: Path | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """The manifest fields a replay needs (lab, request, policy) and a reader wants (material, …)."""
    removed: list[str] = []
    lab_json = redacted(lab.model_dump(mode="json"), removed)
    return {
        "lab": lab_json,
        "redacted": [f"lab.{p}" for p in removed],
        "lab_source": lab.source,
        "request": dataclasses.asdict(request),
        "material": dataclasses.asdict(material),
        "seed": request.seed,
        "mode": request.mode,
        "target_mg": request.target_mg,
        "policy": policy_identity(policy_spec, lab_dir),
        **extra,
    }


def redacted(data: Any, found: list[str] | None = None, path: str = "") -> Any:
    """`data` with secrets (the daemon's bearer token, any password) set to None: sessions get
    shared. The dotted paths of what was removed are appended to `found`."""
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for k, v in data.items():
            where = f"{path}.{k}" if path else k
            if v is not None and k.lower() in SECRET_KEYS:
                out[k] = None
                if found is not None:
                    found.append(where)
            else:
                out[k] = redacted(v, found, where)
        return out
    if isinstance(data, list):
        return [redacted(v, found, f"{path}[{i}]") for i, v in enumerate(data)]
    return data


def start_recording(
    devices: Devices,
    session_dir: Path | str,
    lab: LabConfig,
    material: Material,
    request: JobRequest,
    policy_spec: str,
    lab_dir: Path | None = None,
    *,
    frames: FrameFormat = "rois",
    embed_policy: bool = False,
    **extra: Any,
) -> RecordingDevices:
    """Wrap `devices` to record this job into `session_dir`.

    `embed_policy` copies the ONNX model into the session, so the session replays the same
    decisions even after the shipped model is retrained.
    """
    manifest = build_manifest(lab, material, request, policy_spec, lab_dir, **extra)
    recording = wrap_for_recording(devices, session_dir, manifest, frames=frames)
    path = policy_file(policy_spec, lab_dir)
    if embed_policy and path is not None:
        shutil.copyfile(path, Path(session_dir) / POLICY)
        assert recording.session is not None
        recording.session.manifest["policy"]["embedded"] = POLICY
        if lab.scoop.aim == "load":  # the policy's load bands decide the scoop loop: keep them with it
            shutil.copyfile(bands_file(lab.scoop.load_bands, lab_dir), Path(session_dir) / LOAD_BANDS)
            recording.session.manifest["policy"]["load_bands"] = LOAD_BANDS
    return recording
