"""Record and replay: golden sessions drive the controller on simulated time, and any change of a
decision, or a damaged session, fails with a message that says where."""

from __future__ import annotations

import asyncio
import importlib
import json
import shutil
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from powderbot.controller.cli.main import main
from powderbot.controller.controller import WeighingController
from powderbot.controller.lab.config import LabConfig, load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.policies import ScriptedPolicy
from powderbot.controller.results import JobRequest
from powderbot.controller.sessions.record import build_manifest, start_recording
from powderbot.controller.sessions.replay import (
    ReplayReport,
    ResultMismatch,
    replay,
    replay_session,
    session_lab,
)
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.errors import DeviceError, DeviceTimeout
from powderbot.drivers.lab.materials import library_with
from powderbot.drivers.protocols import ArmState, Frame, GripperObject, GripperStatus, ToolPose, Waypoint
from powderbot.drivers.replay import codec
from powderbot.drivers.replay.compare import first_difference
from powderbot.drivers.replay.frames import FrameFormat, FrameReader, FrameWriter
from powderbot.drivers.replay.kinds import DEVICE_KINDS, UNREGISTERED, known_kind
from powderbot.drivers.replay.recorder import wrap_for_recording
from powderbot.drivers.replay.replay import ReplayDivergence
from powderbot.drivers.replay.session import Session, SessionError
from powderbot.drivers.safety import PathViolation
from tests import REPO, SESSIONS

pytestmark = pytest.mark.simtime

START = ["execute_loadContainer", "execute_graspTool"]
END_OK = ["execute_unload", "complete", "idle"]  # settle → unload: a single dose has no next vial


def scoops(n: int) -> list[str]:
    return ["execute_scoopLoop_scoop", "execute_scoopLoop_measure"] * n


def dispense(steps: int) -> list[str]:
    return ["execute_transfer", "execute_dispense_prepare"] + [
        "execute_dispense_step",
        "execute_dispense_settle",
    ] * steps


def decisions(report: ReplayReport) -> list[tuple[float, float, str]]:
    return [(a.pitch_deg, a.depth_mm, a.verdict) for a in report.result.scoop_attempts]


def copy_session(name: str, tmp_path: Path) -> Path:
    target = tmp_path / name
    shutil.copytree(SESSIONS / name, target)
    return target


def with_scoop(lab: LabConfig, **changes: float) -> LabConfig:
    return lab.model_copy(update={"scoop": lab.scoop.model_copy(update=changes)})


# --- the golden sessions ------------------------------------------------------------------------


async def test_sugar_at_40_carries_a_load_in_its_band_and_is_dispensed_at_the_bands_profile() -> None:
    report = await replay_session(SESSIONS / "sugar_ok")
    assert decisions(report) == [(40.0, 15.0, "accepted")]  # ~70 mg: inside sugar's band for 20 mg
    assert report.result.state_trace == START + scoops(1) + dispense(3) + END_OK
    assert report.result.outcome.value == "ok"
    assert report.result.dispense_velocity == "fast"  # the band's profile, not Section 3.4's pitch rule
    assert report.result.final_mg == pytest.approx(19.9)


async def test_cohesive_flour_over_its_band_at_40_is_corrected_to_50_and_accepted() -> None:
    report = await replay_session(SESSIONS / "flour_over_then_ok")
    assert decisions(report) == [(40.0, 15.0, "over"), (45.0, 15.0, "over"), (50.0, 15.0, "accepted")]
    assert report.result.state_trace == START + scoops(3) + dispense(2) + END_OK
    assert report.result.outcome.value == "ok"
    assert report.result.dispense_velocity == "fast"


async def test_depleted_container_walks_to_the_most_aggressive_scoop_then_holds() -> None:
    report = await replay_session(SESSIONS / "depleted")
    under = [
        (40.0, 15.0),
        (35.0, 15.0),
        (30.0, 15.0),
        (25.0, 15.0),
        (20.0, 15.0),
        (20.0, 16.0),
        (20.0, 17.0),
        (20.0, 18.0),
    ]
    assert decisions(report) == [(p, d, "under") for p, d in under]
    assert report.result.state_trace == START + scoops(8) + ["retreat", "depleted", "held"]
    assert report.result.outcome.value == "depleted"
    assert report.result.final_mg is None


