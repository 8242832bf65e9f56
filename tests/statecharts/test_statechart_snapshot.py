"""The committed Mermaid diagram must match the declaration: any change to the chart shows up in review."""

from __future__ import annotations

import difflib

from powderbot.statecharts.diagram import mermaid
from tests import SNAPSHOTS

SNAPSHOT = SNAPSHOTS / "statechart.mmd"
REGENERATE = "powderbot statechart --format mermaid --out tests/snapshots/statechart.mmd"


def test_mermaid_matches_committed_snapshot() -> None:
    expected = SNAPSHOT.read_text()
    actual = mermaid()
    if actual != expected:
        diff = "".join(
            difflib.unified_diff(
                expected.splitlines(keepends=True),
                actual.splitlines(keepends=True),
                fromfile=str(SNAPSHOT),
                tofile="mermaid() now",
            )
        )
        raise AssertionError(
            f"the statechart changed; if intended, regenerate the snapshot with:\n  {REGENERATE}\n\n{diff}"
        )
