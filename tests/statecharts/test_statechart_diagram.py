"""Diagrams come from the declaration: mermaid text, transitions' graphviz, highlighting, the CLI."""

from __future__ import annotations

from pathlib import Path

import pytest

from powderbot.controller.cli.exit_codes import EXIT_USAGE
from powderbot.controller.cli.main import main
from powderbot.statecharts.diagram import graphviz_graph, mermaid, path_edges, render
from powderbot.statecharts.weighing import WEIGHING

REPLAY = [
    "off",
    "idle",
    "execute_loadContainer",
    "execute_graspTool",
    "execute_scoopLoop_scoop",
    "execute_scoopLoop_measure",
    "execute_scoopLoop_scoop",
    "execute_scoopLoop_measure",
    "execute_transfer",
    "execute_dispense_prepare",
    "execute_dispense_step",
    "retreat",
]


def test_mermaid_is_deterministic_and_labels_guards() -> None:
    text = mermaid()
    assert text == mermaid()
    assert text.startswith("---\ntitle: powderbot weighing\n---\nstateDiagram-v2\n")
    assert "state execute_scoopLoop {" in text  # nested
    assert (
        "execute_scoopLoop_measure --> execute_scoopLoop_scoop: measured [is_under_scoop] / raise_aggression"
        in text
    )
    assert "execute_dispense_settle --> execute_dispense_step: settled [!is_dispense_finished]" in text
    assert "retreat --> held: retreated [else]" in text
    assert "classDef" not in text  # no highlighting unless asked


def test_mermaid_highlights_nested_active_state_and_path() -> None:
    text = mermaid(active="retreat", path=REPLAY)
    assert "  class retreat active\n" in text
    visited = text.split("  class ")[1].split(" visited")[0].split(",")
    assert "execute_dispense_step" in visited and "retreat" not in visited
    assert len(visited) == len(set(visited))


def test_path_edges_follow_declared_transitions() -> None:
    edges = path_edges(WEIGHING, REPLAY)
    assert [e.trigger for e in edges][-3:] == ["transferred", "prepared", "abort"]
    assert edges[1].dest == "execute"  # start enters execute, arriving at its first child
    with pytest.raises(ValueError, match="no transition"):
        path_edges(WEIGHING, ["idle", "held", "execute_unload"])
    with pytest.raises(ValueError, match="not states"):
        mermaid(path=["idle", "nowhere"])


def test_graphviz_marks_active_state_and_path_edges() -> None:
    source = graphviz_graph(active="execute_dispense_step", path=REPLAY[:-1]).source
    step = next(line for line in source.splitlines() if line.strip().startswith("execute_dispense_step ["))
    assert "darksalmon" in step
    load = next(line for line in source.splitlines() if line.strip().startswith("execute_loadContainer ["))
    assert "azure" in load
    edge = next(line for line in source.splitlines() if "execute_loadContainer -> execute_graspTool" in line)
    assert "color=blue" in edge
    assert "measured [is_under_scoop]" in source  # show_conditions


def test_render_svg_and_png() -> None:
    assert b"<svg" in render("svg")
    assert render("png").startswith(b"\x89PNG")


def test_cli_prints_mermaid(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["statechart"]) == 0
    assert capsys.readouterr().out == mermaid()


def test_cli_writes_files_and_needs_out_for_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "chart.svg"
    assert main(["statechart", "--format", "svg", "--out", str(out), "--path", "off,idle"]) == 0
    assert out.read_bytes().lstrip().startswith(b"<?xml")
    assert main(["statechart", "--format", "png"]) == EXIT_USAGE
    assert "--out" in capsys.readouterr().err
    assert main(["statechart", "--active", "nowhere"]) == EXIT_USAGE
