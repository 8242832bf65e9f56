"""Spectrogram features: shape, where a tone lands, and streaming equal to offline."""

from __future__ import annotations

import numpy as np

from powderbot.models.audio import features as F


def test_shape_and_tone_band() -> None:
    t = np.arange(F.SAMPLE_RATE_HZ * 2) / F.SAMPLE_RATE_HZ
    x = 0.1 * np.sin(2 * np.pi * 3000.0 * t)
    s = F.log_spectrogram(x)
    assert s.shape == (50, F.N_BANDS)
    band = int(3000.0 // (F.MAX_FREQ_HZ / F.N_BANDS))
    assert np.all(np.argmax(s, axis=1) == band)
    assert s[:, band].min() > s[:, (band + 8) % F.N_BANDS].max() + 30


def test_power_doubles_by_3db_and_silence_is_finite() -> None:
    rng = np.random.default_rng(0)
    x = rng.standard_normal(F.FRAME_SAMPLES * 40) * 1e-3
    a, b = F.log_spectrogram(x), F.log_spectrogram(np.sqrt(2) * x)
    assert abs(float(np.mean(b - a)) - 3.01) < 0.05
    assert np.all(np.isfinite(F.log_spectrogram(np.zeros(F.FRAME_SAMPLES * 3))))


def test_streaming_equals_offline_for_any_block_sizes() -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal(F.FRAME_SAMPLES * 12 + 300)
    stream = F.StreamingSpectrogram()
    frames, i = [], 0
    for size in rng.integers(1, 3000, size=100):
        frames.append(stream.push(x[i : i + size]))
        i += int(size)
        if i >= len(x):
            break
    np.testing.assert_allclose(np.concatenate(frames), F.log_spectrogram(x), atol=1e-9)
