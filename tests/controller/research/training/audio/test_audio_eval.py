"""`powderbot audio eval --curve-size`: the learning curve's points reach the protocol, and a point
larger than the training set is said, not silently dropped (ridge only: no torch needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from powderbot.controller.cli.main import main
from powderbot.controller.research.training.audio import evaluate
from powderbot.controller.research.training.audio.dataset import AudioDataset
from powderbot.controller.research.training.audio.train import TrainConfig
from powderbot.models.audio import features as F


def _dataset(n_per_powder: int = 40, frames: int = 6, powders: int = 2) -> AudioDataset:
    """Powders whose summed band energy is the mass: the summed ridge can learn it."""
    rng = np.random.default_rng(0)
    n = powders * n_per_powder
    mass = rng.uniform(0.0, 20.0, n).astype(np.float32)
    x = rng.normal(0.0, 0.01, (n, frames, F.N_BANDS)).astype(np.float32)
    x[:, :, 0] += mass[:, None] / frames
    cum = np.cumsum(np.repeat(mass[:, None] / frames, frames, axis=1), axis=1)
    material = np.repeat(np.arange(powders, dtype=np.int16), n_per_powder)
    kind = np.array(["pour", "step"] * (n // 2))
    return AudioDataset(x, mass, cum, material, kind, [f"p{i}" for i in range(powders)])


def test_learning_curve_runs_each_size_and_notes_one_beyond_the_training_set() -> None:
    ds = _dataset()
    report = evaluate.Report()
    logged: list[str] = []
    evaluate.learning_curve(ds, ("sum_ridge",), TrainConfig(seed=0), report, logged.append, (10, 56, 57))
    # 70 % of 40 clips per powder = 28 per powder, 56 in all: 57 is one too many, 56 would fit
    assert sorted(report.learning_curve, key=int) == ["10", "56"]
    assert all(np.isfinite(v["sum_ridge"]) for v in report.learning_curve.values())
    assert report.notes == ["learning curve n=57 skipped: the training set has only 56 clips"]
    assert report.notes[0] in logged


def test_curve_size_reaches_the_protocol_sorted_and_deduplicated(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = tmp_path / "d.npz"
    np.savez(data, x=np.zeros((1, 1, 1)), mass_mg=np.zeros(1), cum_mg=np.zeros((1, 1)),
             material=np.zeros(1, np.int16), kind=np.array(["pour"]), material_names=np.array(["a"]))
    seen: dict[str, Any] = {}

    def fake_run_all(*args: Any, **kwargs: Any) -> Any:
        seen.update(kwargs)
        raise KeyboardInterrupt  # stop before training and writing anything

    monkeypatch.setattr(evaluate, "run_all", fake_run_all)
    argv = ["audio", "eval", "--data", str(data), "--heldout", str(tmp_path / "none.npz"),
            "--out-dir", str(tmp_path / "out"), "--protocol", "curve"]
    main([*argv, "--curve-size", "1960", "--curve-size", "125", "--curve-size", "1960"])
    assert seen["sizes"] == (125, 1960)
    assert seen["protocols"] == ("all", "curve")
    main(argv)
    assert seen["sizes"] == evaluate.CURVE_SIZES


@pytest.mark.parametrize("bad", ["0", "-5", "many"])
def test_curve_size_must_be_a_positive_integer(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["audio", "eval", "--curve-size", bad]) == 2  # bad usage: exit 2, one line
    err = capsys.readouterr().err
    assert "--curve-size" in err and bad in err


def test_leave_one_level_out_folds_hold_out_disjoint_mass_ranges_with_a_baseline() -> None:
    ds = _dataset(n_per_powder=100, powders=1)  # folds are per-powder percentiles: one powder
    report = evaluate.Report()
    evaluate.leave_one_level_out(ds, ("sum_ridge",), TrainConfig(seed=0), report, lambda _: None)
    rows = report.leave_one_level_out_folds
    assert len(rows) == 5
    nonempty = int((ds.mass_mg > evaluate.EMPTY_MG).sum())
    assert sum(r["clips"] for r in rows) == nonempty  # every non-empty clip is tested exactly once
    for lower, upper in zip(rows, rows[1:], strict=False):
        assert lower["max_mg"] <= upper["min_mg"]  # fold k+1 holds out heavier clips than fold k
    # the extremes are extrapolation: the training mean is far off there, close in the middle fold
    assert rows[-1]["mean_of_training"] > 3 * rows[2]["mean_of_training"]
    assert rows[0]["mean_of_training"] > 3 * rows[2]["mean_of_training"]
    assert report.leave_one_level_out["sum_ridge"] == pytest.approx(np.mean([r["sum_ridge"] for r in rows]))
    assert report.baseline_rmse_mg["lolo_mean_of_training"] == pytest.approx(
        np.mean([r["mean_of_training"] for r in rows])
    )
