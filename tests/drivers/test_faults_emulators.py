"""Issue 19: `powderbot emulate balance|gripper` take the same fault options as the lab file."""

from __future__ import annotations

import pytest

from powderbot.controller.cli.main import main
from powderbot.drivers.balances.emulator import BalanceEmulator
from powderbot.drivers.faults import FaultsConfig
from powderbot.drivers.robotiq.emulator import RobotiqEmulator


def _printed(emulator: BalanceEmulator, lines: int = 5) -> list[bytes]:
    out: list[bytes] = []
    emulator._writers.append(out.append)
    for _ in range(lines):
        emulator._emit(emulator._sbi_line())
    return out


def test_a_nan_balance_prints_nan_and_a_silent_one_prints_nothing() -> None:
    assert all(b"NaN" in line for line in _printed(BalanceEmulator("sbi", faults=FaultsConfig(scale_nan=1.0))))
    assert _printed(BalanceEmulator("sbi", faults=FaultsConfig(scale_silent=1.0))) == []


def test_a_glitching_balance_adds_the_glitch_and_an_unsettled_one_never_settles() -> None:
    emulator = BalanceEmulator("sbi", mass_mg=10.0, faults=FaultsConfig(scale_glitch=1.0, glitch_mg=1000.0))
    assert emulator.net_mg == 10.0
    _printed(emulator, 1)
    assert emulator.net_mg == pytest.approx(1010.0)
    unsettled = BalanceEmulator("sbi", settle_s=0.0, faults=FaultsConfig(scale_unsettled=1.0))
    _printed(unsettled, 1)
    assert not unsettled.is_stable()


def test_the_fault_rolls_are_seeded() -> None:
    def run(seed: int) -> list[bytes]:
        return _printed(BalanceEmulator("sbi", faults=FaultsConfig(seed=seed, scale_garbled=0.5)), 20)

    assert run(3) == run(3) and run(3) != run(4)


def test_the_gripper_emulator_raises_an_injected_fault_on_a_command() -> None:
    emulator = RobotiqEmulator(faults=FaultsConfig(gripper_fault=1.0))
    emulator._write(0x03E8, [0x0100])  # rACT: the activation itself is what faults
    assert emulator._g.flt == 0x0E


def test_the_emulate_commands_refuse_an_unknown_fault_kind(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["emulate", "balance", "--protocol", "sbi", "--faults", "scale_melts=1"]) == 2
    assert main(["emulate", "gripper", "--faults", "gripper_fault=7"]) == 2
    assert "unknown fault kind 'scale_melts'" in capsys.readouterr().err
