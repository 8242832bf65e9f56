"""Simulated contact microphone: audio synthesised from the powder that falls, the arm and the room.

The microphone sits on the spatula holder (issue 17). It hears three things:

1. **Grain impacts.** Every flow unit that leaves the spatula (`Material.flow_unit_mg`: a grain or
   an agglomerate) strikes the vial after falling the drop height, and slides off the blade's tip
   first. Each impact is a force pulse whose energy is the unit's m·g·h (vial) or m·g·ℓ·sin β
   (the slide down the blade), shaped by the Hertz contact time of the unit (small hard grains:
   microseconds, broadband; soft agglomerates: a fraction of a millisecond, low-pass) and filtered
   by the structure's resonances. Because the energy per unit is proportional to its mass, the
   audio power is proportional to the *mass flow*: a fine powder is not louder per milligram than
   a coarse one, it is only smoother (many small impacts instead of a few large ones).
2. **Motor noise** of the arm while it moves (tones of the joint drives plus broadband whine),
   proportional to its speed.
3. **Room noise**: the preamplifier's and lab's floor, always there.

Levels are calibrated as *signal-to-noise ratio*, not in absolute pascals (a contact microphone's
sensitivity depends on how it is glued): `REFERENCE_SNR_DB` states how loud a reference flow is
over the room floor. Constants say where they come from; "assumption" marks the ones that are not
measured and would be the first to recalibrate against a recording (record one with the real
driver, compare band powers). The time stamps are the lab clock's.

Release events come from `on_world_release` (the simulated lab registers it in
`PowderWorld.release_listeners`), from `on_release` (tests, the pour experiment) or from
`WorldEventTap`, which reads the world's own event log without changing the world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from powderbot.drivers.errors import DeviceNotConnected
from powderbot.drivers.lab.materials import Material
from powderbot.drivers.protocols import AudioBlock, Clock
from powderbot.drivers.settings import SimMicrophoneSettings
from powderbot.drivers.sim import physics

G_M_S2 = 9.81
# Drop height from the spatula tip to the powder in the vial. The lab file puts the vial's pose at
# z = 0.16 m with the tip held over its mouth; 30 mm is an assumption for a 20 ml vial part-filled.
DEFAULT_DROP_HEIGHT_M = 0.030
# The last half of the blade (physics.BLADE_LENGTH_MM, 11.5 mm) is what a sliding grain runs down.
BLADE_SLIDE_M = physics.BLADE_LENGTH_MM / 2000.0
# Coupling of the two impact paths into the contact microphone on the spatula holder, as a share
# of the impact energy reaching the sensor. Assumption: the blade is glued to the sensor (1); the
# vial reaches it only through the air and the table (−10 dB), cf. the thesis App. A.3, where the
# contact microphone was "relatively unaffected" by airborne sound.
SPATULA_COUPLING = 1.0
VIAL_COUPLING = 0.1
# Calibration anchor (assumption, from the thesis's Fig. 3.2/A.6: pours of grams per second stand
# 30–40 dB over the floor of a contact microphone; energy is linear in mass flow, so 1 g/s at
# +30 dB puts 10 mg/s of a reference grain at the reference geometry at +10 dB, 1 mg/s at 0 dB).
REFERENCE_FLOW_MG_S = 1.0
REFERENCE_SNR_DB = 0.0
REFERENCE_TILT_DEG = 30.0
# Room floor: −60 dBFS in the 0–12.8 kHz band (assumption: an electret/piezo preamp at a 16-bit
# interface with some head-room; the thesis's lab had fans and voices, App. A.3).
ROOM_NOISE_RMS_FS = 1e-3
ROOM_PINK_SHARE = 0.5  # half of the floor is 1/f (fans, mains hum harmonics), half white
# Motor noise while the arm moves: +6 dB over the floor at 30 °/s of tool rotation (assumption;
# the thesis found robot actuation "relatively" absent from the contact microphone, A.3), with
# tones at the FR3 drives' commutation frequency and harmonics (assumption: 320 Hz), below 2 kHz.
MOTOR_RMS_AT_REFERENCE = 2.0 * ROOM_NOISE_RMS_FS
MOTOR_REFERENCE_DEG_S = 30.0
MOTOR_TONE_HZ = 320.0
MOTOR_BROADBAND_CUTOFF_HZ = 2000.0
# Structural modes heard by the sensor (frequency Hz, relative amplitude, quality factor).
# Assumption: a steel spatula blade and a 20 ml glass vial have bending modes of a few kHz
# (plate/shell formulas give 1–8 kHz for these sizes); Q ≈ 15–30 for a glued, handled part.
MODES: tuple[tuple[float, float, float], ...] = (
    (1150.0, 0.6, 15.0),
    (2900.0, 1.0, 25.0),
    (4700.0, 0.8, 25.0),
    (7300.0, 0.5, 30.0),
    (10100.0, 0.3, 30.0),
)
# A world release is stamped at the end of the motion that caused it (drivers/sim/world.py); a
# dispensing step's incline or shake lasts a few tenths of a second (WorldEventTap's spread too).
WORLD_SPREAD_S = 0.3
KERNEL_S = 0.025  # modes with Q ≤ 30 above 1 kHz have decayed by > 40 dB after 25 ms
# Hertz contact: t_c = 2.87·(m*² / (R·E*²·v))^(1/5) (Johnson, Contact Mechanics, §11.4).
# E* of a crystalline grain on glass ≈ 10 GPa (salt, sugar, sand: 20–70 GPa, reduced); of a
# loose agglomerate ≈ 1 MPa (assumption: soft, like a powder compact at low solid fraction).
GRAIN_MODULUS_PA = 1e10
AGGLOMERATE_MODULUS_PA = 1e6
IMPACT_JITTER_SIGMA = 0.5  # log-normal spread of single-impact energies (orientation, sub-unit sizes)
MAX_IMPACTS_PER_EVENT = 200_000


@dataclass(frozen=True)
class ReleaseEvent:
    """Powder that left the spatula: `mass_mg` spread uniformly over [time_s − duration_s, time_s]."""

    time_s: float
    mass_mg: float
    duration_s: float = 0.0
    drop_height_m: float = DEFAULT_DROP_HEIGHT_M
    tilt_deg: float = REFERENCE_TILT_DEG


@dataclass(frozen=True)
class MotionEvent:
    """The arm moving between two times at a tool rotation speed (motor noise)."""

    start_s: float
    end_s: float
    speed_deg_s: float


def unit_diameter_m(material: Material) -> float:
    return max(material.particle_size_um / 1000.0, material.clump_diameter_mm) / 1000.0


def is_agglomerate(material: Material) -> bool:
    """Powder leaves as agglomerates when those are larger than the grains (`flow_unit_mg`)."""
    return material.clump_diameter_mm > material.particle_size_um / 1000.0


def contact_time_s(material: Material, drop_height_m: float) -> float:
    """Hertz contact duration of one flow unit hitting the vial at the free-fall speed."""
    d = unit_diameter_m(material)
    mass_kg = material.flow_unit_mg * 1e-6
    v = math.sqrt(2.0 * G_M_S2 * max(drop_height_m, 1e-3))
    modulus = AGGLOMERATE_MODULUS_PA if is_agglomerate(material) else GRAIN_MODULUS_PA
    return 2.87 * (mass_kg**2 / ((d / 2.0) * modulus**2 * v)) ** 0.2


def impact_kernel(material: Material, drop_height_m: float, sample_rate_hz: int) -> np.ndarray:
    """Sensor response to one impact: the structure's modes excited by a half-sine force pulse.

    The pulse's spectrum (|cos(πf t_c)| / (1 − (2 f t_c)²)) weights each mode, so a soft
    agglomerate excites the upper modes less; the kernel's energy is normalised for an ideal
    (instant) impact, so a softer impact delivers less energy to the sensor, as it should.
    """
    t = np.arange(int(KERNEL_S * sample_rate_hz)) / sample_rate_hz
    tc = contact_time_s(material, drop_height_m)
    ideal = np.zeros_like(t)
    kernel = np.zeros_like(t)
    for freq, amp, q in MODES:
        if freq >= sample_rate_hz / 2:
            continue
        mode = amp * np.exp(-math.pi * freq * t / q) * np.sin(2 * math.pi * freq * t)
        x = 2.0 * freq * tc
        weight = 1.0 if abs(x - 1.0) < 1e-6 else abs(math.cos(math.pi * freq * tc) / (1.0 - x * x))
        ideal += mode
        kernel += mode * min(1.0, weight)
    return kernel / math.sqrt(float(np.sum(ideal**2)))


def energy_per_mg(drop_height_m: float, tilt_deg: float) -> float:
    """Coupled impact energy per mg released (J/mg × coupling): vial drop plus the slide off the blade."""
    slide = BLADE_SLIDE_M * max(0.05, math.sin(math.radians(tilt_deg)))
    return 1e-6 * G_M_S2 * (VIAL_COUPLING * drop_height_m + SPATULA_COUPLING * slide)


def reference_amplitude(sample_rate_hz: int) -> float:
    """Amplitude scale so that REFERENCE_FLOW_MG_S at the reference geometry has REFERENCE_SNR_DB.

    An impact train of rate r and per-impact energy e through a unit-energy kernel has variance
    r·e·k/fs; with the flow ṁ = r·m_unit and e ∝ m_unit the variance is ṁ·(energy per mg)·k/fs.
    """
    target_var = ROOM_NOISE_RMS_FS**2 * 10.0 ** (REFERENCE_SNR_DB / 10.0)
    e_ref = energy_per_mg(DEFAULT_DROP_HEIGHT_M, REFERENCE_TILT_DEG)
    return target_var * sample_rate_hz / (REFERENCE_FLOW_MG_S * e_ref)


def impacts_for(
    event: ReleaseEvent, material: Material, sample_rate_hz: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Impact times (s) and energies (variance units) of the blade slide and the vial strike.

    The mass is split into flow units (the count is Poisson around mass/unit, at least one unit
    when anything fell); each slides off at its release time and lands after the free fall.
    """
    if event.mass_mg <= 0.0:
        empty = np.zeros(0)
        return empty, empty, empty, empty
    unit = material.flow_unit_mg
    n = int(min(MAX_IMPACTS_PER_EVENT, max(1, round(event.mass_mg / unit))))
    per_unit = event.mass_mg / n
    release = event.time_s - event.duration_s * rng.random(n)
    fall_s = math.sqrt(2.0 * max(event.drop_height_m, 0.0) / G_M_S2)
    jitter = rng.lognormal(-IMPACT_JITTER_SIGMA**2 / 2, IMPACT_JITTER_SIGMA, size=(2, n))
    scale = reference_amplitude(sample_rate_hz) * per_unit * 1e-6 * G_M_S2
    slide = BLADE_SLIDE_M * max(0.05, math.sin(math.radians(event.tilt_deg)))
    e_slide = scale * SPATULA_COUPLING * slide * jitter[0]
    e_vial = scale * VIAL_COUPLING * event.drop_height_m * jitter[1]
    return release, e_slide, release + fall_s, e_vial


