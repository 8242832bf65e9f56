"""A contact microphone on an audio interface, read through sounddevice (PortAudio).

sounddevice is imported only in `connect`, so the rest of powderbot runs without PortAudio
(extra `audio`). PortAudio calls back from its own thread with blocks of samples; the callback
only copies them into a bounded buffer, and `read` assembles exactly the requested duration in
order, so no sample is lost or repeated between the controller's reads.
"""

from __future__ import annotations

import asyncio
import importlib
import threading
from collections import deque
from typing import Any

import numpy as np

from powderbot.drivers.errors import DeviceFault, DeviceNotConnected, DeviceTimeout
from powderbot.drivers.protocols import AudioBlock, Clock
from powderbot.drivers.settings import SoundDeviceMicrophoneSettings


def gain_factor(gain_db: float) -> float:
    """Amplitude factor of a gain in dB (20·log10)."""
    return float(10.0 ** (gain_db / 20.0))


class SoundDeviceMicrophone:
    """Streams one input channel; `read` waits (on the lab clock) until enough audio has arrived."""

    def __init__(self, settings: SoundDeviceMicrophoneSettings, clock: Clock, name: str = "contact microphone") -> None:
        self.settings = settings
        self.clock = clock
        self.name = name
        self.sample_rate_hz = settings.sample_rate_hz
        self._gain = gain_factor(settings.gain_db)
        self._blocks: deque[np.ndarray] = deque()
        self._buffered = 0
        self._max_buffered = int(settings.buffer_s * settings.sample_rate_hz)
        self._lock = threading.Lock()
        self._stream: Any = None
        self._start_s = 0.0
        self._delivered = 0  # samples handed out so far (timestamps follow from this count)
        self._dropped = 0
        self._status_error: str | None = None

    async def connect(self) -> None:
        try:
            # lazy: PortAudio is only needed with a real microphone (extra `audio`)
            sd: Any = importlib.import_module("sounddevice")
        except (ImportError, OSError) as exc:
            raise DeviceFault(self.name, f"sounddevice/PortAudio unavailable ({exc}); pip install '.[audio]'") from exc
        channels = self.settings.channel + 1
        try:
            self._stream = sd.InputStream(
                device=self.settings.device,
                samplerate=self.settings.sample_rate_hz,
                channels=channels,
                dtype="float32",
                blocksize=self.settings.block_size,
                callback=self._callback,
            )
            self._stream.start()
        except Exception as exc:  # PortAudioError and ValueError for a bad device/rate
            raise DeviceFault(self.name, f"cannot open input {self.settings.device!r}: {exc}") from exc
        self._start_s = self.clock.now()
        self._delivered = 0

    def _callback(self, indata: np.ndarray, frames: int, time: Any, status: Any) -> None:
        """PortAudio's thread: copy the channel, drop the oldest audio if the reader fell far behind."""
        block = np.array(indata[:, self.settings.channel], dtype=np.float32) * self._gain
        with self._lock:
            if status and status.input_overflow:
                self._status_error = "input overflow: PortAudio lost samples"
            self._blocks.append(block)
            self._buffered += len(block)
            while self._buffered > self._max_buffered and self._blocks:
                old = self._blocks.popleft()
                self._buffered -= len(old)
                self._dropped += len(old)

    def _take(self, n: int) -> np.ndarray | None:
        with self._lock:
            if self._status_error is not None or self._dropped:
                reason = self._status_error or f"{self._dropped} samples dropped (read too late)"
                self._status_error, self._dropped = None, 0
                raise DeviceFault(self.name, reason)
            if self._buffered < n:
                return None
            parts, need = [], n
            while need:
                block = self._blocks.popleft()
                if len(block) > need:
                    parts.append(block[:need])
                    self._blocks.appendleft(block[need:])
                    need = 0
                else:
                    parts.append(block)
                    need -= len(block)
            self._buffered -= n
            return np.concatenate(parts)

    async def read(self, duration_s: float, timeout_s: float = 1.0) -> AudioBlock:
        if self._stream is None:
            raise DeviceNotConnected(self.name, "connect() first")
        n = max(1, round(duration_s * self.sample_rate_hz))
        deadline = self.clock.now() + duration_s + timeout_s
        while (samples := self._take(n)) is None:
            if self.clock.now() > deadline:
                raise DeviceTimeout(self.name, f"no audio for {timeout_s:.1f} s beyond the {duration_s:.3f} s asked")
            await asyncio.sleep(min(0.005, duration_s / 4))
        start = self._start_s + self._delivered / self.sample_rate_hz
        self._delivered += n
        return AudioBlock(start, self.sample_rate_hz, samples)

    async def flush(self) -> None:
        """Drop what is buffered (and forget samples dropped while nobody read): the next read starts now."""
        if self._stream is None:
            raise DeviceNotConnected(self.name, "connect() first")
        with self._lock:
            self._delivered += self._buffered + self._dropped  # timestamps still count every sample
            self._blocks.clear()
            self._buffered = 0
            self._dropped = 0
            self._status_error = None

    async def close(self) -> None:
        if self._stream is not None:
            self._stream.stop()
            self._stream.close()
            self._stream = None
