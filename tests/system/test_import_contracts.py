"""The import contracts in pyproject.toml (`lint-imports`, ADR 0013) hold, ignore nothing, and bite.

Each contract is checked here on the package's real import graph, then on that graph with one
forbidden import added: the contract it names must then break (so a contract that a typo or a
too-wide allowance made toothless fails this test).
"""

from __future__ import annotations

import copy
import tomllib
from typing import Any

import grimp
import pytest
from importlinter import configuration
from importlinter.contracts.acyclic_siblings import AcyclicSiblingsContract
from importlinter.contracts.forbidden import ForbiddenContract
from importlinter.contracts.independence import IndependenceContract
from importlinter.contracts.layers import LayersContract
from importlinter.contracts.protected import ProtectedContract
from importlinter.domain.contract import Contract

from tests import REPO

ROOT = REPO
CONFIG = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
CONTRACTS: dict[str, dict[str, Any]] = {c["id"]: c for c in CONFIG["contracts"]}
TYPES: dict[str, type[Contract]] = {
    "acyclic_siblings": AcyclicSiblingsContract,
    "forbidden": ForbiddenContract,
    "independence": IndependenceContract,
    "layers": LayersContract,
    "protected": ProtectedContract,
}
configuration.configure()  # the timer and graph builder a contract check uses, as lint-imports sets them


REPORT = "powderbot.controller.research.experiments.report"
SILA = "powderbot.controller.service.integrations.sila_server"
DEM = "powderbot.controller.research.experiments.dem"


@pytest.fixture(scope="module")
def graph() -> grimp.ImportGraph:
    return grimp.build_graph(
        *CONFIG["root_packages"], include_external_packages=CONFIG["include_external_packages"], cache_dir=None
    )


def kept(graph: grimp.ImportGraph, contract_id: str) -> bool:
    options = CONTRACTS[contract_id]
    contract = TYPES[options["type"]](name=options["name"], session_options=CONFIG, contract_options=options)
    return bool(contract.check(copy.deepcopy(graph), verbose=False).kept)


def test_every_contract_is_kept(graph: grimp.ImportGraph) -> None:
    assert [cid for cid in CONTRACTS if not kept(graph, cid)] == []


def test_no_contract_ignores_an_import() -> None:
    assert [cid for cid, c in CONTRACTS.items() if {"ignored_imports", "allowed_imports"} & set(c)] == []


@pytest.mark.parametrize(
    ("importer", "imported", "contract_id"),
    [
        # importer, imported, the contract that must then break
        ("powderbot.drivers.errors", "powderbot.controller.lab.config", "rooms"),
        ("powderbot.models.policy", "powderbot.statecharts.factory", "rooms"),
        ("powderbot.controller.controller", "powderbot.controller.service.store", "controller-layers"),
        ("powderbot.controller.motion_audit", "powderbot.controller.sessions.record", "controller-layers"),
        ("powderbot.controller.lab.config", "powderbot.controller.scoop_loop", "controller-layers"),
        ("powderbot.controller.service.job_plot", REPORT, "controller-layers"),
        ("powderbot.controller.service.job_plot", REPORT, "no-research-at-runtime"),
        (SILA, "powderbot.controller.service.daemon", "integrations-by-client"),
        ("powderbot.controller.service.store", "powderbot.controller.service.daemon", "service-layers"),
        ("powderbot.controller.research.soak", "powderbot.controller.research.training.worlds", "research-apart"),
        ("powderbot.controller.research.stamps", "powderbot.controller.research.regenerate", "research-layers"),
        ("powderbot.controller.research.stamps", "powderbot.controller.research.training.worlds", "research-layers"),
        ("powderbot.statecharts.weighing", "powderbot.statecharts.factory", "statechart-layers"),
        ("powderbot.models.flip_actions", "powderbot.models.policy", "model-layers"),
        ("powderbot.drivers.kinematics", "powderbot.drivers.safety", "driver-layers"),
        ("powderbot.drivers.balances.mettler", "powderbot.drivers.robotiq.gripper", "driver-layers"),
        ("powderbot.drivers.safety", "pytest", "no-test-code"),
        ("powderbot.controller.cli.weigh", "tests", "no-test-code"),
        ("powderbot.drivers.testing", "pytest", "no-test-code"),
        ("powderbot.controller.lab.devices", "powderbot.drivers.testing", "fakes-for-tests"),
        ("powderbot.drivers.faults", "powderbot.drivers.testing", "fakes-for-tests"),
        ("powderbot.drivers.testing", "powderbot.controller.lab.config", "rooms"),
        ("powderbot.models.policy", "torch", "training-stack"),
        ("powderbot.controller.scoop_planner", "powderbot.drivers.sim.world", "sim-hidden-state"),
        ("powderbot.models.fill", "powderbot.drivers.sim.camera", "sim-hidden-state"),
        (f"{DEM}.compare", f"{DEM}.cli", "no-cycles"),
    ],
)
def test_a_forbidden_import_breaks_its_contract(
    graph: grimp.ImportGraph, importer: str, imported: str, contract_id: str
) -> None:
    assert kept(graph, contract_id)
    broken = copy.deepcopy(graph)
    if imported not in broken.modules:
        broken.add_module(imported, is_squashed=True)  # an external package, as lint-imports sees one
    broken.add_import(importer=importer, imported=imported)
    assert not kept(broken, contract_id)