def _deposit(out: np.ndarray, start_s: float, fs: int, times_s: np.ndarray, energy: np.ndarray,
             rng: np.random.Generator) -> None:
    """Add impulses of random sign with the given energies at their sample positions."""
    idx = np.floor((times_s - start_s) * fs).astype(np.int64)
    ok = (idx >= 0) & (idx < len(out))
    if np.any(ok):
        signs = rng.choice((-1.0, 1.0), size=int(ok.sum()))
        np.add.at(out, idx[ok], signs * np.sqrt(energy[ok]))


def _fft_convolve(x: np.ndarray, k: np.ndarray) -> np.ndarray:
    n = len(x) + len(k) - 1
    size = 1 << (n - 1).bit_length()
    return np.fft.irfft(np.fft.rfft(x, size) * np.fft.rfft(k, size), size)[:n]


def room_noise(n: int, sample_rate_hz: int, rng: np.random.Generator) -> np.ndarray:
    """White plus 1/f noise of total RMS ROOM_NOISE_RMS_FS."""
    white = rng.standard_normal(n)
    spectrum = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n, 1.0 / sample_rate_hz)
    spectrum[1:] /= np.sqrt(f[1:] / 100.0)
    spectrum[0] = 0.0
    pink = np.fft.irfft(spectrum, n)
    pink /= max(float(np.std(pink)), 1e-12)
    mix = math.sqrt(1 - ROOM_PINK_SHARE) * white + math.sqrt(ROOM_PINK_SHARE) * pink
    return ROOM_NOISE_RMS_FS * mix


