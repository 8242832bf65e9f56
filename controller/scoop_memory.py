"""What the job store learned about a powder: the last accepted scoop parameters (θ, D).

A first scoop that starts where this powder's last job was accepted skips the corrections the
initial (θ, D) would need again (issue 18). Pure functions over the store's job rows, so the CLI
and the daemon read the same answer from the same rows.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

from powderbot.controller.lab.config import ScoopConfig
from powderbot.controller.scoop_loop import ScoopParams, ScoopVerdict


def learned_start(rows: Iterable[Mapping[str, Any]], material: str, config: ScoopConfig) -> ScoopParams | None:
    """θ and D of the newest accepted scoop of `material` among `rows` (oldest first), if any.

    Only adaptive jobs count (a fixed-trajectory baseline's "accepted" says nothing about θ, D), and
    only parameters still inside this lab's limits.
    """
    for row in reversed(list(rows)):
        result = row.get("result")
        if not isinstance(result, Mapping) or result.get("material") != material:
            continue
        if not str(result.get("mode", "")).startswith("adaptive"):
            continue
        for attempt in reversed(result.get("scoop_attempts") or []):
            if attempt.get("verdict") != ScoopVerdict.ACCEPTED.value:
                continue
            params = ScoopParams(float(attempt["pitch_deg"]), float(attempt["depth_mm"]))
            pitch_ok = config.pitch_min_deg - 1e-9 <= params.pitch_deg <= config.pitch_max_deg + 1e-9
            if pitch_ok and params.within(config):
                return params
    return None
