"""Plots: a job's mass against time (GET /jobs/{id}/plot.png, `powderbot plot`), and the two figure
defects of issue 21 — end_to_end.png's ±sd bars below 0 mg, grid.png's unexplained band and line."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import matplotlib.image
import numpy as np
import pytest
from matplotlib.figure import Figure

from powderbot.controller.plots import clipped_sd
from powderbot.controller.research.experiments.end_to_end import plot_end_to_end
from powderbot.controller.research.experiments.grid import SWEEPS, plot_grid
from powderbot.controller.research.experiments.threshold import MIN_MASS_MG
from powderbot.controller.service.job_plot import mass_trace, plot_png

EVENTS = [
    {"kind": "transition", "data": {"state": "execute_dispense"}},
    {"kind": "scale_reading", "data": {"mass_mg": 0.02, "stable": True, "why": "tare"}},
    {"kind": "dispense_step", "data": {"reading_mg": 4.0, "error_mg": -11.0, "duration_s": 1.5}},
    {"kind": "fill_sample", "data": {"p_fill": 40.0}},
    {"kind": "dispense_step", "data": {"reading_mg": 9.5, "error_mg": -5.5, "duration_s": 2.0}},
    {"kind": "dispense_step", "data": {"reading_mg": 15.2, "error_mg": 0.2, "duration_s": 0.5}},
]


def test_mass_trace_is_the_tare_then_each_step_at_its_cumulative_robot_time() -> None:
    assert mass_trace(EVENTS) == [(0.0, 0.02), (1.5, 4.0), (3.5, 9.5), (4.0, 15.2)]
    assert mass_trace([]) == []


def test_job_plot_is_a_real_png_with_the_trace() -> None:
    job = {"id": "abc", "request": {"material": "flour", "target_mg": 15.0}, "outcome": "ok",
           "result": {"tolerance_mg": 1.0}}
    png = plot_png(job, EVENTS)
    pixels = matplotlib.image.imread(io.BytesIO(png), format="png")
    assert png.startswith(b"\x89PNG") and pixels.shape[1] > 500
    colours = np.unique((pixels[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 20
    empty = plot_png(job, [])
    assert empty.startswith(b"\x89PNG") and empty != png


def test_clipped_sd_stops_the_lower_bar_at_zero_and_keeps_the_upper() -> None:
    lower, upper = clipped_sd([0.5, 3.0, 0.0], [2.0, 1.0, 0.4])
    assert lower == [0.5, 1.0, 0.0] and upper == [2.0, 1.0, 0.4]


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> list[Figure]:
    """Every figure saved while the test runs (the plot functions close theirs)."""
    saved: list[Figure] = []
    original = Figure.savefig

    def keep(self: Figure, *args: Any, **kwargs: Any) -> None:
        saved.append(self)
        original(self, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    return saved


def test_end_to_end_sd_bars_never_go_below_zero_and_the_caption_says_so(
    figures: list[Figure], tmp_path: Path
) -> None:
    cells = [
        {"target_mg": 15.0, "mode": mode, "powder": powder, "mae_mg": mae, "sd_mg": sd, "paper_mae_mg": 0.5}
        for mode in ("baseline", "adaptive-dual")
        for powder, mae, sd in (("flour", 0.3, 1.2), ("NaCl", 2.0, 0.5))
    ]
    plot_end_to_end(cells, tmp_path / "end_to_end.png")
    (fig,) = figures
    (ax,) = fig.axes
    lows = []
    for container in ax.containers:
        errorbar = getattr(container, "errorbar", None)  # only an ErrorbarContainer has one
        if errorbar is not None:
            for collection in errorbar.lines[2]:
                lows += [min(seg[0][1], seg[1][1]) for seg in collection.get_segments()]
    assert len(lows) == 4 and min(lows) >= 0.0
    assert max(lows) == pytest.approx(1.5)  # 2.0 − 0.5: an unclipped bar keeps its lower arm
    assert "clipped at 0 mg" in ax.get_title() and ax.get_ylim()[0] >= 0.0


def test_grid_figure_explains_its_band_and_threshold_line_in_the_legend(
    figures: list[Figure], tmp_path: Path
) -> None:
    rows = [
        {"powder": powder, "parameter": parameter, parameter: value, "mass_mg": 10.0 + i}
        for powder in ("flour", "NaCl")
        for parameter, values in SWEEPS.items()
        for value in values
        for i in range(2)
    ]
    rows = [{**{p: v[0] for p, v in SWEEPS.items()}, **r} for r in rows]
    plot_grid(rows, tmp_path / "grid.png")
    (fig,) = figures
    legend = fig.axes[-1].get_legend()
    assert legend is not None
    texts = [t.get_text() for t in legend.get_texts()]
    assert any(f"≥ {MIN_MASS_MG:g} mg" in t for t in texts) and any("lower edge" in t for t in texts)
    assert {"flour", "NaCl"} <= set(texts)


BATCH_EVENTS = [
    {"kind": "job_started", "data": {"target_mg": 10.0, "tolerance_mg": 1.0}},
    {"kind": "scale_reading", "data": {"mass_mg": 0.0, "stable": True, "why": "tare"}},
    {"kind": "dispense_step", "data": {"reading_mg": 9.8, "duration_s": 2.0}},
    {"kind": "job_started", "data": {"target_mg": 20.0, "tolerance_mg": 2.0, "vial": 1}},
    {"kind": "scale_reading", "data": {"mass_mg": 0.1, "stable": True, "why": "tare"}},
    {"kind": "dispense_step", "data": {"reading_mg": 12.0, "duration_s": 1.0}},
    {"kind": "dispense_step", "data": {"reading_mg": 19.5, "duration_s": 1.0}},
]


def test_a_batch_has_one_trace_and_target_per_vial_on_one_time_axis(figures: list[Figure]) -> None:
    from powderbot.controller.service.job_plot import vial_traces

    first, second = vial_traces(BATCH_EVENTS, 30.0, None)
    assert (first.vial, first.target_mg, first.tolerance_mg, first.points) == (0, 10.0, 1.0, [(0.0, 0.0), (2.0, 9.8)])
    assert (second.vial, second.target_mg, second.tolerance_mg) == (1, 20.0, 2.0)
    assert second.points == [(2.0, 0.1), (3.0, 12.0), (4.0, 19.5)]  # after the first vial, from its own tare
    job = {"id": "b1", "status": "done", "outcome": "ok", "request": {"material": "flour", "target_mg": 30.0}}
    plot_png(job, BATCH_EVENTS)
    (fig,) = figures
    (ax,) = fig.axes
    legend = ax.get_legend()
    assert legend is not None
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels == ["vial 1: target 10 mg", "vial 2: target 20 mg"]  # no summed 30 mg target
    targets = sorted({float(seg[0][1]) for coll in ax.collections for seg in getattr(coll, "get_segments", list)()})
    assert targets == [10.0, 20.0]
    assert "2 vials" in ax.get_title()


@pytest.mark.parametrize(
    "status, words", [("cancelled", "cancelled before it started"), ("queued", "no balance readings yet"),
                      ("failed", "failed before anything was weighed")],
)
def test_an_empty_plot_says_why_by_the_jobs_status(status: str, words: str, figures: list[Figure]) -> None:
    plot_png({"id": "c1", "status": status, "request": {"material": "flour", "target_mg": 15.0}}, [])
    (fig,) = figures
    texts = [t.get_text() for t in fig.axes[0].texts]
    assert any(words in t for t in texts), texts
