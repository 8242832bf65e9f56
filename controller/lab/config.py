"""The lab file: one validated TOML per lab (coordinates, safe zone, ROIs, thresholds, devices).

Defaults are the paper's and the authors' code's (shared/reference/method-details.md); the
simulated lab's file ships as `controller/lab/data/sim_lab.toml`. Errors name the file and the field.
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, model_validator

from powderbot.drivers.errors import ConfigError, format_validation_error
from powderbot.drivers.faults import FaultsConfig
from powderbot.drivers.lab.geometry import LabLayout, Strict
from powderbot.drivers.protocols import DynamicsFactor


class FillConfig(Strict):
    """Algorithm 1."""

    tau_colour: float = Field(default=30.0, gt=0, le=442)  # OpenCV 8-bit LAB distance; ≤ √3·255, the cube's diagonal
    update_interval_s: float = Field(default=2.0, gt=0, le=60)  # Δt_update
    samples: int = Field(default=5, ge=1, le=100)  # N
    reduce: Literal["mean", "vote"] = "mean"  # the paper's mean, or the authors' majority vote
    frame_timeout_s: float = Field(default=2.0, gt=0, le=60)
    max_frame_retries: int = Field(default=3, ge=0, le=100)
    max_reference_spread: float = Field(default=12.0, gt=0, le=255)  # container ROI LAB std above this: low confidence
    # "interval": N samples Δt_update apart (the authors' code); "still": N consecutive camera frames
    # as soon as the blade is seen to be still (its image moves less than still_shift_px between
    # frames for still_frames frames in a row), at most still_timeout_s after the lift.
    sampling: Literal["interval", "still"] = "still"
    still_shift_px: float = Field(default=1.0, gt=0, le=100)
    still_frames: int = Field(default=3, ge=1, le=100)
    still_timeout_s: float = Field(default=4.0, gt=0, le=600)


class ScoopConfig(Strict):
    """Algorithm 2 lines 1–23 and eqn (1)."""

    # A scoop pitch is between flat (0°) and vertical (90°); a depth or length within the spatula's
    # reach into a container (100 mm); fill thresholds are percentages.
    pitch_init_deg: float = Field(default=40.0, ge=0, le=90)
    depth_init_mm: float = Field(default=15.0, gt=0, le=100)
    length_mm: float = Field(default=25.0, gt=0, le=100)
    pitch_step_deg: float = Field(default=5.0, gt=0, le=45)  # Δθ
    depth_step_mm: float = Field(default=1.0, gt=0, le=20)  # ΔD
    pitch_min_deg: float = Field(default=20.0, ge=0, le=90)
    pitch_max_deg: float = Field(default=60.0, ge=0, le=90)
    depth_min_mm: float = Field(default=12.0, gt=0, le=100)
    depth_max_mm: float = Field(default=18.0, gt=0, le=100)
    t_empty: float = Field(default=16.0, ge=0, le=100)  # % fill, Section 3.3
    t_clumps: float = Field(default=28.0, ge=0, le=100)  # % fill, Section 3.4
    waypoints: int = Field(default=100, ge=3, le=2000)  # authors' code
    max_attempts: int = Field(default=20, ge=1, le=1000)
    lift_mm: float = Field(default=40.0, gt=0, le=500)  # lift after the stroke, before measuring
    # Issue 16: "cem" plans each stroke (start point, θ, D, L) on the bed's height map with the
    # scoop model; Algorithm 2's fill check still judges it (docs/scoopmodel.md).
    planner: Literal["algorithm2", "cem"] = "algorithm2"
    planner_model: str = "builtin:scoopmodel.onnx"  # or a path, relative to the lab file
    planner_load_factor: float = Field(default=3.0, ge=1.0, le=20.0)  # first goal: this × the target (measured)
    planner_goal_step_max: float = Field(default=2.0, gt=1.0, le=10.0)  # most a fill verdict changes the goal
    # What a scoop is judged against. "load": its mass, estimated from the fill and the powder's bulk
    # density, against the band of loads the dispensing policy doses best from (`load_bands`, measured
    # per powder and target by `powderbot policy bands`); "fill": the paper's global t_empty/t_clumps.
    aim: Literal["load", "fill"] = "load"
    load_bands: str = "builtin:flip_load_bands.json"  # or a path, relative to the lab file
    # The camera's fill per mm³ of powder on the spoon, and the reading above which it no longer tells
    # the volume (the heap hides its own growth); `powderbot calibrate fill` measures both.
    fill_percent_per_mm3: float = Field(default=0.21, gt=0.0, le=10.0)
    fill_saturation_percent: float = Field(default=27.0, gt=0.0, le=100.0)
    # The planner's largest stroke still under-scooping this many times in a row: the bed is spent.
    depletion_confirmations: int = Field(default=3, ge=1, le=100)
    # An over-scoop with the load goal at its band's low end this many times in a row: no smaller
    # stroke is there, so the over-scoop is dispensed rather than repeated up to max_attempts.
    floor_over_confirmations: int = Field(default=2, ge=1, le=100)
    # ... unless that stroke's scoop still carries this share of the dose left to give: then the
    # bed is not spent, the spoon is (a world that carries less than the model predicts), and the
    # scoop is dispensed and the vial topped up by further scoops ([throughput] max_topups).
    short_load_fraction: float = Field(default=0.5, gt=0.0, le=1.0)

    @model_validator(mode="after")
    def _limits(self) -> ScoopConfig:
        if not self.pitch_min_deg <= self.pitch_init_deg <= self.pitch_max_deg:
            raise ValueError("pitch_init_deg must lie within [pitch_min_deg, pitch_max_deg]")
        if not self.depth_min_mm <= self.depth_init_mm <= self.depth_max_mm:
            raise ValueError("depth_init_mm must lie within [depth_min_mm, depth_max_mm]")
        if self.t_empty >= self.t_clumps:
            raise ValueError(f"t_empty ({self.t_empty}) must be below t_clumps ({self.t_clumps})")
        return self


class DispenseConfig(Strict):
    """Algorithm 2 lines 24–34. The action scaling belongs to the trained model (models/flip_actions.py)."""

    pitch_start_deg: float = Field(default=10.0, ge=0.0, le=45.0)  # θ_dispensing
    pitch_min_deg: float = Field(default=0.0, ge=0, le=90)
    pitch_max_deg: float = Field(default=45.0, ge=0, le=90)
    episode_length: int = Field(default=10, ge=1, le=10_000)  # ε_length
    error_threshold_mg: float = Field(default=1.0, gt=0, le=1000)  # E_threshold
    target_min_mg: float = Field(default=5.0, gt=0, le=100_000)
    target_max_mg: float = Field(default=50.0, gt=0, le=100_000)
    tolerance_mg: float = Field(default=2.0, gt=0, le=1000)  # a job is 'ok' within this
    settle_timeout_s: float = Field(default=15.0, gt=0, le=3600)
    # A reading above this (the most the spatula can carry, generously) is a glitch, never a weight.
    spoon_capacity_mg: float = Field(default=500.0, gt=0, le=100_000)

    @model_validator(mode="after")
    def _ranges(self) -> DispenseConfig:
        if self.target_min_mg >= self.target_max_mg:
            raise ValueError(f"target_min_mg ({self.target_min_mg}) must be below target_max_mg ({self.target_max_mg})")
        if self.pitch_min_deg > self.pitch_start_deg or self.pitch_start_deg > self.pitch_max_deg:
            raise ValueError("pitch_start_deg must lie within [pitch_min_deg, pitch_max_deg]")
        if self.target_max_mg > self.spoon_capacity_mg:
            raise ValueError(
                f"target_max_mg ({self.target_max_mg}) is more than spoon_capacity_mg ({self.spoon_capacity_mg})"
            )
        return self

    policy_model: str = "builtin:flip_random.onnx"  # or a path, or "scripted:proportional"


# A dynamics factor (velocity, acceleration, jerk) is a share of the FR3's limits: in (0, 1].
Factor = Annotated[float, Field(gt=0, le=1)]
Dynamics = tuple[Factor, Factor, Factor]
Stiffness = Annotated[float, Field(ge=0, le=3000)]  # N/m, the FR3's Cartesian impedance limit
TorsionStiffness = Annotated[float, Field(ge=0, le=300)]  # Nm/rad


class VelocityConfig(Strict):
    """Dynamics factors (velocity, acceleration, jerk) of the authors' code."""

    slow: Dynamics = (0.25, 0.15, 0.15)
    fast: Dynamics = (0.4, 0.22, 0.35)
    transfer: Dynamics = (0.25, 0.13, 0.05)
    dual_threshold_pitch_deg: float = Field(default=40.0, ge=0, le=90)  # slow when the final scoop pitch is below this
    # Cartesian impedance: translational N/m, then rotational Nm/rad, within the FR3's limits
    scoop_stiffness: tuple[Stiffness, Stiffness, Stiffness, TorsionStiffness, TorsionStiffness, TorsionStiffness] = (
        600, 600, 600, 40, 40, 40
    )

    @staticmethod
    def factor(values: tuple[float, float, float]) -> DynamicsFactor:
        return DynamicsFactor(*values)


