"""Log-power spectrograms binned in frequency and time, as in the thesis (Clarke 2019, §3.3.2).

The thesis binned 0–12.5 kHz into 60 bands and 6.4 s into 80 frames (80 ms). The dispensing loop
needs an estimate at 20 Hz or better, so a frame here is one hop of 1024 samples at 25.6 kHz
(40 ms, 25 Hz) and the band edges are equal widths of 0–12.8 kHz (`N_BANDS` of them). The same
code runs offline on a whole clip and online on blocks (`StreamingSpectrogram`), frame for frame
identical, so models trained on clips see at runtime exactly what they were trained on.
"""

from __future__ import annotations

import numpy as np

SAMPLE_RATE_HZ = 25600
FRAME_SAMPLES = 1024  # 40 ms: the hop and the window (non-overlapping Hann frames)
FRAME_S = FRAME_SAMPLES / SAMPLE_RATE_HZ
N_BANDS = 32
MAX_FREQ_HZ = 12800.0
FLOOR_POWER = 1e-14  # below a 24-bit converter's floor: keeps log finite on digital silence
# Fixed affine scaling of dB to the network input (not learned, so the runtime cannot drift):
# the simulated room floor sits near −62 dB per band, flows of 100 mg/s near −40 dB, so the
# floor maps near 0.8 and loud frames to 3–4.
DB_OFFSET = 70.0
DB_SCALE = 10.0

_WINDOW = np.hanning(FRAME_SAMPLES).astype(np.float64)


def band_edges_bins(n_bands: int = N_BANDS, sample_rate_hz: int = SAMPLE_RATE_HZ) -> np.ndarray:
    """FFT bin index where each band starts (and the last one ends), equal widths up to MAX_FREQ_HZ."""
    n_bins = FRAME_SAMPLES // 2 + 1
    top = min(n_bins, int(round(MAX_FREQ_HZ / (sample_rate_hz / FRAME_SAMPLES))) + 1)
    return np.linspace(1, top, n_bands + 1).round().astype(np.int64)  # bin 0 (DC) is left out


def frame_power(frames: np.ndarray, n_bands: int = N_BANDS) -> np.ndarray:
    """Mean power per band of each frame (rows: frames of FRAME_SAMPLES samples)."""
    spectrum = np.fft.rfft(frames * _WINDOW, axis=-1)
    power = (spectrum.real**2 + spectrum.imag**2) / (FRAME_SAMPLES * np.sum(_WINDOW**2) / FRAME_SAMPLES)
    edges = band_edges_bins(n_bands)
    sums = np.add.reduceat(power, edges[:-1], axis=-1)[..., :n_bands]
    widths = np.diff(edges)
    return sums / widths


def log_spectrogram(samples: np.ndarray, n_bands: int = N_BANDS) -> np.ndarray:
    """dB power of each complete frame and band: shape (n_frames, n_bands), time first."""
    n_frames = len(samples) // FRAME_SAMPLES
    frames = np.asarray(samples[: n_frames * FRAME_SAMPLES], dtype=np.float64).reshape(n_frames, FRAME_SAMPLES)
    out: np.ndarray = 10.0 * np.log10(frame_power(frames, n_bands) + FLOOR_POWER)
    return out


def network_input(spectrogram_db: np.ndarray) -> np.ndarray:
    """The models' input scaling of a dB spectrogram (float32)."""
    out: np.ndarray = ((spectrogram_db + DB_OFFSET) / DB_SCALE).astype(np.float32)
    return out


def linear_power(network_x: np.ndarray) -> np.ndarray:
    """Back from network input to linear band power (for the summed-energy baseline)."""
    out: np.ndarray = np.power(10.0, (network_x * DB_SCALE - DB_OFFSET) / 10.0)
    return out


class StreamingSpectrogram:
    """Accepts audio blocks of any length, returns the spectrogram frames they complete."""

    def __init__(self, n_bands: int = N_BANDS) -> None:
        self.n_bands = n_bands
        self._pending = np.zeros(0, dtype=np.float64)

    def reset(self) -> None:
        self._pending = np.zeros(0, dtype=np.float64)

    def push(self, samples: np.ndarray) -> np.ndarray:
        """Frames (n, n_bands) in dB completed by these samples; n may be 0."""
        data = np.concatenate([self._pending, np.asarray(samples, dtype=np.float64)])
        n_frames = len(data) // FRAME_SAMPLES
        self._pending = data[n_frames * FRAME_SAMPLES :]
        if n_frames == 0:
            return np.zeros((0, self.n_bands))
        return log_spectrogram(data[: n_frames * FRAME_SAMPLES], self.n_bands)
