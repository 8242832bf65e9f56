"""Which dispensing policy a lab uses: the shipped FLIP ONNX model, another ONNX file, or the
scripted proportional baseline (for comparisons only)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from powderbot.drivers.errors import ConfigError
from powderbot.models import flip_actions
from powderbot.models.baseline_policy import ProportionalBaseline

if TYPE_CHECKING:
    from powderbot.models.load_bands import LoadBands
    from powderbot.models.policy import FlipPolicy

BUILTIN_PREFIX = "builtin:"
SCRIPTED = "scripted:proportional"


class ScriptedPolicy:
    """The proportional baseline behind the same `reset`/`act` interface as the ONNX policy."""

    def __init__(self) -> None:
        self._baseline = ProportionalBaseline()

    def reset(self, context: flip_actions.DispenseContext | None = None) -> None:
        return None

    def act(self, w_current_mg: float, pitch_deg: float, w_goal_mg: float) -> flip_actions.DispenseAction:
        return flip_actions.to_physical(*self._baseline.act(w_current_mg, pitch_deg, w_goal_mg))


def policy_file(spec: str, lab_dir: Path | None = None) -> Path | None:
    """The ONNX file a policy spec names, or None for the scripted baseline.

    `builtin:NAME` is shipped in powderbot.models; a relative path is relative to the lab file.
    """
    if spec == SCRIPTED:
        return None
    if spec.startswith(BUILTIN_PREFIX):
        from powderbot.models.policy import shipped_model_path  # onnxruntime loads only when needed

        return shipped_model_path(spec.removeprefix(BUILTIN_PREFIX))
    path = Path(spec)
    return lab_dir / path if not path.is_absolute() and lab_dir is not None else path


def bands_file(spec: str, lab_dir: Path | None = None) -> Path:
    """The load-band table `[scoop] load_bands` names: `builtin:NAME` beside the shipped models, or a
    path relative to the lab file."""
    if spec.startswith(BUILTIN_PREFIX):
        from powderbot.models.load_bands import shipped_bands_path

        return shipped_bands_path().with_name(spec.removeprefix(BUILTIN_PREFIX))
    path = Path(spec)
    return lab_dir / path if not path.is_absolute() and lab_dir is not None else path


def load_bands_for(
    spec: str, policy: FlipPolicy | ScriptedPolicy | object, lab_dir: Path | None = None
) -> LoadBands:
    """The load-band table `[scoop] load_bands` names, checked against the ONNX policy it was measured on.

    `builtin:NAME` is shipped in powderbot.models; a relative path is relative to the lab file."""
    from powderbot.models.load_bands import LoadBands

    bands = LoadBands.load(bands_file(spec, lab_dir))
    source = getattr(policy, "source", None)
    if isinstance(source, str):  # an ONNX policy: the table must be its own
        bands.check_model(Path(source))
    return bands


def load_policy(spec: str, lab_dir: Path | None = None) -> FlipPolicy | ScriptedPolicy:
    """`builtin:NAME`, a path to an .onnx file, or `scripted:proportional` (see `policy_file`)."""
    path = policy_file(spec, lab_dir)
    if path is None:
        return ScriptedPolicy()
    if not path.exists():
        raise ConfigError(f"[dispense] policy_model: no such file {path}")
    from powderbot.models.policy import FlipPolicy

    return FlipPolicy.load(path)
