"""Which dispensing policy a lab uses: the shipped FLIP ONNX model, another ONNX file, or the
scripted proportional baseline (for comparisons only)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from powderbot.drivers.errors import ConfigError
from powderbot.models import flip_actions
from powderbot.models.baseline_policy import ProportionalBaseline

if TYPE_CHECKING:
    from powderbot.models.policy import FlipPolicy

BUILTIN_PREFIX = "builtin:"
SCRIPTED = "scripted:proportional"


@dataclass(frozen=True)
class ScriptedAction:
    incline_deg: float
    shake_mm: float
    raw: tuple[float, float]


class ScriptedPolicy:
    """The proportional baseline behind the same `reset`/`act` interface as the ONNX policy."""

    def __init__(self) -> None:
        self._baseline = ProportionalBaseline()

    def reset(self) -> None:
        return None

    def act(self, w_current_mg: float, pitch_deg: float, w_goal_mg: float) -> ScriptedAction:
        a1, a2 = self._baseline.act(w_current_mg, pitch_deg, w_goal_mg)
        physical = flip_actions.to_physical(a1, a2)
        return ScriptedAction(physical.incline_deg, physical.shake_mm, (a1, a2))


def load_policy(spec: str, lab_dir: Path | None = None) -> FlipPolicy | ScriptedPolicy:
    """`builtin:NAME` (shipped in powderbot.models), a path to an .onnx file, or `scripted:proportional`."""
    if spec == SCRIPTED:
        return ScriptedPolicy()
    from powderbot.models.policy import FlipPolicy

    if spec.startswith(BUILTIN_PREFIX):
        name = spec.removeprefix(BUILTIN_PREFIX)
        return FlipPolicy.load(None if name == "flip_random.onnx" else _builtin_path(name))
    path = Path(spec)
    if not path.is_absolute() and lab_dir is not None:
        path = lab_dir / path
    if not path.exists():
        raise ConfigError(f"[dispense] policy_model: no such file {path}")
    return FlipPolicy.load(path)


def _builtin_path(name: str) -> Path:
    from importlib import resources

    return Path(str(resources.files("powderbot.models").joinpath(name)))
