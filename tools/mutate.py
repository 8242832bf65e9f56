"""`make mutate`: mutation testing (mutmut 3) of the decision modules, each against its own tests.

For every module in `MODULES` this builds a scratch project under `out/mutate/<name>/` — a copy of
the four rooms as `src/powderbot/…` (so the mutated module keeps its import name), the tests, and a
`pyproject.toml` whose `[tool.mutmut]` mutates only that one file and selects only the test files
mapped to it — runs `mutmut run` there, and prints the kill rate. The working tree is never
touched, so other people's edits and test runs are unaffected.

    python tools/mutate.py                 # every module (about 35 min on 2 shared cores)
    python tools/mutate.py safety daemon   # just these (names as in MODULES, or a path)
    python tools/mutate.py --report        # re-print the table from the last runs
    python tools/mutate.py --survivors safety   # list one module's surviving mutants, with diffs

A mutant is *killed* when its tests fail (or time out, or crash); it *survives* when they pass and
has *no tests* when none of the mapped tests even reaches the mutated function (counted as survived).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ROOMS = ("controller", "drivers", "models", "statecharts")
SCRATCH = ROOT / "out" / "mutate"

# module (short name) → (source path, test files that exercise it). Subprocess tests (a daemon
# started as `powderbot daemon`) would test the unmutated install, so only in-process tests are listed.
MODULES: dict[str, tuple[str, list[str]]] = {
    "safety": ("drivers/safety.py", ["tests/drivers/test_fr3_kinematics.py", "tests/drivers/test_safety_pinned.py"]),
    "scoop_loop": ("controller/scoop_loop.py", ["tests/controller/test_scoop_loop_pinned.py"]),
    "flip_actions": (
        "models/flip_actions.py",
        [
            "tests/models/test_flip_actions_pinned.py",
            "tests/models/test_policy_runtime.py",
            "tests/controller/research/training/test_training_env.py",
        ],
    ),
    "fill": ("models/fill.py", ["tests/models/test_fill_estimator.py", "tests/models/test_fill_pinned.py"]),
    "weighing": (
        "statecharts/weighing.py",
        [
            "tests/statecharts/test_statechart.py",
            "tests/statecharts/test_statechart_snapshot.py",
            "tests/statecharts/test_statechart_pinned.py",
        ],
    ),
    "factory": (
        "statecharts/factory.py",
        ["tests/statecharts/test_statechart.py", "tests/statecharts/test_factory_pinned.py"],
    ),
    # test_controller.py (whole simulated jobs, ~0.5 s each) is the baseline's; a run with it took over 1 h.
    "controller": (
        "controller/controller.py",
        ["tests/controller/test_controller_pinned.py", "tests/statecharts/test_statechart.py"],
    ),
    # test_persistent_lab.py (12 whole simulated jobs in one test) is the baseline for the daemon.
    "daemon": ("controller/service/daemon.py", ["tests/controller/service/test_daemon_pinned.py"]),
    "store": ("controller/service/store.py", ["tests/controller/service/test_store_pinned.py"]),
    "sbi_codec": (
        "drivers/balances/sbi_codec.py",
        ["tests/drivers/balances/test_sbi_codec.py", "tests/drivers/test_codecs_pinned.py"],
    ),
    "mtsics_codec": (
        "drivers/balances/mtsics_codec.py",
        ["tests/drivers/balances/test_mtsics_codec.py", "tests/drivers/test_codecs_pinned.py"],
    ),
    "ohaus_codec": (
        "drivers/balances/ohaus_codec.py",
        ["tests/drivers/balances/test_ohaus_codec.py", "tests/drivers/test_codecs_pinned.py"],
    ),
    "modbus_codec": (
        "drivers/robotiq/modbus_codec.py",
        ["tests/drivers/robotiq/test_robotiq.py", "tests/drivers/test_codecs_pinned.py"],
    ),
}

PYPROJECT = """\
[tool.pytest.ini_options]
asyncio_mode = "auto"
asyncio_default_fixture_loop_scope = "function"
testpaths = ["tests"]
timeout = 120
filterwarnings = ["ignore::DeprecationWarning:pymodbus.*"]

