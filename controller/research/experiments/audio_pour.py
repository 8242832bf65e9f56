"""The thesis's Fig. 3.11 on the simulated lab: pour towards a commanded mass, stop on audio alone.

The spatula is loaded by a scoop, then tilted at a constant 9 °/s (the thesis's controllable pour)
in 20 ms steps of the dispensing model; every 40 ms frame of the simulated microphone goes
through the streaming spectrogram and the ONNX estimator, and the tilt stops at the first frame
whose estimate reaches the target. What was released by then (including what is still falling)
is the poured mass; the balance is not consulted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from powderbot.drivers.lab.materials import Material
from powderbot.drivers.sim import physics
from powderbot.drivers.sim.microphone import KERNEL_S, MotionEvent, ReleaseEvent, synthesise
from powderbot.models.audio import features as F
from powderbot.models.audio.runtime import AudioMassMeter, StreamingEstimator

RATE_DEG_S = 9.0
MAX_TILT_DEG = 75.0
DROP_HEIGHT_M = 0.03


@dataclass(frozen=True)
class PourTrial:
    material: str
    target_mg: float
    poured_mg: float
    estimate_mg: float
    stopped_s: float
    load_mg: float
    stopped_on_audio: bool

    @property
    def error_mg(self) -> float:
        return self.poured_mg - self.target_mg


def pour_to_mass(material: Material, target_mg: float, estimator: StreamingEstimator,
                 rng: np.random.Generator) -> PourTrial:
    """One pour: tilt until the audio estimate reaches `target_mg` (or the spatula is at 75°)."""
    stroke = physics.StrokeGeometry(float(rng.uniform(30, 45)), float(rng.uniform(10, 15)), float(rng.uniform(20, 28)))
    load = physics.scoop(material, stroke, rng)
    model = physics.DispenseModel(material, load, 0.0, rng)
    load_mg = model.spoon_mass_mg()
    meter = AudioMassMeter(estimator)
    meter.reset()
    releases: list[ReleaseEvent] = []
    fs, n = F.SAMPLE_RATE_HZ, F.FRAME_SAMPLES
    t, estimate, stopped, poured = 0.0, 0.0, False, 0.0
    stop_s: float | None = None  # when the tilt stopped (on audio, or at the end of its travel)
    fall_s = math.sqrt(2 * DROP_HEIGHT_M / 9.81)
    while True:
        moving = not stopped and model.tilt_deg < MAX_TILT_DEG
        if moving:
            for k in (1, 2):
                beta = min(MAX_TILT_DEG, model.tilt_deg + RATE_DEG_S * F.FRAME_S / 2)
                mg = model.tilt_to(beta, physics.REFERENCE_VELOCITY * RATE_DEG_S / 20.0)
                if mg > 0:
                    poured += mg
                    releases.append(ReleaseEvent(t + k * F.FRAME_S / 2, mg, F.FRAME_S / 2, DROP_HEIGHT_M, beta))
        motions = [MotionEvent(t, t + F.FRAME_S, RATE_DEG_S)] if moving else []
        recent = [e for e in releases if e.time_s > t - 1.0 - KERNEL_S]
        audio = synthesise(material, t, n, fs, recent, motions, rng)
        estimate = meter.push(audio)
        t += F.FRAME_S
        if not stopped and estimate >= target_mg:
            stopped, stop_s = True, t
        elif stop_s is None and model.tilt_deg >= MAX_TILT_DEG:
            stop_s = t
        if stop_s is not None and t > stop_s + fall_s + 0.1:
            break
    assert stop_s is not None
    return PourTrial(material.name, target_mg, poured, estimate, stop_s, load_mg, stopped)


def run(materials: list[Material], estimator: StreamingEstimator, trials: int, max_target_mg: float,
        seed: int, min_target_mg: float = 1.0) -> list[PourTrial]:
    """`trials` pours per powder at targets uniform in [min_target_mg, max_target_mg] mg."""
    out = []
    for i, material in enumerate(materials):
        rng = np.random.default_rng([seed, i])
        for _ in range(trials):
            out.append(pour_to_mass(material, float(rng.uniform(min_target_mg, max_target_mg)), estimator, rng))
    return out


TARGET_LEVELS_MG = ((0.0, 2.0), (2.0, 10.0), (10.0, math.inf))


def _stats(errs: np.ndarray) -> dict[str, float]:
    if not len(errs):
        return {"mean_error_mg": math.nan, "sd_error_mg": math.nan, "rmse_mg": math.nan, "n": 0.0}
    return {"mean_error_mg": float(errs.mean()), "sd_error_mg": float(errs.std()),
            "rmse_mg": float(np.sqrt(np.mean(errs**2))), "n": float(len(errs))}


def summarise(trials: list[PourTrial]) -> dict[str, dict[str, float]]:
    """Per powder: final-mass error (poured − commanded) of the pours that stopped on audio, overall
    and by target level; pours whose spatula emptied before the estimate reached the target are
    counted apart (their error is the load's shortfall, not the estimator's)."""
    out: dict[str, dict[str, float]] = {}
    for name in dict.fromkeys(t.material for t in trials):
        sel = [t for t in trials if t.material == name]
        ok = [t for t in sel if t.stopped_on_audio]
        row = _stats(np.array([t.error_mg for t in ok]))
        row.update(trials=float(len(sel)), stopped_on_audio=float(len(ok)), ran_out=float(len(sel) - len(ok)),
                   mean_abs_relative_error=float(np.mean([abs(t.error_mg) / t.target_mg for t in ok])) if ok
                   else math.nan)
        for lo, hi in TARGET_LEVELS_MG:
            level = f"{lo:g}-{hi:g} mg" if hi < math.inf else f">{lo:g} mg"
            errs = np.array([t.error_mg for t in ok if lo < t.target_mg <= hi])
            for key, value in _stats(errs).items():
                row[f"{level} {key}"] = value
        out[name] = row
    return out
