"""One exit-code table (controller/cli/exit_codes.py), and the README, `--help`, `weigh`, the daemon's
clients and `doctor` all following it: a depleted job is 4 everywhere, a failed check is 1."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from powderbot.controller.cli import daemon as cli_daemon
from powderbot.controller.cli.exit_codes import (
    EXIT_ABORTED,
    EXIT_DEVICE,
    EXIT_FAILED,
    EXIT_OK,
    OUTCOME_EXIT,
    job_exit,
    table_text,
)
from powderbot.controller.cli.main import build_parser, main
from powderbot.controller.lab.config import default_lab_text
from powderbot.controller.results import Outcome
from tests import REPO

ROOT = REPO


def _words(text: str) -> str:
    return re.sub(r"\s+", " ", text)


def test_the_readme_and_help_print_the_table() -> None:
    assert table_text() in _words((ROOT / "README.md").read_text())
    assert build_parser().epilog == table_text()


def test_every_outcome_has_its_exit_status() -> None:
    assert set(OUTCOME_EXIT) == {o.value for o in Outcome}
    assert OUTCOME_EXIT["depleted"] == OUTCOME_EXIT["aborted"] == EXIT_ABORTED
    assert OUTCOME_EXIT["out_of_tolerance"] == EXIT_FAILED and OUTCOME_EXIT["fault"] == EXIT_DEVICE


@pytest.mark.parametrize(
    "status, outcome, code",
    [
        ("done", "ok", EXIT_OK),
        ("done", "out_of_tolerance", EXIT_FAILED),
        ("failed", "depleted", EXIT_ABORTED),  # the store's status for a depleted job is failed: 4, as weigh
        ("failed", "fault", EXIT_DEVICE),
        ("aborted", "aborted", EXIT_ABORTED),
        ("cancelled", None, EXIT_ABORTED),
        ("interrupted", None, EXIT_DEVICE),
        ("failed", None, EXIT_DEVICE),
    ],
)
def test_a_followed_job_exits_as_weigh_would(status: str, outcome: str | None, code: int) -> None:
    assert job_exit(status, outcome) == code
    job = {"id": "j1", "status": status, "outcome": outcome, "request": {"material": "flour", "target_mg": 15.0}}
    assert cli_daemon._finished(job) == code  # type: ignore[arg-type]  # what submit --wait and watch return


def test_depleted_is_4_from_weigh_too() -> None:
    from powderbot.controller.cli import weigh

    assert vars(weigh)["OUTCOME_EXIT"][Outcome.DEPLETED.value] == EXIT_ABORTED  # the table weigh imported


def test_a_failed_doctor_check_is_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lab = tmp_path / "lab.toml"
    lab.write_text(
        default_lab_text().replace(
            '[devices.scale]\ndriver = "sim"\nreadability_mg = 0.1',
            '[devices.scale]\ndriver = "mt-sics"\nport = "/dev/no-such-balance"\n'
            "timeout_s = 0.2\nreconnect_attempts = 0",
        )
    )
    assert main(["doctor", "--lab", str(lab)]) == EXIT_FAILED
    assert "FAIL scale" in capsys.readouterr().out
