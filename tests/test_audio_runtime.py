"""The shipped SumGRU (ONNX, onnxruntime only): streams, stays monotone, hears flow and not silence."""

from __future__ import annotations

import numpy as np

from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim import microphone as mic
from powderbot.models.audio import features as F
from powderbot.models.audio.runtime import AudioMassMeter, StreamingEstimator, shipped_model_path

LIB = builtin_library()


def _clip(mass_mg: float, seed: int) -> np.ndarray:
    """4 s: a 1.5 s pour of NaCl from t = 0.5 s, with the arm tilting meanwhile."""
    events = [mic.ReleaseEvent(0.5 + 0.02 * (k + 1), mass_mg / 75, 0.02) for k in range(75)] if mass_mg else []
    motions = [mic.MotionEvent(0.4, 2.1, 20.0)]
    return mic.synthesise(LIB.get("NaCl"), 0.0, 100 * F.FRAME_SAMPLES, F.SAMPLE_RATE_HZ, events, motions,
                          np.random.default_rng(seed))


def test_shipped_sumgru_is_small_monotone_and_hears_mass() -> None:
    path = shipped_model_path()
    assert path.stat().st_size < 1_000_000
    est = StreamingEstimator(path)
    silent = est.series(F.network_input(F.log_spectrogram(_clip(0.0, 0))))
    poured = est.series(F.network_input(F.log_spectrogram(_clip(40.0, 0))))
    assert np.all(np.diff(poured) >= -1e-5), "a summing model's estimate must never decrease"
    assert silent[-1] < 5.0
    assert poured[-1] > silent[-1] + 10.0
    assert poured[10] < 5.0  # nothing has fallen in the first 0.4 s


def test_meter_in_blocks_equals_the_offline_series() -> None:
    audio = _clip(20.0, 1)
    est = StreamingEstimator(shipped_model_path())
    offline = est.series(F.network_input(F.log_spectrogram(audio)))
    meter = AudioMassMeter(StreamingEstimator(shipped_model_path()))
    meter.reset()
    got = [meter.push(audio[i : i + 640]) for i in range(0, len(audio), 640)]
    assert abs(got[-1] - offline[-1]) < 1e-4
