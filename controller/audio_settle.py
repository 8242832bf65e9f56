"""What the microphone heard fall during one dispense step (issue 17), for the settle to act on.

At the end of every settle the listener flushes the microphone and resets the estimator, so the
audio it reads after the next step covers exactly that step's incline and shake, plus `listen_s`
for the fall and the ringing, and the estimate starts from the state the model was trained from.
(The shipped SumGRU, run on after seconds of silence, hardly hears a later flow: 10 mg of NaCl
read as 1.9 mg, docs/audio.md.) The step's estimate includes the model's warm-up reading on
silence (about 1.9 mg for a 1 s step), which `nothing_fell_mg` must exceed. After a pause (the
episode's first step, a failing microphone) the listener says None: the balance settles alone.
"""

from __future__ import annotations

from pathlib import Path

import structlog

from powderbot.controller.lab.config import AudioSettleConfig
from powderbot.drivers.errors import DeviceError
from powderbot.drivers.protocols import Clock, Microphone
from powderbot.models.audio import features as F
from powderbot.models.audio.runtime import AudioMassMeter, StreamingEstimator, shipped_model_path

log = structlog.get_logger("powderbot.audio")
BUILTIN = "builtin:"


def model_path(spec: str, lab_dir: Path | None = None) -> Path:
    """`builtin:NAME` (shipped in powderbot.models) or a path, relative to the lab file's folder."""
    if spec.startswith(BUILTIN):
        return shipped_model_path(spec[len(BUILTIN) :])
    path = Path(spec)
    return path if path.is_absolute() or lab_dir is None else lab_dir / path


class StepListener:
    """Reads the microphone between settles and says how much it heard fall since the last one."""

    def __init__(self, microphone: Microphone, estimator: StreamingEstimator, config: AudioSettleConfig,
                 clock: Clock) -> None:
        self.microphone = microphone
        self.meter = AudioMassMeter(estimator)
        self.config = config
        self.clock = clock
        self.aligned = False  # the cursor is where the last settle ended
        self._cursor_s = 0.0  # end of the audio read so far (the microphone's clock)

    @classmethod
    def for_model(cls, microphone: Microphone, config: AudioSettleConfig, clock: Clock,
                  lab_dir: Path | None = None) -> StepListener:
        """A listener running `config.model` (AudioModelError names a file it cannot run)."""
        return cls(microphone, StreamingEstimator(model_path(config.model, lab_dir)), config, clock)

    async def heard_mg(self) -> float | None:
        """Mass heard since the last `caught_up`, listening `listen_s` past now; None if not aligned."""
        if not self.aligned:
            return None
        if not await self._read_until(self.clock.now() + self.config.listen_s):
            return None
        return self.meter.estimator.estimate_mg

    async def caught_up(self) -> None:
        """The settle is over: the next step's audio starts here, heard by a fresh estimator."""
        try:
            await self.microphone.flush()
        except DeviceError as exc:
            log.warning("audio_unavailable", device=self.microphone.name, error=str(exc))
            self.aligned = False
            return
        self.meter.reset()
        self._cursor_s = self.clock.now()
        self.aligned = True

    def pause(self) -> None:
        """The audio since the last settle is not one step's (a new episode): this step is not heard."""
        self.aligned = False

    async def _read_until(self, end_s: float) -> bool:
        """Whole frames up to `end_s`; False (and no longer aligned) when the microphone fails."""
        missing = end_s - self._cursor_s
        frames = int(missing / F.FRAME_S + 1e-9)
        if frames <= 0:
            return True
        try:
            block = await self.microphone.read(frames * F.FRAME_S)
        except DeviceError as exc:
            log.warning("audio_unavailable", device=self.microphone.name, error=str(exc))
            self.aligned = False
            return False
        self.meter.push(block.samples)
        self._cursor_s = block.start_s + block.duration_s
        return True