class ThroughputConfig(Strict):
    """Robot-time savings that leave Algorithms 1–2 as they are (issue 18); `baseline()` turns them off."""

    # Dynamics for moves without a loaded spatula (empty gripper, the container, the empty tool),
    # within the FR3's limits (the simulated arm also caps joint speed at DQ_MAX × velocity).
    unladen: Dynamics | None = (0.7, 0.5, 0.4)
    warm_start: bool = True  # first scoop at this powder's last accepted θ and D (the job store)
    overlap_tare: bool = True  # tare while the loaded spatula travels to the vial
    local_moves: bool = True  # rescoop straight back to point A, vial to vial across the rack (no transit climb)
    max_topups: int = Field(default=2, ge=0, le=20)  # rescoops for a vial whose dose ran the spatula short
    confirm_stable: bool = True  # after each dispense step, a second stable reading must agree with the first

    @staticmethod
    def off() -> ThroughputConfig:
        return ThroughputConfig(
            unladen=None, warm_start=False, overlap_tare=False, local_moves=False, max_topups=0, confirm_stable=False
        )


class AudioSettleConfig(Strict):
    """Issue 17: the microphone's estimate of what fell during a dispense step, as an extra input.

    When it says nothing fell, "shorten" accepts the balance's first stable reading (no
    confirmation read) and "skip" takes no reading at all for that step (the last one stands).
    The first step of an episode, and any step after which the loop would stop, always take the
    full settle: the balance alone judges the final mass. Off by default (docs/audio.md measures it).
    """

    settle: Literal["off", "shorten", "skip"] = "off"
    model: str = "builtin:audio_sumgru.onnx"  # a streaming step model (models/audio), or a path
    nothing_fell_mg: float = Field(default=2.2, gt=0, le=50)  # a step estimate below this: nothing fell
    listen_s: float = Field(default=0.3, gt=0, le=5)  # audio after the step: fall, ringing, the estimator's lag


