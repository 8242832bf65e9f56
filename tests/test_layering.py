"""The layering of the rooms (ADR 0009): imports run only downward, and drivers are the only door.

    controller  →  statecharts  →  models  →  drivers        (an arrow: "may import")

drivers/ imports no other first-party room; the runtime models import only drivers; statecharts
import only drivers and models (training, which runs over the controller's own scoop loop and
modes, lives in `controller/research/training/`, so no room imports upward). And the controller's
decision-making modules and the runtime models must not reach into the simulated lab's hidden
state: only the places that *build* a simulated lab, or that run simulator experiments and
training, may import `powderbot.drivers.sim`.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
ROOMS = ("controller", "statecharts", "models", "drivers")  # top to bottom
MAY_IMPORT_UPWARD_UNDER: tuple[str, ...] = ()
MAY_IMPORT_SIM = {
    "controller/lab/devices.py",  # builds the simulated devices from the lab file
    "controller/cli/sim.py",  # `powderbot sim …`, a simulator exploration tool
    "controller/cli/camera.py",  # `record-frames --source sim`
    "controller/lab/surface.py",  # the scoop planner's height map: the simulated bed's rendered depth
}
MAY_IMPORT_SIM_UNDER = ("controller/research/experiments/", "controller/research/training/")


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


def upward_imports(rel: str, imported: set[str]) -> list[str]:
    """The first-party modules `rel` imports from a room above its own."""
    room = rel.split("/")[0]
    above = ROOMS[: ROOMS.index(room)]
    return sorted(name for name in imported if any(name.startswith(f"powderbot.{r}") for r in above))


def test_imports_run_only_downward() -> None:
    offenders = {}
    for path in _python_files(*ROOMS[1:]):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith(MAY_IMPORT_UPWARD_UNDER):
            continue
        if bad := upward_imports(rel, _imports(path)):
            offenders[rel] = bad
    assert offenders == {}


def test_the_rule_catches_an_upward_import() -> None:
    assert upward_imports("drivers/sim/world.py", {"powderbot.controller.lab.config"}) == [
        "powderbot.controller.lab.config"
    ]
    assert upward_imports("models/policy.py", {"powderbot.statecharts.factory", "powderbot.drivers.errors"}) == [
        "powderbot.statecharts.factory"
    ]
    assert upward_imports("controller/controller.py", {"powderbot.statecharts.factory"}) == []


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
        for p in _python_files(*ROOMS)
        if "controller/research/training/" not in p.as_posix() and any(n.split(".")[0] == "torch" for n in _imports(p))
    ]
    assert offenders == []


def test_every_package_folder_is_packaged() -> None:
    """A subpackage missing from pyproject's list would vanish from the wheel and the type check."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {
        "powderbot." + init.parent.relative_to(ROOT).as_posix().replace("/", ".")
        for room in ROOMS
        for init in (ROOT / room).rglob("__init__.py")
    }
    assert found == listed
    assert all((ROOT / room / "py.typed").exists() for room in ROOMS)
