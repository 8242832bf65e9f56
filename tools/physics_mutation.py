"""Physics mutation check: change one law of the simulated lab's physics and see the tests turn red.

Each mutation edits the real source (one exact text replacement, restored afterwards whatever
happens), runs the physics tests once and records which of them failed. A mutation the tests do
not catch is a hole in them. The table goes into docs/simulation.md ("Tests that can fail").

    python tools/physics_mutation.py            # all mutations, markdown table on stdout
    python tools/physics_mutation.py --only depth_sign --tests tests/drivers/sim/test_sim_physics.py
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PHYSICS_TESTS = (
    "tests/drivers/sim/test_sim_physics.py",
    "tests/controller/research/experiments/dem/test_dem_compare.py",
    "tests/drivers/sim/test_sim_scoop_world.py",
    "tests/drivers/sim/test_bed.py",
    "tests/drivers/lab/test_materials.py",
    "tests/controller/research/experiments/dem/test_dem_inputs.py",
)


@dataclass(frozen=True)
class Mutation:
    name: str
    what: str
    edits: tuple[tuple[str, str, str], ...]  # (file, exact text, replacement)


def _release_edits(factor: float) -> tuple[tuple[str, str, str], ...]:
    tilt = "* (1.0 + speed_overrun(m, velocity, p)) * p.release_scale"
    shake = "p.shake_release_full * p.release_scale"
    return (("drivers/sim/physics.py", tilt, f"{tilt} * {factor}"),
            ("drivers/sim/physics.py", shake, f"{shake} * {factor}"))


MUTATIONS = (
    Mutation("carry_plus_10", "κ (the fill of the bound a flat stroke reaches) +10 %",
             (("drivers/sim/physics.py", "CARRY_FILL = 1.0 ", "CARRY_FILL = 1.1 "),)),
    Mutation("carry_minus_10", "κ −10 %",
             (("drivers/sim/physics.py", "CARRY_FILL = 1.0 ", "CARRY_FILL = 0.9 "),)),
    Mutation("depth_sign", "depth exponent sign flipped (0.8 → −0.8)",
             (("drivers/sim/physics.py", "PENETRATION_EXPONENT = 0.8 ", "PENETRATION_EXPONENT = -0.8 "),)),
    Mutation("density_x2", "sugar's bulk density ×2 (0.84 → 1.68 g/cm³)",
             (("drivers/lab/materials.py", "bulk_density_g_per_cm3=0.84,", "bulk_density_g_per_cm3=1.68,"),)),
    Mutation("release_plus_30", "release +30 % (tilt avalanche and shake share)", _release_edits(1.3)),
    Mutation("release_minus_30", "release −30 %", _release_edits(0.7)),
    Mutation("pitch_shedding_half", "pitch shedding ×0.5 (σ(AoR) halved)",
             (("drivers/sim/physics.py",
               "return max(0.0, PITCH_SHEDDING_PER_DEG_AT_ZERO_AOR - PITCH_SHEDDING_DROP_PER_AOR_DEG * aor)",
               "return 0.5 * max(0.0, PITCH_SHEDDING_PER_DEG_AT_ZERO_AOR - PITCH_SHEDDING_DROP_PER_AOR_DEG * aor)"),)),
)


@dataclass(frozen=True)
class Outcome:
    mutation: Mutation
    returncode: int
    failed: tuple[str, ...]
    wall_s: float

    @property
    def caught(self) -> bool:
        return self.returncode != 0 and bool(self.failed)


def apply(edits: tuple[tuple[str, str, str], ...], root: Path = ROOT) -> dict[Path, str]:
    """Apply the edits; returns the original text of every file touched (for `restore`)."""
    originals: dict[Path, str] = {}
    try:
        for rel, old, new in edits:
            path = root / rel
            text = originals.get(path) or path.read_text()
            originals.setdefault(path, text)
            current = path.read_text()
            if current.count(old) != 1:
                raise SystemExit(f"mutation text not found exactly once in {rel}: {old!r}")
            path.write_text(current.replace(old, new))
    except BaseException:
        restore(originals)
        raise
    return originals


def restore(originals: dict[Path, str]) -> None:
    for path, text in originals.items():
        path.write_text(text)


def run_tests(tests: tuple[str, ...], root: Path = ROOT) -> tuple[int, tuple[str, ...]]:
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rf", "-p", "no:cacheprovider", *tests],
                          cwd=root, capture_output=True, text=True)
    failed = tuple(sorted(set(re.findall(r"^FAILED (\S+)", proc.stdout, flags=re.M))))
    return proc.returncode, failed


def check(mutation: Mutation, tests: tuple[str, ...]) -> Outcome:
    t0 = time.monotonic()
    originals = apply(mutation.edits)
    try:
        rc, failed = run_tests(tests)
    finally:
        restore(originals)
    return Outcome(mutation, rc, failed, round(time.monotonic() - t0, 1))


def _short(test_id: str) -> str:
    path, _, name = test_id.partition("::")
    return f"{Path(path).stem}::{name}"


def markdown(outcomes: list[Outcome]) -> str:
    lines = ["| mutation | suite | failing tests (first 4) | of |", "|---|---|---|---|"]
    for o in outcomes:
        shown = ", ".join(f"`{_short(t)}`" for t in o.failed[:4])
        lines.append(f"| {o.mutation.what} | {'**red**' if o.caught else 'green (survives)'} | {shown or '–'} "
                     f"| {len(o.failed)} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", action="append", choices=[m.name for m in MUTATIONS], help="mutation (repeatable)")
    parser.add_argument("--tests", action="append", help="test files to run (repeatable; default the physics tests)")
    args = parser.parse_args(argv)
    tests = tuple(args.tests or PHYSICS_TESTS)
    rc, failed = run_tests(tests)
    if rc != 0:
        print(f"the unmutated tests fail ({', '.join(failed) or f'pytest exit {rc}'}): fix them first", file=sys.stderr)
        return 2
    outcomes = [check(m, tests) for m in MUTATIONS if not args.only or m.name in args.only]
    print(markdown(outcomes), end="")
    return 0 if all(o.caught for o in outcomes) else 1


if __name__ == "__main__":
    raise SystemExit(main())
