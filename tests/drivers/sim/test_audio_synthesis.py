"""The simulated contact microphone: loudness follows mass flow, nothing falls → only the floor."""

from __future__ import annotations

import asyncio

import numpy as np

from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.protocols import Microphone
from powderbot.drivers.settings import SimMicrophoneSettings
from powderbot.drivers.sim import microphone as mic

FS = 25600
LIB = builtin_library()


def _power(material: str, flow_mg_s: float, noise: bool = False, seed: int = 0) -> float:
    m = LIB.get(material)
    events = [mic.ReleaseEvent(1.0, flow_mg_s * 1.0, 1.0)] if flow_mg_s > 0 else []
    x = mic.synthesise(m, 0.0, FS, FS, events, [], np.random.default_rng(seed), noise=noise)
    return float(np.mean(x.astype(np.float64) ** 2))


def test_energy_grows_with_mass_flow_about_linearly() -> None:
    for name in ("SiO2", "NaCl", "flour"):
        p = [_power(name, f) for f in (1.0, 10.0, 100.0)]
        assert p[0] < p[1] < p[2]
        # energy is linear in mass flow (impact energy ∝ mass): a decade of flow is ~10 dB
        assert 7.0 < 10 * np.log10(p[2] / p[1]) < 13.0


def test_silence_when_nothing_falls() -> None:
    assert _power("NaCl", 0.0) == 0.0
    floor = _power("NaCl", 0.0, noise=True)
    assert abs(10 * np.log10(floor / mic.ROOM_NOISE_RMS_FS**2)) < 1.0


def test_milligram_flows_are_faint() -> None:
    """1 mg/s sits at the floor (the calibration anchor), not tens of dB above it."""
    snr = 10 * np.log10(_power("NaCl", 1.0) / mic.ROOM_NOISE_RMS_FS**2)
    assert -6.0 < snr < 3.0


def test_agglomerates_ring_the_upper_modes_less() -> None:
    """Soft flour clumps have a long Hertz contact: less of their energy above 6 kHz than sand grains."""
    def high_share(name: str) -> float:
        x = mic.synthesise(LIB.get(name), 0.0, FS, FS, [mic.ReleaseEvent(1.0, 50.0, 1.0)], [],
                           np.random.default_rng(1), noise=False)
        spec = np.abs(np.fft.rfft(x)) ** 2
        f = np.fft.rfftfreq(len(x), 1 / FS)
        return float(spec[f > 6000].sum() / spec.sum())

    assert mic.contact_time_s(LIB.get("flour"), 0.03) > mic.contact_time_s(LIB.get("sugar"), 0.03)
    assert high_share("flour") < high_share("sugar")


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    async def sleep(self, seconds: float) -> None:
        self.t += max(0.0, seconds)

    def timeout(self, seconds: float) -> asyncio.Timeout:
        return asyncio.timeout(seconds)


class _Event:
    def __init__(self, kind: str, time_s: float, detail: dict[str, float | str]) -> None:
        self.kind, self.time_s, self.detail = kind, time_s, detail


class _World:
    def __init__(self) -> None:
        self.events: list[_Event] = []


def test_sim_microphone_hears_world_releases_into_the_vial_only() -> None:
    async def run() -> list[float]:
        clock = _Clock()
        world = _World()
        m = mic.SimMicrophone(clock, LIB.get("NaCl"), SimMicrophoneSettings(sample_rate_hz=FS))
        m.tap = mic.WorldEventTap(world, spread_s=0.3)
        assert isinstance(m, Microphone)
        await m.connect()
        powers = []
        for second in range(4):
            if second == 1:
                world.events.append(_Event("tilt", 1.3, {"released_mg": 20.0, "into": "vial"}))
            if second == 2:
                world.events.append(_Event("tilt", 2.3, {"released_mg": 20.0, "into": "spilled"}))
            block = await m.read(1.0)
            assert block.start_s == second and len(block.samples) == FS
            powers.append(float(np.mean(block.samples.astype(np.float64) ** 2)))
        return powers

    quiet, loud, spilled, after = asyncio.run(run())
    assert loud > 5 * quiet
    assert spilled < 2 * quiet and after < 2 * quiet
