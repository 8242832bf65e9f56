"""Issue 19, the command line: a device that fails at power-on is a recorded `fault` and exit 3;
bad input is exit 2 with one clear line, never a traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from powderbot.controller.cli.main import main
from powderbot.controller.lab.config import default_lab_text
from powderbot.controller.service.store import JobStore


def _lab(tmp_path: Path, extra: str) -> Path:
    path = tmp_path / "lab.toml"
    path.write_text(default_lab_text() + "\n" + extra)
    return path


def test_a_gripper_that_fails_at_power_on_is_a_recorded_fault_and_exit_3(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lab, db = _lab(tmp_path, "[faults]\ngripper_fault = 1.0\n"), tmp_path / "r.sqlite"
    code = main(["weigh", "--lab", str(lab), "--material", "sugar", "--target-mg", "15", "--db", str(db), "--quiet"])
    out = capsys.readouterr().out
    assert code == 3 and "fault" in out and "power-on failed" in out and "fault 0x0B" in out
    store = JobStore(db)
    [job] = store.recent()
    assert job["result"] is not None
    assert (job["status"], job["outcome"]) == ("failed", "fault") and "fault 0x0B" in job["result"]["reason"]
    store.close()


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--seed", "-1"], "seed"),
        (["--target-mg", "nan"], "finite"),
        (["--container-mass-g", "-3"], "container-mass-g"),
    ],
)
def test_bad_numbers_exit_2(argv: list[str], words: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    base = ["weigh", "--material", "sugar", "--target-mg", "15", "--db", str(tmp_path / "r.sqlite"), "--quiet"]
    with pytest.raises(SystemExit) as info:
        code = main([*base, *argv])
        raise SystemExit(code)
    assert info.value.code == 2 and words in capsys.readouterr().err


@pytest.mark.parametrize("kind", ["directory", "binary", "not-sqlite", "alias-clash"])
def test_bad_files_exit_2_with_one_line(kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["weigh", "--material", "sugar", "--target-mg", "15", "--quiet"]
    db = tmp_path / "r.sqlite"
    if kind == "directory":
        db.mkdir()
    elif kind == "not-sqlite":
        db.write_text("this is not a database, it is a shopping list\n" * 100)
    elif kind == "binary":
        materials = tmp_path / "m.toml"
        materials.write_bytes(bytes(range(256)) * 4)
        argv += ["--materials", str(materials)]
    else:
        materials = tmp_path / "m.toml"
        materials.write_text(
            '[[material]]\nname = "mine"\naliases = ["flour"]\nangle_of_repose_deg = 40\n'
            'bulk_density_g_per_cm3 = 0.5\nparticle_size_um = 50\ncolor = "#c8c8c8"\n'
        )
        argv += ["--materials", str(materials)]
    code: int | str | None
    try:
        code = main([*argv, "--db", str(db)])
    except SystemExit as exc:  # a bad --materials file is refused while the command line is parsed
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("powderbot") and "error: " in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    expected = {"directory": "is a directory", "binary": "not UTF-8", "not-sqlite": "not a usable job store"}
    assert expected.get(kind, "already names the shipped 'flour'") in err
