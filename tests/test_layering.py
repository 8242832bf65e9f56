"""Principle 1 of the design notes: drivers are the only door to the world.

The controller's decision-making modules and the runtime models must not reach into the simulated
lab's hidden state. Only the places that *build* a simulated lab, or that run simulator
experiments and training, may import `powderbot.drivers.sim`.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MAY_IMPORT_SIM = {
    "controller/devices.py",  # builds the simulated devices from the lab file
    "controller/cli_sim.py",  # `powderbot sim …`, a simulator exploration tool
    "controller/cli_camera.py",  # `record-frames --source sim`
}
MAY_IMPORT_SIM_UNDER = ("controller/experiments/", "models/training/")


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
    return names


def _python_files(*folders: str) -> list[Path]:
    return [p for folder in folders for p in sorted((ROOT / folder).rglob("*.py"))]


def test_controller_and_models_do_not_read_the_simulated_world() -> None:
    offenders = []
    for path in _python_files("controller", "models", "statecharts"):
        rel = path.relative_to(ROOT).as_posix()
        if rel in MAY_IMPORT_SIM or rel.startswith(MAY_IMPORT_SIM_UNDER):
            continue
        if any(name.startswith("powderbot.drivers.sim") for name in _imports(path)):
            offenders.append(rel)
    assert offenders == []


def test_runtime_models_do_not_import_torch() -> None:
    offenders = [
        p.relative_to(ROOT).as_posix()
        for p in _python_files("models", "controller", "drivers", "statecharts")
        if "models/training/" not in p.as_posix() and any(n.split(".")[0] == "torch" for n in _imports(p))
    ]
    assert offenders == []
