"""Run the audio mass estimators at runtime: onnxruntime and numpy only, one frame at a time.

`StreamingEstimator` carries a recurrent model's state (and a summing model's running total)
between frames, so each 40 ms frame costs one small matrix product: far above the 20 Hz the
dispensing loop needs. `AudioMassMeter` glues it to a microphone's blocks via the streaming
spectrogram. The CNN and ridge models see a whole clip; at runtime they are re-run on the clip so
far, padded with the last frame's floor (they were not designed for streaming; the thesis used
them offline).
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import onnxruntime as ort

from powderbot.drivers.errors import PowderbotError
from powderbot.models.audio import features as F

HIDDEN_STATE = 64  # width of the recurrent state in the exported step models
SHIPPED_MODEL = "audio_sumgru.onnx"  # in powderbot.models (package data), under 1 MB, from `powderbot audio train`


class AudioModelError(PowderbotError):
    """The file is not an audio estimator this runtime can run."""


def shipped_model_path(name: str = SHIPPED_MODEL) -> Path:
    """A small trained SumGRU shipped with the package (for tests and the simulated lab)."""
    return Path(str(resources.files("powderbot.models").joinpath(name)))


def _session(path: Path) -> ort.InferenceSession:
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own Fail/InvalidGraph types
        raise AudioModelError(f"{path}: cannot load: {exc}") from exc


FEATURE_METADATA = {
    "audio.sample_rate_hz": float(F.SAMPLE_RATE_HZ),
    "audio.frame_s": F.FRAME_S,
    "audio.n_bands": float(F.N_BANDS),
    "audio.db_offset": F.DB_OFFSET,
    "audio.db_scale": F.DB_SCALE,
}


def check_feature_metadata(path: Path, meta: dict[str, str]) -> None:
    """The model must have been trained on the features this runtime computes (rate, frame, dB scaling)."""
    for key, expected in FEATURE_METADATA.items():
        if key not in meta:
            raise AudioModelError(f"{path}: no {key} in the model's metadata (re-export with `powderbot audio train`)")
        if abs(float(meta[key]) - expected) > 1e-9 * max(1.0, abs(expected)):
            raise AudioModelError(f"{path}: trained with {key} = {meta[key]}, the runtime computes {expected}")


class StreamingEstimator:
    """A one-frame ONNX step model: frame (1, bands), h, c, total → mass_mg and the next state."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.session = _session(self.path)
        names = [i.name for i in self.session.get_inputs()]
        if names != ["frame", "h", "c", "total"]:
            raise AudioModelError(f"{path}: inputs {names}, expected ['frame', 'h', 'c', 'total'] (a step model)")
        meta = self.session.get_modelmeta().custom_metadata_map
        self.metadata = dict(meta)
        self.model = meta.get("audio.model", "?")
        self.n_bands = int(self.session.get_inputs()[0].shape[1])
        if self.n_bands != F.N_BANDS:
            raise AudioModelError(f"{path}: {self.n_bands} bands, the features give {F.N_BANDS}")
        check_feature_metadata(path, meta)
        # The net's mass unit (mg) inside the graph, recorded for provenance; outputs are already mg.
        self.mass_scale_mg = float(meta.get("audio.mass_scale_mg", "nan"))
        self.reset()

    def reset(self) -> None:
        """Start a new pour: zero state, zero total."""
        self._h = np.zeros((1, HIDDEN_STATE), np.float32)
        self._c = np.zeros((1, HIDDEN_STATE), np.float32)
        self._total = np.zeros(1, np.float32)
        self.estimate_mg = 0.0

    def step(self, frame_x: np.ndarray) -> float:
        """Feed one frame in network-input scaling; return the estimate of the mass poured so far."""
        feed = {"frame": np.asarray(frame_x, np.float32).reshape(1, -1), "h": self._h, "c": self._c,
                "total": self._total}
        mass, self._h, self._c, self._total = self.session.run(None, feed)
        self.estimate_mg = float(mass[0])
        return self.estimate_mg

    def series(self, x: np.ndarray) -> np.ndarray:
        """The estimate after every frame of one clip (T, bands) → (T,), from a fresh state."""
        self.reset()
        return np.array([self.step(frame) for frame in x])


class RidgeEstimator:
    """Ridge regression on the flattened spectrogram, or on summed band energy (thesis §3.3.3)."""

    def __init__(self, weights: np.ndarray, bias: float, mean: np.ndarray, summed: bool) -> None:
        self.weights, self.bias, self.mean, self.summed = weights, bias, mean, summed

    @staticmethod
    def features(x: np.ndarray, summed: bool) -> np.ndarray:
        """(N, T, B) → flattened log spectrogram, or band energy summed over time (floor-relative)."""
        if summed:
            out: np.ndarray = F.linear_power(x).sum(axis=1) * 1e6
            return out
        return x.reshape(len(x), -1)

    @classmethod
    def fit(cls, x: np.ndarray, y: np.ndarray, lam: float, summed: bool) -> RidgeEstimator:
        phi = cls.features(x, summed).astype(np.float64)
        mean = phi.mean(axis=0)
        a = phi - mean
        if a.shape[1] > a.shape[0]:  # dual form: n × n instead of d × d
            alpha = np.linalg.solve(a @ a.T + lam * np.eye(len(a)), y - y.mean())
            w = a.T @ alpha
        else:
            w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y - y.mean()))
        return cls(w, float(y.mean()), mean, summed)

    def predict(self, x: np.ndarray) -> np.ndarray:
        out: np.ndarray = (self.features(x, self.summed) - self.mean) @ self.weights + self.bias
        return out

    def series(self, clip: np.ndarray) -> np.ndarray:
        """The estimate on the clip so far, the rest padded with the clip's quietest frame."""
        pad = clip[np.argmin(clip.mean(axis=1))]
        padded = np.repeat(pad[None], len(clip), axis=0)
        out = np.empty(len(clip))
        for t in range(len(clip)):
            padded[t] = clip[t]
            out[t] = self.predict(padded[None])[0]
        return out

    def save(self, path: Path) -> None:
        np.savez(path, weights=self.weights, bias=self.bias, mean=self.mean, summed=self.summed)

    @classmethod
    def load(cls, path: Path) -> RidgeEstimator:
        d = np.load(path)
        return cls(d["weights"], float(d["bias"]), d["mean"], bool(d["summed"]))


class AudioMassMeter:
    """Microphone blocks in, mass estimate out: streaming spectrogram + a streaming estimator."""

    def __init__(self, estimator: StreamingEstimator) -> None:
        self.estimator = estimator
        self.spectrogram = StreamingSpectrogramAdapter()

    def reset(self) -> None:
        self.estimator.reset()
        self.spectrogram.reset()

    def push(self, samples: np.ndarray) -> float:
        """Feed audio (SAMPLE_RATE_HZ); return the current estimate (mg poured since reset)."""
        for frame in self.spectrogram.push(samples):
            self.estimator.step(frame)
        return self.estimator.estimate_mg


class StreamingSpectrogramAdapter(F.StreamingSpectrogram):
    """Streaming spectrogram frames already scaled as network input."""

    def push(self, samples: np.ndarray) -> np.ndarray:
        return F.network_input(super().push(samples))