class WatchdogConfig(Strict):
    """Longest robot time each state may take before it is treated as a fault."""

    load_container_s: float = Field(default=120.0, gt=0, le=86_400)
    grasp_tool_s: float = Field(default=120.0, gt=0, le=86_400)
    scoop_loop_s: float = Field(default=900.0, gt=0, le=86_400)
    transfer_s: float = Field(default=120.0, gt=0, le=86_400)
    dispense_s: float = Field(default=600.0, gt=0, le=86_400)
    unload_s: float = Field(default=180.0, gt=0, le=86_400)
    retreat_s: float = Field(default=120.0, gt=0, le=86_400)


class DaemonConfig(Strict):
    """`powderbot daemon` defaults; its command line and POWDERBOT_TOKEN override them."""

    host: str = "127.0.0.1"  # any non-loopback address requires a token
    port: int = Field(default=8765, ge=0, le=65535)
    token: str | None = Field(default=None, min_length=16)  # bearer token every request must carry
    max_body_bytes: int = Field(default=65536, ge=1024, le=16 * 1024 * 1024)


class LabConfig(LabLayout):
    """The whole lab file: the physical layout, plus Algorithms 1–2's parameters and the daemon's."""

    name: str = "lab"
    results_db: str = "powderbot-results.sqlite"
    fill: FillConfig = FillConfig()
    scoop: ScoopConfig = ScoopConfig()
    dispense: DispenseConfig = DispenseConfig()
    velocity: VelocityConfig = VelocityConfig()
    watchdogs: WatchdogConfig = WatchdogConfig()
    throughput: ThroughputConfig = ThroughputConfig()
    audio: AudioSettleConfig = AudioSettleConfig()
    daemon: DaemonConfig = DaemonConfig()
    faults: FaultsConfig = FaultsConfig()  # injected faults (none by default; see drivers/faults.py)

    source: str = Field(default="<memory>", exclude=True)

    def baseline(self) -> LabConfig:
        """This lab with issue 18's savings off: fixed-gap fill sampling, one velocity, tare at the vial."""
        lab = self.model_copy(
            update={
                "fill": self.fill.model_copy(update={"sampling": "interval"}),
                "throughput": ThroughputConfig.off(),
            }
        )
        lab.source = self.source
        return lab

    @model_validator(mode="before")
    @classmethod
    def _real_arm_names_its_camera(cls, data: Any) -> Any:
        """A real arm needs a real camera table: never a silently simulated camera beside it."""
        if isinstance(data, dict):
            devices = data.get("devices")
            if isinstance(devices, dict):
                arm = devices.get("arm")
                if isinstance(arm, dict) and arm.get("driver", "sim") != "sim" and "camera" not in devices:
                    raise ValueError(
                        f"[devices.arm] driver = {arm.get('driver')!r} is a real arm, but [devices.camera] is "
                        'missing: name the camera (driver = "realsense", or "sim" on purpose)'
                    )
        return data

    @model_validator(mode="after")
    def _audio_hears_this_lab(self) -> LabConfig:
        """Dosing on audio needs a microphone that hears the powder this lab's arm pours, at the models' rate."""
        if self.audio.settle == "off":
            return self
        from powderbot.models.audio.features import SAMPLE_RATE_HZ

        d = self.devices
        mic = d.microphone
        if mic.sample_rate_hz != SAMPLE_RATE_HZ:
            raise ValueError(
                f"[audio] settle = {self.audio.settle!r} needs [devices.microphone] sample_rate_hz = {SAMPLE_RATE_HZ} "
                f"(the audio models' rate), got {mic.sample_rate_hz}"
            )
        real = [role for role in ("arm", "scale") if getattr(d, role).driver != "sim"]
        if mic.driver == "sim" and real:
            raise ValueError(
                f"[audio] settle = {self.audio.settle!r} with a simulated microphone beside a real {real[0]}: it "
                'would hear silence and skip real settles; set [devices.microphone] driver = "sounddevice"'
            )
        return self

    @model_validator(mode="after")
    def _procedure_fits_the_layout(self) -> LabConfig:
        """Cross-checks between the procedure's parameters and the layout, before any motion."""
        zone, loc, scoop = self.safe_zone, self.locations, self.scoop
        if scoop.depth_max_mm > self.container.depth_mm:
            raise ValueError(
                f"scoop.depth_max_mm ({scoop.depth_max_mm} mm) is deeper than the container "
                f"(container.depth_mm {self.container.depth_mm} mm)"
            )
        deepest = loc.scoop_start.z_m - scoop.depth_max_mm / 1000.0
        if deepest < zone.z_min_m:
            raise ValueError(
                f"the deepest scoop (scoop_start.z_m {loc.scoop_start.z_m} m − depth_max_mm {scoop.depth_max_mm} mm "
                f"= {deepest:.4f} m) goes below safe_zone.z_min_m ({zone.z_min_m} m)"
            )
        end_x = loc.scoop_start.x_m + scoop.length_mm / 1000.0
        if not zone.x_min_m <= end_x <= zone.x_max_m:
            raise ValueError(
                f"the scoop stroke ends at x = {end_x:.4f} m (scoop_start.x_m + length_mm), outside the safe zone"
            )
        lift = loc.scoop_start.z_m + scoop.lift_mm / 1000.0
        if lift > zone.z_max_m:
            raise ValueError(f"the lift after the stroke reaches z = {lift:.4f} m, above safe_zone.z_max_m")
        return self


DEFAULT_LAB = "sim_lab.toml"


def default_lab_text() -> str:
    return resources.files("powderbot.controller.lab").joinpath("data", DEFAULT_LAB).read_text()


def parse_lab(text: str, source: str) -> LabConfig:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from None
    try:
        lab = LabConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(source, exc)) from None
    lab.source = source
    return lab


def load_lab(path: Path | str | None = None) -> LabConfig:
    """The lab file at `path`, or the shipped simulated lab."""
    if path is None:
        return parse_lab(default_lab_text(), f"<builtin {DEFAULT_LAB}>")
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: lab file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: the lab file is a directory") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: the lab file is not UTF-8 text (binary?)") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the lab file: {exc.strerror or exc}") from None
    return parse_lab(text, str(p))
