"""The wheel carries every data file the package reads: built from the tracked sources, installed
(--no-deps) into a fresh venv that borrows this venv's third-party packages, and run from a folder
outside the repository: `audio dataset` (which reads the held-out powders' TOML) and `scoopmodel
eval` on the model the wheel ships.

Also, without building anything: every non-Python file tracked under the package folders is matched
by `[tool.setuptools.package-data]`, so a new data file cannot be left out silently.
"""

from __future__ import annotations

import fnmatch
import json
import shutil
import subprocess
import sys
import tomllib
import venv
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests import REPO

ROOT = REPO
ROOMS = ("controller", "drivers", "models", "statecharts")
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def _tracked_data_files() -> list[Path]:
    """Non-Python files under the package folders: git's list where there is one, else the tree."""
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), "ls-files", *ROOMS], capture_output=True, text=True, check=True, timeout=60
        ).stdout.split()
        files = [ROOT / f for f in out]
    except (OSError, subprocess.CalledProcessError):
        files = [p for room in ROOMS for p in (ROOT / room).rglob("*") if p.is_file()]
    return [f for f in files if f.suffix != ".py" and "__pycache__" not in f.parts]


def _package_of(path: Path) -> tuple[str, Path]:
    """The innermost package (folder with __init__.py) holding `path`, and the path relative to it."""
    folder = path.parent
    while not (folder / "__init__.py").exists():
        folder = folder.parent
    return "powderbot." + folder.relative_to(ROOT).as_posix().replace("/", "."), path.relative_to(folder)


def test_every_data_file_is_in_package_data() -> None:
    patterns: dict[str, list[str]] = PYPROJECT["tool"]["setuptools"]["package-data"]
    missing = []
    for path in _tracked_data_files():
        package, relative = _package_of(path)
        if not any(fnmatch.fnmatch(relative.as_posix(), p) for p in patterns.get(package, [])):
            missing.append(f"{path.relative_to(ROOT)} ({package})")
    assert not missing, "not in [tool.setuptools.package-data]: " + ", ".join(missing)


def _borrowed_site_packages() -> list[str]:
    """This interpreter's third-party package folders. A venv inside the checkout (the Makefile's .venv)
    counts too: its editable powderbot is a .pth there, which a folder borrowed through a .pth never runs."""
    return [p for p in sys.path if p.endswith("site-packages") and Path(p).is_dir()]


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, Path]]:
    """(the fresh venv's python, a working folder outside the repository)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    for path in [ROOT / "pyproject.toml", ROOT / "README.md", *_tracked_sources()]:
        target = src / path.relative_to(ROOT)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, target)
    try:  # setuptools ≥ 70.1 builds wheels itself: no isolated build environment needed
        import setuptools.command.bdist_wheel  # noqa: F401

        isolation = ["--no-build-isolation"]
    except ImportError:
        isolation = []
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", *isolation, "-w", str(tmp / "dist"), str(src)],
        capture_output=True, text=True, timeout=900, check=False,
    )
    assert build.returncode == 0, build.stdout[-3000:] + build.stderr[-3000:]
    [wheel] = (tmp / "dist").glob("powderbot-*.whl")
    env_dir = tmp / "venv"
    venv.EnvBuilder(with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True, timeout=60,
    ).stdout.strip()
    (Path(purelib) / "_borrowed.pth").write_text("\n".join(_borrowed_site_packages()) + "\n")
    install = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)],
        capture_output=True, text=True, timeout=600, check=False,
    )
    assert install.returncode == 0, install.stdout[-3000:] + install.stderr[-3000:]
    work = tmp / "work"
    work.mkdir()
    yield python, work


def _tracked_sources() -> list[Path]:
    files = _tracked_data_files()
    return files + [p for room in ROOMS for p in (ROOT / room).rglob("*.py") if "__pycache__" not in p.parts]


def _powderbot(python: Path, work: Path, *argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(python.parent / "powderbot"), *argv], cwd=work, capture_output=True, text=True, timeout=900, check=False
    )


def test_the_installed_package_is_the_wheel(installed: tuple[Path, Path]) -> None:
    python, work = installed
    where = subprocess.run(
        [str(python), "-c", "import powderbot.controller as c; print(c.__file__)"],
        cwd=work, capture_output=True, text=True, timeout=60, check=True,
    ).stdout.strip()
    assert Path(where).is_relative_to(python.parent.parent), where


def test_audio_dataset_reads_the_held_out_powders_from_the_wheel(installed: tuple[Path, Path]) -> None:
    python, work = installed
    done = _powderbot(
        python, work, "audio", "dataset", "--clips-per-powder", "1", "--heldout-clips-per-powder", "1",
        "--out", "ds.npz", "--heldout-out", "heldout.npz",
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert (work / "ds.npz").is_file() and (work / "heldout.npz").is_file()


def test_scoopmodel_eval_judges_the_shipped_model(installed: tuple[Path, Path]) -> None:
    python, work = installed
    data = _powderbot(python, work, "scoopmodel", "data", "--per-material", "3", "--only", "flour", "--out", "d.npz")
    assert data.returncode == 0, data.stderr[-2000:]
    done = _powderbot(
        python, work, "scoopmodel", "eval", "--data", "d.npz", "--trials", "1", "--only", "flour", "--json"
    )
    assert done.returncode == 0, done.stderr[-2000:]
    report = json.loads(done.stdout)  # valid JSON: no NaN
    assert Path(report["model"]).name == "scoopmodel.onnx"
    assert Path(report["model"]).is_relative_to(python.parent.parent)  # the wheel's copy, not the repo's
    assert any(row["predictor"] == "model" for row in report["planned_scoops"])
