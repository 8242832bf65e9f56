"""Issue 17 in the lab: the microphone as a lab device, the world's release hook, dosing on audio."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest

from powderbot.controller.audio_settle import StepListener
from powderbot.controller.controller import WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig, default_lab_text, load_lab, parse_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.controller.policies import ScriptedPolicy, load_policy
from powderbot.controller.results import JobRequest
from powderbot.controller.sessions.record import start_recording
from powderbot.controller.sessions.replay import replay_session
from powderbot.drivers.clock import LoopClock, run_fast
from powderbot.drivers.errors import ConfigError, DeviceTimeout
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.protocols import AudioBlock
from powderbot.drivers.replay import codec
from powderbot.drivers.replay.session import Session
from powderbot.drivers.sim.microphone import ROOM_NOISE_RMS_FS, SimMicrophone
from powderbot.drivers.sim.world import Place

LIB = builtin_library()


def _lab_with(microphone: str = "", audio: str = "", arm: str = "") -> LabConfig:
    text = default_lab_text()
    if microphone:
        head, _, tail = text.partition("[devices.microphone]")
        _, _, rest = tail.partition("[audio]")
        text = head + "[devices.microphone]\n" + microphone + "\n[audio]" + rest
    if audio:
        head, _, tail = text.partition("[audio]")
        _, _, rest = tail.partition("[sim]")
        text = head + "[audio]\n" + audio + "\n[sim]" + rest
    if arm:
        text = text.replace('[devices.arm]\ndriver = "sim"', "[devices.arm]\n" + arm)
    return parse_lab(text, "test-lab.toml")


# --- the lab file ----------------------------------------------------------------------------------
def test_builtin_lab_has_a_simulated_microphone_at_the_models_rate_and_audio_off() -> None:
    lab = load_lab()
    assert lab.devices.microphone.driver == "sim"
    assert lab.devices.microphone.sample_rate_hz == 25600
    assert lab.audio.settle == "off"


def test_a_sounddevice_microphone_parses_with_its_settings() -> None:
    lab = _lab_with('driver = "sounddevice"\ndevice = "USB Audio"\nsample_rate_hz = 25600\ngain_db = 12.0')
    assert lab.devices.microphone.driver == "sounddevice"
    assert lab.devices.microphone.gain_db == 12.0


@pytest.mark.parametrize(
    ("microphone", "audio", "field"),
    [
        ('driver = "sim"\nsample_rate_hz = 1000', "", "devices.microphone.sim.sample_rate_hz"),
        ('driver = "sim"\ngain_db = 120.0', "", "devices.microphone.sim.gain_db"),
        ('driver = "cassette"', "", "devices.microphone"),
        ('driver = "sim"\nvolume = 3', "", "volume"),
        ("", 'settle = "sometimes"', "audio.settle"),
        ("", 'settle = "skip"\nnothing_fell_mg = -1.0', "audio.nothing_fell_mg"),
        ("", 'settle = "skip"\nlisten_s = 0', "audio.listen_s"),
    ],
)
def test_bad_microphone_or_audio_values_name_the_field(microphone: str, audio: str, field: str) -> None:
    with pytest.raises(ConfigError) as err:
        _lab_with(microphone, audio)
    message = str(err.value)
    assert "test-lab.toml" in message and field in message
    assert "\n" not in message.strip() or message.count("\n") < 4  # one short message, not a traceback


def test_dosing_on_audio_needs_the_models_sample_rate() -> None:
    with pytest.raises(ConfigError, match="sample_rate_hz = 25600"):
        _lab_with('driver = "sim"\nsample_rate_hz = 32000', 'settle = "skip"')
    assert _lab_with('driver = "sim"\nsample_rate_hz = 32000').audio.settle == "off"  # off: any rate


def test_dosing_on_audio_refuses_a_simulated_microphone_beside_a_real_arm() -> None:
    with pytest.raises(ConfigError, match="simulated microphone beside a real arm"):
        _lab_with(audio='settle = "shorten"', arm='driver = "franky"')


# --- the bundle and the world's release hook -------------------------------------------------------
def _rms_dbfs(samples: np.ndarray) -> float:
    return float(20 * np.log10(np.sqrt(np.mean(samples.astype(np.float64) ** 2)) / ROOM_NOISE_RMS_FS))


def test_the_sim_lab_bundle_carries_a_microphone_that_hears_what_the_world_lets_fall() -> None:
    async def run() -> tuple[float, float, list[tuple[float, str]]]:
        lab = load_lab()
        devices = build_devices(lab, LIB.get("NaCl"), LoopClock(), seed=3)
        assert isinstance(devices.microphone, SimMicrophone)
        assert devices.microphone in devices.connected() and devices.microphone not in cast(list[object], devices.all())
        await devices.connect()
        world = devices.sim.world  # type: ignore[union-attr]
        heard: list[tuple[float, str]] = []
        world.release_listeners.append(lambda mg, t, tilt, into: heard.append((mg, into)))
        quiet = await devices.microphone.read(1.0)
        # The spatula held over the vial, empty: tilting it releases nothing, so the hook stays silent.
        vial = lab.locations.vial.pose()
        world.tool_place, world.tcp, world.dispenser.tilt_deg = Place.GRIPPER, vial.with_pitch(0.0), 0.0
        world.on_path([vial.with_pitch(60.0)], 0.25, devices.clock.now())
        assert heard == []
        # 60 mg on the blade, tilted out over the vial: the hook tells the microphone, which hears it.
        world.on_path([vial.with_pitch(0.0)], 0.25, devices.clock.now())
        world.spoon.powder_mm3 = 60.0 / world.material.density_mg_per_mm3
        world.on_path([vial.with_pitch(60.0)], 0.25, devices.clock.now() + 0.5)
        loud = await devices.microphone.read(1.0)
        await devices.close()
        return _rms_dbfs(quiet.samples), _rms_dbfs(loud.samples), heard

    quiet_db, loud_db, heard = run_fast(run())
    assert abs(quiet_db) < 1.5  # the room floor only
    assert heard and heard[0][1] == "vial" and heard[0][0] > 1.0
    assert loud_db > quiet_db + 6.0


def test_a_release_away_from_the_vial_is_quieter_than_one_into_it() -> None:
    """Only the vial is glass: powder back into the bed or spilled is heard sliding off the blade only."""
    async def level(into: str) -> float:
        clock = LoopClock()
        microphone = SimMicrophone(clock, LIB.get("SiO2"))
        await microphone.connect()
        microphone.on_world_release(30.0, 0.5, 30.0, into)
        return _rms_dbfs((await microphone.read(1.0)).samples)

    assert run_fast(level("vial")) > run_fast(level("container")) > 0.5


# --- dosing on audio ------------------------------------------------------------------------------
def test_listener_hears_a_fall_and_not_silence() -> None:
    async def heard(mass_mg: float) -> float | None:
        lab = _lab_with(audio='settle = "skip"')
        clock = LoopClock()
        microphone = SimMicrophone(clock, LIB.get("NaCl"))
        await microphone.connect()
        listener = StepListener.for_model(microphone, lab.audio, clock)
        assert await listener.heard_mg() is None  # never caught up: no step is heard
        await clock.sleep(2.0)
        await listener.caught_up()
        if mass_mg:
            microphone.on_world_release(mass_mg, clock.now() + 0.6, 30.0, "vial")
        await clock.sleep(0.6)
        return await listener.heard_mg()

    silent, fall = run_fast(heard(0.0)), run_fast(heard(10.0))
    assert silent is not None and fall is not None
    threshold = load_lab().audio.nothing_fell_mg
    assert silent < threshold < fall


class _StableLog:
    """The scale, with every stable reading it returned kept in order."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.stable: list[float] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    async def read_stable(self, timeout_s: float) -> Any:
        reading = await self.inner.read_stable(timeout_s)
        self.stable.append(reading.mass_mg)
        return reading


