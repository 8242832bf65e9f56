"""Fixtures of the controller's tests: a cell of fake devices on simulated time (tests/controller/cell.py)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest

from powderbot.controller import controller as controller_module
from powderbot.controller.controller import DispensePolicy, WeighingController
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.policies import load_policy
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.testing import FakeBench
from tests.controller.cell import LAB, Cell, RecordingBus, ScriptedFills, ScriptedPolicy


@pytest.fixture(scope="module")
def policy(lab: LabConfig) -> DispensePolicy:
    """The lab file's dispensing policy, loaded once a module (each module says which `lab`)."""
    return load_policy(lab.dispense.policy_model)


@pytest.fixture
def make_cell(monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[..., Cell]]:
    """Makes a controller on a bench of fakes whose fill readings are scripted (the FillSampler patched)."""

    def make(
        lab: LabConfig = LAB,
        fills: list[float] | None = None,
        pour_mg: float | list[float] = 5.0,
        scoop_mg: float = 1000.0,
        policy: ScriptedPolicy | None = None,
        **controller_kw: Any,
    ) -> Cell:
        bench = FakeBench(lab.locations.home.pose(), pour_mg, scoop_mg)
        script = ScriptedFills(fills or [22.0])
        monkeypatch.setattr(controller_module, "FillSampler", script)
        devices = bench.devices(LoopClock())
        bus = RecordingBus()
        policy = policy or ScriptedPolicy()
        controller = WeighingController(lab, devices, policy, bus, **controller_kw)
        return Cell(controller, bench, bus, policy, script)

    yield make