[tool.mutmut]
source_paths = ["src"]
only_mutate = [{only!r}]
pytest_add_cli_args_test_selection = {tests!r}
pytest_add_cli_args = ["-p", "no:cacheprovider", "-q", "-x"]
max_stack_depth = -1
# Log lines decide nothing; their mutants would only measure the wording of a log record.
do_not_mutate_patterns = ['^\\s*log\\.(debug|info|warning|error|exception)\\(']
"""


def _ignore(_dir: str, names: list[str]) -> set[str]:
    return {n for n in names if n in ("__pycache__", "out", "mutants") or n.endswith((".sqlite", ".pyc"))}


def prepare(name: str, baseline: bool = False) -> Path:
    source, tests = MODULES[name]
    work = SCRATCH / name
    if work.exists():
        shutil.rmtree(work)
    (work / "src" / "powderbot").mkdir(parents=True)
    for room in ROOMS:
        shutil.copytree(ROOT / room, work / "src" / "powderbot" / room, ignore=_ignore)
    shutil.copytree(ROOT / "tests", work / "tests", ignore=_ignore)
    tests = [t for t in tests if (ROOT / t).exists() and not (baseline and t.endswith("_pinned.py"))]
    (work / "pyproject.toml").write_text(PYPROJECT.format(only=f"src/powderbot/{source}", tests=tests))
    return work


def run(name: str, max_children: int, baseline: bool = False) -> dict[str, object]:
    work = prepare(name, baseline)
    mutmut = Path(sys.executable).with_name("mutmut")
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    started = time.monotonic()
    with open(work / "mutmut.log", "wb") as log:
        proc = subprocess.run(
            ["nice", "-n", "10", str(mutmut), "run", "--max-children", str(max_children)],
            cwd=work,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    wall = time.monotonic() - started
    summary = summarise(name, work)
    summary["wall_s"] = round(wall, 1)
    summary["rc"] = proc.returncode
    (work / "summary.json").write_text(json.dumps(summary, indent=1))
    if baseline:
        (work.parent / f"{name}.baseline.json").write_text(json.dumps(summary, indent=1))
    return summary


def _meta_files(work: Path) -> list[Path]:
    return sorted((work / "mutants").rglob("*.meta"))


def summarise(name: str, work: Path) -> dict[str, object]:
    killed = survived = no_tests = timeout = other = 0
    surviving: list[str] = []
    for meta in _meta_files(work):
        data = json.loads(meta.read_text())
        for key, code in data.get("exit_code_by_key", {}).items():
            if code is None:
                other += 1
                surviving.append(key + " (not run)")
            elif code == 0:
                survived += 1
                surviving.append(key)
            elif code == 5 or code == 33:  # pytest: no tests collected / mutmut: no tests for function
                no_tests += 1
                surviving.append(key + " (no tests)")
            elif code in (-24, 24, 36, 152):  # timeouts
                timeout += 1
            else:
                killed += 1
    total = killed + survived + no_tests + timeout + other
    rate = 100.0 * (killed + timeout) / total if total else 0.0
    return {
        "module": MODULES[name][0],
        "mutants": total,
        "killed": killed + timeout,
        "survived": survived + no_tests + other,
        "no_tests": no_tests,
        "kill_rate": round(rate, 1),
        "surviving": surviving,
    }


def table(rows: list[dict[str, object]]) -> str:
    lines = [f"{'module':36} {'mutants':>7} {'killed':>6} {'survived':>8} {'kill rate':>9} {'time':>7}"]
    for r in rows:
        lines.append(
            f"{r['module']!s:36} {r['mutants']:>7} {r['killed']:>6} {r['survived']:>8} "
            f"{r['kill_rate']:>8.1f}% {r.get('wall_s', 0):>6.0f}s"
        )
    return "\n".join(lines)


def survivors(name: str) -> None:
    work = SCRATCH / name
    mutmut = Path(sys.executable).with_name("mutmut")
    data = json.loads((work / "summary.json").read_text())
    for key in data["surviving"]:
        mutant = key.split(" ")[0]
        print(f"--- {key}")
        out = subprocess.run([str(mutmut), "show", mutant], cwd=work, capture_output=True, text=True)
        print(out.stdout.strip() or out.stderr.strip())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("modules", nargs="*", help="short names from MODULES, or source paths (default: all)")
    parser.add_argument("--report", action="store_true", help="print the table of the last runs, run nothing")
    parser.add_argument("--survivors", action="store_true", help="show the surviving mutants' diffs")
    parser.add_argument("--max-children", type=int, default=2)
    parser.add_argument("--baseline", action="store_true", help="without the tests/*_pinned.py files (the 'before')")
    args = parser.parse_args()
    by_path = {src: name for name, (src, _) in MODULES.items()}
    names = [by_path.get(m, m) for m in args.modules] or list(MODULES)
    unknown = [n for n in names if n not in MODULES]
    if unknown:
        parser.error(f"unknown module(s) {unknown}; known: {', '.join(MODULES)}")
    if args.survivors:
        for n in names:
            survivors(n)
        return 0
    rows = []
    for n in names:
        if args.report:
            path = SCRATCH / (f"{n}.baseline.json" if args.baseline else f"{n}/summary.json")
            if path.exists():
                rows.append(json.loads(path.read_text()))
            continue
        print(f"mutating {MODULES[n][0]} against {', '.join(MODULES[n][1])} …", flush=True)
        row = run(n, args.max_children, args.baseline)
        print(f"  {row['killed']}/{row['mutants']} killed ({row['kill_rate']}%) in {row['wall_s']} s", flush=True)
        rows.append(row)
    print()
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