def _job(settle: str, nothing_fell_mg: float, material: str = "flour", seed: int = 2) -> tuple[Any, Any, list[Any]]:
    lab = _lab_with(audio=f'settle = "{settle}"\nnothing_fell_mg = {nothing_fell_mg}')

    async def run() -> tuple[Any, Any, list[Any]]:
        devices = build_devices(lab, LIB.get(material), LoopClock(), seed=seed)
        scale = _StableLog(devices.scale)
        devices.scale = scale  # type: ignore[assignment]
        policy = load_policy(lab.dispense.policy_model)
        controller = WeighingController(lab, devices, policy, EventBus(log_events=False))
        verdicts: list[dict[str, Any]] = []
        emit = controller._emit

        def watch(kind: str, **data: Any) -> None:
            if kind == "audio_settle":
                verdicts.append(data)
            emit(kind, **data)

        controller._emit = watch  # type: ignore[method-assign]
        try:
            result = await controller.run_job(JobRequest(material, 15.0))
        finally:
            await devices.close()
        return result, (scale, devices.sim.world), verdicts  # type: ignore[union-attr]

    return run_fast(run())


def test_skipping_settles_never_ends_a_dose_on_a_reading_the_balance_did_not_give_after_the_last_step() -> None:
    """A deaf listener (every step 'quiet') skips all it may, yet the final mass is a stable reading
    taken after the last step, and it is what the vial holds."""
    result, (scale, world), verdicts = _job("skip", 50.0)
    skipped = [v for v in verdicts if v["settle"] == "skipped"]
    assert skipped, "the test must exercise skipping"
    assert all(v["settle"] != "full" for v in verdicts)  # the listener was deaf: only the loop's rules settled
    last = result.dispense_steps[-1]
    assert result.final_mg == last.reading_mg == scale.stable[-1]
    assert abs(result.final_mg - world.vial_mg) < 0.5  # the balance's reading of what is in the vial
    # The episode's first step is never heard (its audio is not one step's): it always settles.
    assert len(verdicts) == len(result.dispense_steps) - 1