async def test_scale_fault_mid_dispense_retreats_and_holds_with_the_timeout_as_reason() -> None:
    report = await replay_session(SESSIONS / "scale_fault")
    over = [(p, 15.0, "over") for p in (40.0, 45.0)]
    assert decisions(report) == [*over, (50.0, 15.0, "accepted")]
    assert report.result.state_trace == START + scoops(3) + dispense(2) + ["retreat", "held"]
    assert report.result.outcome.value == "fault"
    assert report.result.reason == "DeviceTimeout: sim scale: no reply to print within 2.0 s"
    assert len(report.result.dispense_steps) == 1


async def test_replay_reproduces_recorded_robot_time() -> None:
    session = Session.load(SESSIONS / "flour_over_then_ok")
    report = await replay_session(session)
    assert session.result is not None
    assert report.result.total_s == pytest.approx(session.result["total_s"], abs=1e-6)
    assert report.calls_replayed == len(session.calls)


# --- divergences --------------------------------------------------------------------------------


async def test_changed_pitch_step_fails_at_the_first_scoop_after_the_correction() -> None:
    session = Session.load(SESSIONS / "flour_over_then_ok")
    with pytest.raises(ReplayDivergence) as caught:
        await replay_session(session, lab=with_scoop(session_lab(session), pitch_step_deg=10.0))
    err = caught.value
    assert (err.device, err.method) == ("arm", "move_path")
    assert session.calls[err.seq - 1].label == "arm.move_path"
    assert err.difference is not None and err.difference.path.endswith("pose.pitch_deg")
    assert (err.difference.expected, err.difference.actual) == (45.0, 50.0)
    assert f"replay diverged at step {err.seq} (arm.move_path)" in str(err)
    assert "expected 45.0, came 50.0" in str(err)


async def test_another_policy_fails_at_the_first_dispense_motion() -> None:
    with pytest.raises(ReplayDivergence) as caught:
        await replay_session(SESSIONS / "sugar_ok", policy=ScriptedPolicy())
    assert caught.value.device == "arm"
    assert caught.value.method in ("move_path", "shake")


async def test_session_that_ends_early_names_the_call_it_lacks(tmp_path: Path) -> None:
    folder = copy_session("sugar_ok", tmp_path)
    lines = (folder / "calls.jsonl").read_text().splitlines()
    (folder / "calls.jsonl").write_text("\n".join(lines[:40]) + "\n")
    with pytest.raises(ReplayDivergence, match="step 41 .*the session has no more calls"):
        await replay_session(folder, check_result=False)


async def test_calls_left_over_when_the_controller_finishes_are_a_divergence(tmp_path: Path) -> None:
    folder = copy_session("sugar_ok", tmp_path)
    calls = [json.loads(line) for line in (folder / "calls.jsonl").read_text().splitlines()]
    extra = {**calls[-1], "seq": len(calls) + 1, "device": "arm", "method": "stop", "reply": None}
    with (folder / "calls.jsonl").open("a") as f:
        f.write(json.dumps(extra) + "\n")
    with pytest.raises(ReplayDivergence, match="the session has 1 more call"):
        await replay_session(folder)


async def test_controller_closing_before_a_recorded_command_is_a_divergence(tmp_path: Path) -> None:
    folder = copy_session("sugar_ok", tmp_path)
    calls = [json.loads(line) for line in (folder / "calls.jsonl").read_text().splitlines()]
    first_close = next(i for i, c in enumerate(calls) if c["method"] == "close")
    at = calls[first_close]["seq"]
    for call in calls:  # make room in the seq order (the file is in completion order, not seq order)
        if call["seq"] >= at:
            call["seq"] += 1
    calls.insert(first_close, {**calls[first_close], "seq": at, "device": "arm", "method": "stop", "reply": None})
    (folder / "calls.jsonl").write_text("".join(json.dumps(c) + "\n" for c in calls))
    with pytest.raises(ReplayDivergence, match=r"expected arm\.stop, the controller called microphone\.close"):
        await replay_session(folder)


async def test_a_different_recorded_result_is_a_result_mismatch(tmp_path: Path) -> None:
    folder = copy_session("sugar_ok", tmp_path)
    result = json.loads((folder / "result.json").read_text())
    result["outcome"] = "out_of_tolerance"
    (folder / "result.json").write_text(json.dumps(result))
    with pytest.raises(ResultMismatch, match="outcome: expected 'out_of_tolerance', came 'ok'"):
        await replay_session(folder)


async def test_divergence_leaves_no_task_running() -> None:
    before = asyncio.all_tasks()
    with pytest.raises(ReplayDivergence):
        await replay_session(SESSIONS / "sugar_ok", policy=ScriptedPolicy())
    assert {t for t in asyncio.all_tasks() if not t.done()} <= before


# --- damaged sessions ---------------------------------------------------------------------------


