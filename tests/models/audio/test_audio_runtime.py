"""The shipped SumGRU (ONNX, onnxruntime only): streams, stays monotone, hears flow and not silence.

No torch here: this runs in CI on the `test` extra. The model is `models/audio_sumgru.onnx`, trained
by `powderbot audio train --model sumgru` on the simulated data set (docs/audio.md).
"""

from __future__ import annotations

import numpy as np
import pytest

from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.sim import microphone as mic
from powderbot.models.audio import features as F
from powderbot.models.audio.runtime import (
    FEATURE_METADATA,
    AudioMassMeter,
    AudioModelError,
    StreamingEstimator,
    check_feature_metadata,
    shipped_model_path,
)

LIB = builtin_library()


def _clip(mass_mg: float, seed: int, material: str = "NaCl") -> np.ndarray:
    """4 s: a 1.5 s pour from t = 0.5 s, with the arm tilting meanwhile."""
    events = [mic.ReleaseEvent(0.5 + 0.02 * (k + 1), mass_mg / 75, 0.02) for k in range(75)] if mass_mg else []
    motions = [mic.MotionEvent(0.4, 2.1, 20.0)]
    return mic.synthesise(LIB.get(material), 0.0, 100 * F.FRAME_SAMPLES, F.SAMPLE_RATE_HZ, events, motions,
                          np.random.default_rng(seed))


def _series(est: StreamingEstimator, mass_mg: float, seed: int, material: str = "NaCl") -> np.ndarray:
    return est.series(F.network_input(F.log_spectrogram(_clip(mass_mg, seed, material))))


def test_shipped_model_is_a_small_sumgru_trained_on_these_features() -> None:
    path = shipped_model_path()
    assert path.stat().st_size < 1_000_000
    est = StreamingEstimator(path)
    assert est.model == "sumgru"
    for key, value in FEATURE_METADATA.items():
        assert float(est.metadata[key]) == pytest.approx(value)
    assert 1.0 < est.mass_scale_mg < 100.0  # the net's mass unit: the RMS training mass, tens of mg
    assert "NaCl" in est.metadata["audio.materials"]


def test_feature_metadata_mismatch_is_refused() -> None:
    meta = {k: repr(v) for k, v in FEATURE_METADATA.items()}
    check_feature_metadata(shipped_model_path(), meta)
    with pytest.raises(AudioModelError, match="db_offset"):
        check_feature_metadata(shipped_model_path(), {**meta, "audio.db_offset": "60.0"})
    with pytest.raises(AudioModelError, match="no audio.frame_s"):
        check_feature_metadata(shipped_model_path(), {k: v for k, v in meta.items() if k != "audio.frame_s"})


def test_shipped_sumgru_is_monotone_silent_on_silence_and_hears_mass() -> None:
    est = StreamingEstimator(shipped_model_path())
    silent = _series(est, 0.0, 0)
    poured = _series(est, 40.0, 0)
    for s in (silent, poured):
        assert np.all(np.diff(s) >= -1e-5), "a summing model's estimate must never decrease"
        assert s[0] >= 0.0
    assert silent[-1] < 3.0  # only the motor and the room: no mass
    assert poured[10] < 3.0  # nothing has fallen in the first 0.4 s
    # The rise comes with the flow (0.5–2.0 s plus the fall), not before and hardly after.
    assert poured[int(2.5 / F.FRAME_S)] > 0.8 * poured[-1]
    assert poured[-1] - poured[int(2.5 / F.FRAME_S)] < 3.0
    assert 25.0 < poured[-1] < 55.0  # 40 mg fell: the shipped model is within tens of percent


def test_more_audio_energy_gives_a_larger_estimate() -> None:
    est = StreamingEstimator(shipped_model_path())
    finals = [float(np.mean([_series(est, m, seed)[-1] for seed in (1, 2)])) for m in (0.0, 5.0, 20.0, 80.0)]
    assert np.all(np.diff(finals) > 0), finals
    # Four times the energy should read four times the mass; this net compresses it (about 2×, and a
    # faint 5 mg spread over 1.5 s reads ~20 mg: docs/audio.md, "what the shipped model gets wrong").
    assert finals[3] > 1.5 * finals[2] and finals[2] > 1.3 * finals[1], finals


def test_meter_in_blocks_equals_the_offline_series() -> None:
    audio = _clip(20.0, 1)
    est = StreamingEstimator(shipped_model_path())
    offline = est.series(F.network_input(F.log_spectrogram(audio)))
    meter = AudioMassMeter(StreamingEstimator(shipped_model_path()))
    meter.reset()
    got = [meter.push(audio[i : i + 640]) for i in range(0, len(audio), 640)]
    assert abs(got[-1] - offline[-1]) < 1e-4
    meter.reset()
    assert meter.push(np.zeros(100, np.float32)) == 0.0  # a new pour starts from zero