def test_shortened_settles_still_take_a_stable_reading_every_step() -> None:
    result, (scale, world), verdicts = _job("shorten", 50.0)
    assert verdicts and all(v["settle"] == "shortened" for v in verdicts)
    readings = [s.reading_mg for s in result.dispense_steps]
    # tare, then one stable reading per step (confirmation reads only for the unheard first step)
    assert all(r in scale.stable for r in readings)
    assert abs(result.final_mg - world.vial_mg) < 0.5


def test_with_audio_off_no_step_is_heard() -> None:
    result, _, verdicts = _job("off", 2.2, "NaCl", 1)
    assert verdicts == [] and result.dispense_steps


# --- sessions --------------------------------------------------------------------------------------
@pytest.mark.simtime
async def test_a_job_dosing_on_audio_records_the_microphone_and_replays_call_for_call(tmp_path: Path) -> None:
    lab = _lab_with(audio='settle = "skip"')
    material = LIB.get("flour")
    request = JobRequest(material.name, 15.0, seed=2, id="audio-job")
    # A shallow bed (7 mm) gives a small load, so the scripted pour takes several steps to hear.
    devices = build_devices(lab, material, LoopClock(), seed=2, fill_height_mm=7.0)
    recording = start_recording(devices, tmp_path / "s", lab, material, request, "scripted:proportional")
    controller = WeighingController(lab, recording, ScriptedPolicy())
    try:
        result = await controller.run_job(request)
    finally:
        await recording.close()
    recording.record_result(result)
    session = Session.load(tmp_path / "s")
    reads = [c for c in session.calls if c.device == "microphone" and c.method == "read"]
    assert reads and session.manifest["devices"]["microphone"]["sample_rate_hz"] == 25600
    report = await replay_session(session)  # the same audio gives the same skips, so the same calls
    assert report.calls_replayed == len(session.calls)
    assert report.result.final_mg == result.final_mg


def test_audio_blocks_survive_the_session_codec_bit_for_bit() -> None:
    block = AudioBlock(1.25, 25600, np.random.default_rng(0).standard_normal(2048).astype(np.float32) * 1e-3)
    back = codec.decode(json.loads(json.dumps(codec.encode(block))))
    assert isinstance(back, AudioBlock) and back.start_s == 1.25 and back.sample_rate_hz == 25600
    assert back.samples.dtype == np.float32 and np.array_equal(back.samples, block.samples)


class _FailingMicrophone:
    name = "broken microphone"
    sample_rate_hz = 25600

    def __init__(self, fail_flush: bool) -> None:
        self.fail_flush = fail_flush

    async def connect(self) -> None: ...
    async def close(self) -> None: ...

    async def read(self, duration_s: float, timeout_s: float = 1.0) -> AudioBlock:
        raise DeviceTimeout(self.name, "no audio")

    async def flush(self) -> None:
        if self.fail_flush:
            raise DeviceTimeout(self.name, "no audio")


@pytest.mark.parametrize("fail_flush", [False, True])
def test_a_failing_microphone_makes_the_step_unheard_not_the_job_fail(fail_flush: bool) -> None:
    async def run() -> float | None:
        clock = LoopClock()
        listener = StepListener.for_model(_FailingMicrophone(fail_flush), load_lab().audio, clock)
        await listener.caught_up()
        await clock.sleep(1.0)
        return await listener.heard_mg()

    assert run_fast(run()) is None  # None: the settle weighs on the balance alone
