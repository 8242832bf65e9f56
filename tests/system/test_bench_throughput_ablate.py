"""bench_throughput --ablate: each flag reverts exactly its own setting to `baseline()`, nothing else."""

from __future__ import annotations

import importlib.util
from types import ModuleType

import pytest

from powderbot.controller.lab.config import LabConfig, load_lab
from tests import REPO


def _bench() -> ModuleType:
    path = REPO / "bench" / "bench_throughput.py"
    spec = importlib.util.spec_from_file_location("bench_throughput", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


bench = _bench()


def _settings(lab: LabConfig) -> dict[str, object]:
    return {"sampling": lab.fill.sampling, **lab.throughput.model_dump()}


@pytest.mark.parametrize("flag", bench.ABLATABLE)
def test_one_flag_reverts_only_itself(flag: str) -> None:
    lab = load_lab()
    shipped, today = _settings(lab), _settings(lab.baseline())
    got = _settings(bench.ablated(lab, [flag]))
    assert got[flag] == today[flag]
    assert {k: v for k, v in got.items() if k != flag} == {k: v for k, v in shipped.items() if k != flag}


def test_every_flag_differs_from_today_so_reverting_it_means_something() -> None:
    lab = load_lab()
    shipped, today = _settings(lab), _settings(lab.baseline())
    assert [f for f in bench.ABLATABLE if shipped[f] == today[f]] == []


def test_all_reverted_is_baseline() -> None:
    lab = load_lab()
    assert _settings(bench.ablated(lab, list(bench.ABLATABLE))) == _settings(lab.baseline())


def test_ablation_values_expand() -> None:
    assert bench._ablations(["all"]) == [[f] for f in bench.ABLATABLE]
    assert bench._ablations(["warm_start+sampling", "unladen"]) == [["warm_start", "sampling"], ["unladen"]]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--ablate", "nope"], "unknown --ablate flag 'nope'"),
        (["--powders", "flour,chalk"], "unknown powder(s) chalk"),
        (["--seeds", "0"], "--seeds must be at least 1"),
    ],
)
def test_bad_cli_input_exits_2(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        bench.main(argv)
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err
