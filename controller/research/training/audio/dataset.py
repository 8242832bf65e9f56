"""The audio data set: pours and dosing steps of the simulated lab, heard by the simulated microphone.

Like the thesis (§3.3.1) each clip is one motion of a freshly scooped spatula and its label is the
mass that fell; unlike the thesis the simulator also knows *when* it fell (`cum_mg`, per frame),
which the real-time evaluation uses and no model trains on. Two kinds of clip:

- `pour`: tilt from level to a random 20–70° at a constant 8–40 °/s (the thesis: −13…60° at
  12–75 °/s), sometimes followed by a shake: grams in the thesis, tens of mg on this spatula;
- `step`: the dosing loop's move (the FLIP policy's actions): from a pre-tilt near the onset of
  flow, tilt a further 0.5–6° and maybe shake: 0–5 mg, the scale the robot actually doses at.

Clips are 4.0 s (100 frames of 40 ms), every motion ends by 3.4 s so the powder has landed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from powderbot.drivers.lab.materials import Material
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.microphone import G_M_S2, MotionEvent, ReleaseEvent, synthesise
from powderbot.models.audio import features as F

CLIP_S = 4.0
N_FRAMES = int(round(CLIP_S / F.FRAME_S))
TILT_STEP_S = 0.02
SHAKE_S = 0.35  # one shake cycle (physics: ω ≈ 17.8 rad/s at the reference velocity)
SHAKE_MOTOR_DEG_S = 40.0  # motor effort of a shake, as an equivalent rotation speed (assumption)
LAST_MOTION_S = 3.4


@dataclass
class Clip:
    """One recording's features and labels."""

    x: np.ndarray  # (N_FRAMES, N_BANDS) network input
    mass_mg: float
    cum_mg: np.ndarray  # (N_FRAMES,) mass landed by the end of each frame
    kind: str
    drop_height_m: float


def _scoop_load(material: Material, rng: np.random.Generator) -> physics.SpoonLoad:
    stroke = physics.StrokeGeometry(
        pitch_deg=float(rng.uniform(20, 50)),
        penetration_mm=float(rng.uniform(3, 15)),
        chord_mm=float(rng.uniform(10, 28)),
    )
    return physics.scoop(material, stroke, rng)


def simulate_clip(material: Material, rng: np.random.Generator, kind: str) -> Clip:
    """Run one motion on the reduced-order dispensing model and synthesise what the microphone hears."""
    load = _scoop_load(material, rng)
    model = physics.DispenseModel(material, load, 0.0, rng)
    h = float(rng.uniform(0.015, 0.045))
    releases: list[ReleaseEvent] = []
    motions: list[MotionEvent] = []
    velocity = physics.REFERENCE_VELOCITY

    def tilt(start_s: float, to_deg: float, rate_deg_s: float) -> float:
        t, beta = start_s, model.tilt_deg
        n = max(1, math.ceil(abs(to_deg - beta) / (rate_deg_s * TILT_STEP_S)))
        for i in range(1, n + 1):
            t += TILT_STEP_S
            target = beta + (to_deg - beta) * i / n
            mg = model.tilt_to(target, velocity * rate_deg_s / 20.0)
            if mg > 0:
                releases.append(ReleaseEvent(t, mg, TILT_STEP_S, h, target))
        motions.append(MotionEvent(start_s, t, rate_deg_s))
        return t

    def shake(start_s: float) -> float:
        amplitude = float(rng.uniform(3.0, physics.SHAKE_MAX_MM))
        mg = model.shake(amplitude, velocity)
        end = start_s + SHAKE_S
        if mg > 0:
            releases.append(ReleaseEvent(end, mg, SHAKE_S, h, model.tilt_deg))
        motions.append(MotionEvent(start_s, end, SHAKE_MOTOR_DEG_S * amplitude / physics.SHAKE_MAX_MM))
        return end

    if kind == "pour":
        final = float(rng.uniform(20, 70))
        t0 = float(rng.uniform(0.1, 0.5))
        rate = float(rng.uniform(max(final / (LAST_MOTION_S - 0.8 - t0), 8.0), 40.0))
        t = tilt(t0, final, rate)
        if rng.random() < 0.3 and t + 0.2 + SHAKE_S < LAST_MOTION_S:
            shake(t + 0.2)
    else:
        onset = physics.heap_angle_deg(material)
        model.tilt_to(float(rng.uniform(onset - 25, onset + 5)), velocity)  # before the clip: not heard
        model.load.lumps_mg = [m for m in model.load.lumps_mg if rng.random() < 0.5]
        t = tilt(float(rng.uniform(0.1, 0.8)), model.tilt_deg + float(rng.uniform(0.5, 6.0)), 10.0)
        for _ in range(int(rng.integers(0, 3))):
            if t + 0.3 + SHAKE_S < LAST_MOTION_S:
                t = shake(t + float(rng.uniform(0.1, 0.5)))
    fs = F.SAMPLE_RATE_HZ
    n = N_FRAMES * F.FRAME_SAMPLES
    audio = synthesise(material, 0.0, n, fs, releases, motions, rng)
    x = F.network_input(F.log_spectrogram(audio))
    fall = math.sqrt(2 * h / G_M_S2)
    frame_end = (np.arange(N_FRAMES) + 1) * F.FRAME_S
    cum = np.zeros(N_FRAMES)
    for e in releases:  # mass spread uniformly over the event, landing after the free fall
        lo, hi = e.time_s - e.duration_s + fall, e.time_s + fall
        share = np.clip((frame_end - lo) / max(hi - lo, 1e-9), 0.0, 1.0)
        cum += e.mass_mg * share
    return Clip(x, float(sum(e.mass_mg for e in releases)), cum.astype(np.float32), kind, h)


def generate(materials: list[Material], clips_per_material: int, seed: int, out: Path,
             progress: bool = True) -> Path:
    """Simulate the data set and save it as one .npz (x float16, labels, material names)."""
    from tqdm import tqdm

    xs, ys, cums, mats, kinds, hs = [], [], [], [], [], []
    total = len(materials) * clips_per_material
    with tqdm(total=total, desc="audio clips", unit="clip", disable=not progress) as bar:
        for mi, material in enumerate(materials):
            rng = np.random.default_rng([seed, mi])
            for i in range(clips_per_material):
                clip = simulate_clip(material, rng, "pour" if i % 2 == 0 else "step")
                xs.append(clip.x.astype(np.float16))
                ys.append(clip.mass_mg)
                cums.append(clip.cum_mg)
                mats.append(mi)
                kinds.append(clip.kind)
                hs.append(clip.drop_height_m)
                bar.update()
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        out, x=np.stack(xs), mass_mg=np.array(ys, np.float32), cum_mg=np.stack(cums),
        material=np.array(mats, np.int16), kind=np.array(kinds), drop_height_m=np.array(hs, np.float32),
        material_names=np.array([m.name for m in materials]), seed=np.array(seed),
    )
    return out


@dataclass
class AudioDataset:
    x: np.ndarray
    mass_mg: np.ndarray
    cum_mg: np.ndarray
    material: np.ndarray
    kind: np.ndarray
    material_names: list[str]

    @classmethod
    def load(cls, path: Path) -> AudioDataset:
        d = np.load(path)
        return cls(d["x"].astype(np.float32), d["mass_mg"], d["cum_mg"], d["material"], d["kind"],
                   [str(n) for n in d["material_names"]])

    def subset(self, idx: np.ndarray) -> AudioDataset:
        return AudioDataset(self.x[idx], self.mass_mg[idx], self.cum_mg[idx], self.material[idx],
                            self.kind[idx], self.material_names)