def test_missing_folder_and_manifest_are_named(tmp_path: Path) -> None:
    with pytest.raises(SessionError, match="no such session folder"):
        Session.load(tmp_path / "nowhere")
    folder = copy_session("scale_fault", tmp_path)
    (folder / "manifest.json").unlink()
    with pytest.raises(SessionError, match=r"manifest\.json: missing"):
        Session.load(folder)


def test_corrupt_call_line_is_named_by_line_number(tmp_path: Path) -> None:
    folder = copy_session("scale_fault", tmp_path)
    lines = (folder / "calls.jsonl").read_text().splitlines()
    lines[6] = lines[6][:-20]
    (folder / "calls.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(SessionError, match=r"calls\.jsonl:7: not valid JSON"):
        Session.load(folder)


def test_missing_seq_and_unknown_device_are_refused(tmp_path: Path) -> None:
    folder = copy_session("scale_fault", tmp_path)
    lines = (folder / "calls.jsonl").read_text().splitlines()
    (folder / "calls.jsonl").write_text("\n".join(lines[:3] + lines[4:]) + "\n")
    with pytest.raises(SessionError, match="call seq 4 is missing"):
        Session.load(folder)
    record = json.loads(lines[0]) | {"device": "laser"}
    (folder / "calls.jsonl").write_text(json.dumps(record) + "\n")
    with pytest.raises(SessionError, match="unknown device 'laser'"):
        Session.load(folder)


def test_missing_frames_and_bad_frame_reference_are_refused(tmp_path: Path) -> None:
    folder = copy_session("scale_fault", tmp_path)
    (folder / "frames.npz").unlink()
    with pytest.raises(SessionError, match=r"frames\.npz: missing"):
        Session.load(folder)
    folder = copy_session("sugar_ok", tmp_path / "b")
    calls = (folder / "calls.jsonl").read_text().replace('"frame": 0,', '"frame": 999,')
    (folder / "calls.jsonl").write_text(calls)
    with pytest.raises(SessionError, match="refers to frame 999"):
        Session.load(folder)


def test_unfinished_or_foreign_manifest_is_refused(tmp_path: Path) -> None:
    folder = copy_session("scale_fault", tmp_path)
    manifest = json.loads((folder / "manifest.json").read_text())
    (folder / "manifest.json").write_text(json.dumps(manifest | {"complete": False}))
    with pytest.raises(SessionError, match="not finished"):
        Session.load(folder)
    (folder / "manifest.json").write_text(json.dumps(manifest | {"format_version": 99}))
    with pytest.raises(SessionError, match="format version 99"):
        Session.load(folder)
    (folder / "manifest.json").write_text("[1, 2")
    with pytest.raises(SessionError, match="not valid JSON"):
        Session.load(folder)


def test_device_kinds_come_from_the_registry(tmp_path: Path) -> None:
    folder = copy_session("sugar_ok", tmp_path)
    manifest = json.loads((folder / "manifest.json").read_text())
    legacy = json.loads(json.dumps(manifest))  # before the registry a manifest named the driver class
    legacy["devices"]["arm"] = {"name": "sim arm", "driver": "powderbot.drivers.sim.arm.SimArm"}
    (folder / "manifest.json").write_text(json.dumps(legacy))
    assert Session.load(folder).device_names["arm"] == "sim arm"
    for role, entry in [("arm", {"kind": "laser-arm"}), ("camera", {"driver": "os.system"})]:
        bad = json.loads(json.dumps(manifest))
        bad["devices"][role] = {"name": "x", **entry}
        (folder / "manifest.json").write_text(json.dumps(bad))
        with pytest.raises(SessionError, match=f"unknown {role} kind .*known: .*sim-arm"):
            Session.load(folder)
    assert known_kind("scale", UNREGISTERED) == UNREGISTERED  # a driver of the user's own still replays


def test_every_registered_kind_names_a_driver_class() -> None:
    for kind, path in DEVICE_KINDS.items():
        module, _, name = path.rpartition(".")
        cls = getattr(importlib.import_module(module), name)
        assert isinstance(cls, type) and known_kind("arm", path) == kind


def test_tampered_embedded_policy_is_refused(tmp_path: Path) -> None:
    folder = copy_session("scale_fault", tmp_path)
    with (folder / "policy.onnx").open("ab") as f:
        f.write(b"\0")
    with pytest.raises(SessionError, match="does not match the policy hash"):
        replay(folder)


def test_replay_refuses_a_real_time_loop() -> None:
    with pytest.raises(RuntimeError, match="simulated time"):
        asyncio.run(replay_session(SESSIONS / "scale_fault"))


# --- recording ----------------------------------------------------------------------------------


async def record_job(folder: Path, frames: FrameFormat, material: str = "NaCl", seed: int = 2) -> None:
    lab = load_lab()
    mat = library_with(None).get(material)
    request = JobRequest(mat.name, 20.0, seed=seed, id="test-job")
    devices = build_devices(lab, mat, LoopClock(), seed=seed)
    recording = start_recording(devices, folder, lab, mat, request, "scripted:proportional", frames=frames)
    controller = WeighingController(lab, recording, ScriptedPolicy())
    try:
        result = await controller.run_job(request)
    finally:
        await recording.close()
    recording.record_result(result)


@pytest.mark.parametrize("frames", ["rois", "full", "db3"])
async def test_recorded_job_replays_identically_with_each_frame_store(tmp_path: Path, frames: FrameFormat) -> None:
    await record_job(tmp_path / "s", frames)
    session = Session.load(tmp_path / "s")
    assert session.manifest["frames"]["format"] == frames
    assert session.manifest["policy"] == {"spec": "scripted:proportional", "sha256": None}
    report = await replay_session(session)
    assert session.result is not None
    assert report.result.outcome.value == session.result["outcome"]
    assert report.calls_replayed == len(session.calls)


async def test_recording_writes_one_record_per_call_with_clock_times(tmp_path: Path) -> None:
    await record_job(tmp_path / "s", "rois")
    lines = (tmp_path / "s" / "calls.jsonl").read_text().splitlines()
    first, *_, last = (json.loads(line) for line in lines)
    assert (first["seq"], first["device"], first["method"], first["t_start"]) == (1, "arm", "connect", 0.0)
    assert last["method"] == "close" and last["t_end"] > 30.0  # a whole job of robot time (about 58 s since issue 18)
    manifest = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert manifest["complete"] and manifest["calls"] == len(lines)
    assert manifest["material"]["name"] == "NaCl" and manifest["target_mg"] == 20.0
    assert {"numpy", "onnxruntime", "pyrealsense2"} <= manifest["libraries"].keys()
    kinds = {role: device["kind"] for role, device in manifest["devices"].items()}
    assert kinds["arm"] == "sim-arm" and kinds["scale"] == "plausible-scale"  # the plausibility guard wraps it
    assert set(kinds.values()) <= DEVICE_KINDS.keys()


async def test_recording_refuses_a_folder_that_holds_a_session(tmp_path: Path) -> None:
    lab = load_lab()
    mat = library_with(None).get("sugar")
    devices = build_devices(lab, mat, LoopClock())
    manifest = build_manifest(lab, mat, JobRequest("sugar", 20.0), "scripted:proportional")
    wrap_for_recording(devices, tmp_path, manifest)
    with pytest.raises(SessionError, match="already holds a session"):
        wrap_for_recording(devices, tmp_path, manifest)
    with pytest.raises(ValueError, match="needs a 'request' object"):
        wrap_for_recording(devices, tmp_path / "other", {"lab": manifest["lab"]})


def test_manifest_never_carries_the_daemon_token() -> None:
    lab = load_lab()
    lab = lab.model_copy(update={"daemon": lab.daemon.model_copy(update={"token": "s3cret-token-0123456789"})})
    mat = library_with(None).get("sugar")
    manifest = build_manifest(lab, mat, JobRequest("sugar", 20.0), "scripted:proportional")
    assert "s3cret" not in json.dumps(manifest)
    assert manifest["redacted"] == ["lab.daemon.token"]
    LabConfig.model_validate(manifest["lab"])  # still a valid lab config


# --- codec and comparison -----------------------------------------------------------------------


def test_codec_round_trips_protocol_values() -> None:
    pose = ToolPose(0.5, 0.0, 0.3, 0.0, 42.5, -1.0)
    values = [
        [Waypoint(pose, 0.5)],
        ArmState(pose, (0.1, -0.2, 0.3), False),
        GripperStatus(True, GripperObject.CONTACT_CLOSING, 180, 0),
        float("inf"),
    ]
    for value in values:
        text = json.dumps(codec.encode(value), allow_nan=False)
        assert codec.decode(json.loads(text)) == value


def test_codec_rebuilds_recorded_errors_with_their_type_and_message(monkeypatch: pytest.MonkeyPatch) -> None:
    timeout = DeviceTimeout("sim scale", "no reply to print within 2.0 s")
    again = codec.decode_error(codec.encode_error(timeout))
    assert type(again) is DeviceTimeout and str(again) == str(timeout) and again.device == "sim scale"
    violation = PathViolation("sim arm", 3, ToolPose(0.9, 0, 0), "outside the safe zone")
    assert type(codec.decode_error(codec.encode_error(violation))) is PathViolation
    foreign = codec.decode_error({"type": "Boom", "module": "elsewhere", "message": "x", "device": "cam"})
    assert type(foreign) is DeviceError and "Boom" in str(foreign)
    imported: list[str] = []
    real_import = importlib.import_module

    def noting_import(name: str) -> ModuleType:
        imported.append(name)
        return real_import(name)

    monkeypatch.setattr(importlib, "import_module", noting_import)
    unlisted = "powderbot.controller.research.soak"  # a real module, but not one errors come from
    rebuilt = codec.decode_error({"type": "SoakFailed", "module": unlisted, "message": "x", "device": "scale"})
    assert type(rebuilt) is DeviceError and unlisted not in imported  # named, never imported
    codec.decode_error(codec.encode_error(timeout))
    assert imported == ["powderbot.drivers.errors"]  # a registered error module is


def test_frames_keep_only_regions_and_rebuild_full_size(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    writer = FrameWriter("rois", [(2, 3, 10, 5), (30, 20, 8, 8)])
    k = writer.add(Frame(7, 1.5, image))
    entry = writer.write(tmp_path)
    frame = FrameReader(tmp_path, entry).frame(k, Frame(7, 1.5, np.empty((0, 0, 3), np.uint8)))
    assert frame.color_bgr.shape == image.shape and (frame.index, frame.timestamp_s) == (7, 1.5)
    assert np.array_equal(frame.color_bgr[3:8, 2:12], image[3:8, 2:12])
    assert np.array_equal(frame.color_bgr[20:28, 30:38], image[20:28, 30:38])
    assert frame.color_bgr[0, 0].sum() == 0


def test_tolerances_follow_the_unit_in_the_field_name() -> None:
    def pose(x_m: float, pitch_deg: float) -> dict[str, Any]:
        encoded: dict[str, Any] = codec.encode(ToolPose(x_m, 0.0, 0.0, pitch_deg=pitch_deg))
        return encoded

    assert first_difference(pose(0.5, 40.0), pose(0.5 + 5e-7, 40.0 + 5e-5)) is None
    diff = first_difference(pose(0.5, 40.0), pose(0.5 + 2e-6, 40.0))
    assert diff is not None and diff.path == "x_m" and diff.tolerance == "1e-06 m"
    diff = first_difference(pose(0.5, 40.0), pose(0.5, 40.001))
    assert diff is not None and diff.path == "pitch_deg" and diff.tolerance == "0.0001 deg"
    diff = first_difference([1, 2], [1, 2, 3])
    assert diff is not None and diff.path == "(list) length"


# --- command line -------------------------------------------------------------------------------


def test_cli_replay_prints_timeline_trace_and_result(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "path.svg"
    assert main(["replay", str(SESSIONS / "depleted"), "--diagram", str(out)]) == 0
    text = capsys.readouterr().out
    assert "#1 arm.connect()" in text and "→ execute_scoopLoop_scoop" in text
    assert "state trace: execute_loadContainer → execute_graspTool" in text
    assert "result: depleted" in text and "identical to the session" in text
    assert out.read_text().lstrip().startswith("<?xml")


def test_cli_replay_json_and_divergence_exit_code(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["replay", str(SESSIONS / "scale_fault"), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["identical"] and data["result"]["outcome"] == "fault"
    assert data["state_trace"][-2:] == ["retreat", "held"]
    lab_file = tmp_path / "lab.toml"
    lab_file.write_text(
        (REPO / "controller" / "lab" / "data" / "sim_lab.toml")
        .read_text()
        .replace("pitch_step_deg = 5.0", "pitch_step_deg = 10.0")
    )
    assert main(["replay", str(SESSIONS / "flour_over_then_ok"), "--lab", str(lab_file), "--json"]) == 1
    divergence = json.loads(capsys.readouterr().out)["divergence"]
    assert divergence["method"] == "move_path" and "pitch_deg" in divergence["difference"]
    assert main(["replay", str(tmp_path / "nothing")]) == 2


def test_cli_weigh_record_then_replay(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    folder = tmp_path / "session"
    args = ["weigh", "--material", "sugar", "--target-mg", "20", "--quiet", "--db", str(tmp_path / "r.db")]
    main([*args, "--record", str(folder)])
    assert {p.name for p in folder.iterdir()} >= {"manifest.json", "calls.jsonl", "frames.npz", "result.json"}
    capsys.readouterr()
    assert main(["replay", str(folder), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["identical"]