def motor_noise(
    start_s: float, n: int, sample_rate_hz: int, motions: list[MotionEvent], rng: np.random.Generator
) -> np.ndarray:
    """Drive tones and low-passed whine during each motion, RMS proportional to rotation speed."""
    t = start_s + np.arange(n) / sample_rate_hz
    envelope = np.zeros(n)
    for m in motions:
        envelope[(t >= m.start_s) & (t < m.end_s)] += m.speed_deg_s / MOTOR_REFERENCE_DEG_S
    if not np.any(envelope):
        return np.zeros(n)
    tones = sum(np.sin(2 * math.pi * MOTOR_TONE_HZ * k * t + rng.uniform(0, 2 * math.pi)) / k for k in (1, 2, 3))
    spectrum = np.fft.rfft(rng.standard_normal(n))
    spectrum[np.fft.rfftfreq(n, 1.0 / sample_rate_hz) > MOTOR_BROADBAND_CUTOFF_HZ] = 0.0
    whine = np.fft.irfft(spectrum, n)
    base = np.asarray(tones) / math.sqrt(0.5 * (1 + 1 / 4 + 1 / 9)) + whine / max(float(np.std(whine)), 1e-12)
    return MOTOR_RMS_AT_REFERENCE / math.sqrt(2.0) * envelope * base


def synthesise(
    material: Material,
    start_s: float,
    n_samples: int,
    sample_rate_hz: int,
    releases: list[ReleaseEvent],
    motions: list[MotionEvent],
    rng: np.random.Generator,
    *,
    noise: bool = True,
) -> np.ndarray:
    """Contact-microphone samples (full-scale units) over [start_s, start_s + n/fs).

    Impacts whose response starts up to `KERNEL_S` before the window still ring into it.
    """
    fs = sample_rate_hz
    pre = int(KERNEL_S * fs)
    slides = np.zeros(n_samples + pre)
    vial: dict[float, np.ndarray] = {}
    for event in releases:
        r_t, r_e, v_t, v_e = impacts_for(event, material, fs, rng)
        _deposit(slides, start_s - pre / fs, fs, r_t, r_e, rng)
        buf = vial.setdefault(round(event.drop_height_m, 3), np.zeros(n_samples + pre))
        _deposit(buf, start_s - pre / fs, fs, v_t, v_e, rng)
    out = np.zeros(n_samples + pre)
    if np.any(slides):
        # The slide is a grain scraping the blade: the blade's modes, excited by the same contact.
        out += _fft_convolve(slides, impact_kernel(material, 0.0, fs))[: n_samples + pre]
    for height, buf in vial.items():
        if np.any(buf):
            out += _fft_convolve(buf, impact_kernel(material, height, fs))[: n_samples + pre]
    audio = out[pre:]
    if noise:
        audio = audio + room_noise(n_samples, fs, rng) + motor_noise(start_s, n_samples, fs, motions, rng)
    return audio.astype(np.float32)


@dataclass
class SimMicrophone:
    """The Microphone protocol on the simulated lab: `read` waits out the block on the lab clock.

    Feed it with `on_release` / `on_motion` (or a `WorldEventTap`). Each block is synthesised from
    the events that reach into it; randomness comes from the settings' seed, one stream per block,
    so a run is reproducible whatever the read sizes' timing.
    """

    clock: Clock
    material: Material
    settings: SimMicrophoneSettings = field(default_factory=SimMicrophoneSettings)
    name: str = "sim microphone"
    releases: list[ReleaseEvent] = field(default_factory=list)
    motions: list[MotionEvent] = field(default_factory=list)
    tap: WorldEventTap | None = None

    def __post_init__(self) -> None:
        self.sample_rate_hz = self.settings.sample_rate_hz
        self._gain = 10.0 ** (self.settings.gain_db / 20.0)
        self._next_sample = 0
        self._start_s = 0.0
        self._blocks = 0
        self._connected = False

    async def connect(self) -> None:
        self._start_s = self.clock.now()
        self._next_sample = 0
        self._connected = True

    async def close(self) -> None:
        self._connected = False

    def on_release(self, mass_mg: float, time_s: float, duration_s: float = 0.0,
                   drop_height_m: float = DEFAULT_DROP_HEIGHT_M, tilt_deg: float = REFERENCE_TILT_DEG) -> None:
        """Powder left the spatula (the world's hook, or a test)."""
        if mass_mg > 0.0:
            self.releases.append(ReleaseEvent(time_s, mass_mg, duration_s, drop_height_m, tilt_deg))

    def on_world_release(self, mass_mg: float, time_s: float, tilt_deg: float, into: str) -> None:
        """`PowderWorld.release_listeners`: what left the spatula, stamped at the end of its motion.

        The world stamps a motion's release when the motion ends, so it is spread over the
        `WORLD_SPREAD_S` before. Every release slides off the blade (heard through the holder);
        only powder that lands in the vial strikes glass: the container's bed and the bench are
        soft and far from the sensor (no vial impact, drop height 0).
        """
        drop = DEFAULT_DROP_HEIGHT_M if into == "vial" else 0.0
        self.on_release(mass_mg, time_s, WORLD_SPREAD_S, drop, tilt_deg)

    def on_motion(self, start_s: float, end_s: float, speed_deg_s: float) -> None:
        self.motions.append(MotionEvent(start_s, end_s, speed_deg_s))

    async def flush(self) -> None:
        """Skip to the lab clock's now: the audio not read is never synthesised."""
        if not self._connected:
            raise DeviceNotConnected(self.name, "connect() first")
        behind = self.clock.now() - (self._start_s + self._next_sample / self.sample_rate_hz)
        if behind > 0:
            self._next_sample += int(behind * self.sample_rate_hz)

    async def read(self, duration_s: float, timeout_s: float = 1.0) -> AudioBlock:
        if not self._connected:
            raise DeviceNotConnected(self.name, "connect() first")
        fs = self.sample_rate_hz
        n = max(1, round(duration_s * fs))
        start = self._start_s + self._next_sample / fs
        end = start + n / fs
        wait = end - self.clock.now()
        if wait > 0:
            await self.clock.sleep(wait)
        if self.tap is not None:
            self.tap.poll(self)
        horizon = start - KERNEL_S - 1.0  # fall time and ringing: older events cannot reach this block
        events = [e for e in self.releases if e.time_s >= horizon and e.time_s - e.duration_s < end]
        motions = [m for m in self.motions if m.end_s > start and m.start_s < end]
        rng = np.random.default_rng([self.settings.seed, self._blocks])
        samples = synthesise(self.material, start, n, fs, events, motions, rng) * self._gain
        self._next_sample += n
        self._blocks += 1
        self.releases = [e for e in self.releases if e.time_s >= horizon]
        return AudioBlock(start, fs, samples.astype(np.float32))


@dataclass
class WorldEventTap:
    """Reads the simulated world's release events (`PowderWorld.events`) without changing the world.

    The world stamps a path's releases at the end of the motion, so each is spread over
    `spread_s` before its stamp (a tilt step of the dispensing loop lasts a few tenths of a second).
    Only powder that went into the vial is heard falling into it.
    """

    world: object  # PowderWorld; typed loosely so this module does not import world.py's internals
    spread_s: float = 0.3
    drop_height_m: float = DEFAULT_DROP_HEIGHT_M
    _seen: int = 0

    def poll(self, microphone: SimMicrophone) -> None:
        events = getattr(self.world, "events", [])
        for event in events[self._seen:]:
            if event.kind in ("tilt", "shake") and event.detail.get("into") == "vial":
                tilt = float(getattr(getattr(self.world, "dispenser", None), "tilt_deg", REFERENCE_TILT_DEG))
                microphone.on_release(float(event.detail["released_mg"]), event.time_s, self.spread_s,
                                      self.drop_height_m, tilt)
        self._seen = len(events)
