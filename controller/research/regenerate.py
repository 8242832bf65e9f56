"""What makes each simulated-lab figure and table under docs/, what it is made of, and how to make it again.

Every target below names the commands that produced a doc's figures or tables (the same commands
the doc quotes), the places in the docs whose numbers come from them, and the physics inputs those
commands read (`Target.inputs`: labels of `stamps.physics_inputs()`). `powderbot docs regenerate`
runs the commands from the source checkout, writes what a command prints into a generated block
at the target's first place, then writes the target's stamp (the hash of its inputs only) into
every place of the target. tests/controller/research/test_doc_stamps.py fails on a stamp that differs from the code's,
except for the targets in `STALE_TARGETS`.

The shipped models and the load-band table are inputs of the stamps, not targets: retraining a
policy or the scoop model, or re-measuring the bands, is a decision about the lab, taken first.
"""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, TextIO

from powderbot.controller.research.stamps import STAMP_LINE, PhysicsInputs, physics_inputs, stamp_line
from powderbot.drivers.errors import ConfigError

# Targets whose docs still show results measured on older physics and are not regenerated yet:
# their stamp is `stale`, and tests/controller/research/test_doc_stamps.py lists them instead of failing. After
# `powderbot docs regenerate` has remade them, empty this set (the test then fails on any
# target left here whose stamp is current, so the list cannot outlive the results).
STALE_TARGETS: frozenset[str] = frozenset(
    {
        "soak-under-load",
        "audio-curve",
        "scoopmodel-eval",
        "scoopmodel-curve",
        "scoopmodel-held-out",
    }
)

Output = Literal["markdown", "text"]

# What the targets read, as labels of `stamps.physics_inputs()` (shell patterns). A lab module brings
# the lab modules it imports with it (`stamps.PhysicsInputs.select`).
SIM = "sim/*.py"  # every module of the simulated lab
PHYSICS = "sim/physics.py"  # the scoop and dispensing laws alone (and the spatula's geometry they import)
MICROPHONE = "sim/microphone.py"  # the synthesised sound of falling powder (imports physics)
MATERIALS = "materials"
BALANCES = "balances"
DEM_RECORDS = "dem_data/*"
FLIP = "models/flip_random.onnx"
LOAD_BANDS = "models/flip_load_bands.json"
SCOOP_MODEL = "models/scoopmodel.onnx"
AUDIO_MODEL = "models/audio_sumgru.onnx"
# A whole weighing as the simulated lab file runs it: every module of the lab, its powders and
# balances, the FLIP policy dispensing, the scoops aimed at its load bands (`aim = "load"`) and
# planned by the scoop model (`planner = "cem"`). The lab file leaves `[audio] settle` off, so the
# audio model is not in it; the DEM records reach it only through the constants fitted to them,
# which are written in sim/physics.py.
WEIGHING: tuple[str, ...] = (SIM, MATERIALS, BALANCES, FLIP, LOAD_BANDS, SCOOP_MODEL)
BED = "sim/bed.py"  # the carved bed a stroke scoops from (imports physics)
# The scoop model's data set and its planned-scoop error: strokes scooped from the carved bed alone
# (`Bed.scoop`, no world, arm or balance) and, planned, by the shipped scoop model; no policy.
SCOOPING: tuple[str, ...] = (BED, MATERIALS, SCOOP_MODEL)


@dataclass(frozen=True)
class Step:
    """One command, run in the checkout: `powderbot …` or `python …` (this interpreter).

    `output`: what it prints goes into the target's generated block as Markdown or as a text
    block; `stdout_to`: what it prints is written to this file instead (a JSON report); neither:
    the command writes its own files (a figure, a report) and its output goes to the log only.
    `creates`: a file the step makes that a later target may reuse in the same run (a data set).
    """

    argv: tuple[str, ...]
    output: Output | None = None
    stdout_to: str | None = None
    creates: str | None = None

    def __post_init__(self) -> None:
        if not self.argv or self.argv[0] not in ("powderbot", "python"):
            raise ValueError(f"a step runs `powderbot …` or `python …`, not {self.argv!r}")
        if self.output is not None and self.stdout_to is not None:
            raise ValueError(f"{self.text}: output and stdout_to are exclusive")

    @property
    def text(self) -> str:
        return shlex.join(self.argv)


@dataclass(frozen=True)
class Place:
    """Where a target's stamp line stands: right after `anchor` when it is a heading, else right before it.

    `anchor` is how that line of the doc starts (after its indentation), and no other line starts so.
    A heading missing from the doc is appended at its end (a command that rewrites a doc whole drops
    the sections added to it by hand).
    """

    doc: str
    anchor: str


@dataclass(frozen=True)
class Target:
    """A doc's simulated-lab results and the commands that produce them."""

    name: str
    places: tuple[Place, ...]
    steps: tuple[Step, ...]
    estimate_s: float  # wall time on this project's 2-core machine, busy (what the doc reports, or counted)
    estimate_note: str
    what: str
    inputs: tuple[str, ...]  # the physics inputs its commands read (labels or patterns of stamps.physics_inputs())

    @property
    def command(self) -> str:
        return f"powderbot docs regenerate --only {self.name}"


def _p(*argv: str, output: Output | None = None, stdout_to: str | None = None, creates: str | None = None) -> Step:
    return Step(("powderbot", *argv), output, stdout_to, creates)


def _py(*argv: str, output: Output | None = None, stdout_to: str | None = None) -> Step:
    return Step(("python", *argv), output, stdout_to)


SCOOP_DATA = "out/docs/scoopmodel/data.npz"
_SCOOP_DATA_STEP = _p(
    "scoopmodel", "data", "--per-material", "200", "--seed", "16", "--out", SCOOP_DATA, creates=SCOOP_DATA
)
AUDIO_DATA_STEP = _p("audio", "dataset", creates="runs/audio")

TARGETS: tuple[Target, ...] = (
    Target(
        "results",
        (
            Place("docs/results.md", "# Simulated reproduction of the paper's experiments"),
            Place(
                "docs/simulation.md",
                "*Measured on the κ = 1.83 scoop level, before the bound",
            ),
        ),
        (_p("experiment", "all", "--runs", "10", "--seed", "0", "--workers", "2", "--results", "docs/results.md"),),
        600,
        "576 s measured with 2 workers (docs/results.md, wall time), before the CEM planner",
        "the paper's experiments (Fig. 3–5, Tables 2–3) beside the paper; rewrites docs/results.md whole "
        "(regenerate robustness after it)",
        WEIGHING,
    ),
    Target(
        "robustness",
        (Place("docs/results.md", "### Robustness, measured (10 runs per powder and target, seed 0)"),),
        (_p("experiment", "robustness", "--runs", "10", "--workers", "2", output="markdown"),),
        240,
        "about 16 min for 1,400 weighings (4 min measured for 420 on an idle-ish machine)",
        "the Tables 2–3 grid on five worlds, full and 30 % full",
        WEIGHING,
    ),
    Target(
        "policy-accuracy",
        (Place("docs/policy.md", "## Accuracy in the simulated lab"),),
        (_py("-m", "powderbot.controller.research.training.report", "--episodes", "50", "--seed", "0",
             output="markdown"),),
        300,
        "counted: 7 powders × 2 targets × 50 episodes, policy and baseline, each fixed profile",
        "the shipped policy's per-powder accuracy against the scripted baseline",
        (PHYSICS, MATERIALS, BALANCES, FLIP),
    ),
    Target(
        "dem-compare",
        (Place("docs/simulation.md", "**DEM against the bounded model** (`powderbot sim dem compare`"),),
        (_p("sim", "dem", "compare", output="markdown"),),
        5,
        "2.4 s measured",
        "the DEM records against the reduced-order scoop model",
        (PHYSICS, MATERIALS, DEM_RECORDS),
    ),
    Target(
        "scoopmodel-eval",
        (Place("docs/scoopmodel.md", "Planned-scoop error on this physics (`eval --only NAME --trials 20"),),
        (
            _SCOOP_DATA_STEP,
            _p("scoopmodel", "eval", "--data", SCOOP_DATA, "--trials", "20", "--json",
               stdout_to="docs/results/scoopmodel_eval.json"),
        ),
        2700,
        "data: 1,400 scoops, over 30 min in one process on the busy machine (docs/scoopmodel.md); eval ~10 min",
        "the shipped scoop model's planned-scoop error (docs/results/scoopmodel_eval.json)",
        SCOOPING,
    ),
    Target(
        "scoopmodel-curve",
        (
            Place("docs/scoopmodel.md", "Learning curve and planned-scoop error, measured on the physics before"),
            Place("docs/scoopmodel.md", "### Planned-scoop error (`eval --trials 60`)"),
        ),
        (
            _SCOOP_DATA_STEP,
            _p("scoopmodel", "train", "--data", SCOOP_DATA, "--out", "out/docs/scoopmodel/curve.onnx",
               "--epochs", "24", "--learning-curve", "docs/results/scoopmodel_learning_curve.json", "--json"),
            _p("scoopmodel", "eval", "--data", SCOOP_DATA, "--trials", "60", "--figures", "docs/results",
               "--learning-curve", "docs/results/scoopmodel_learning_curve.json", output="text"),
        ),
        5400,
        "data (shared with scoopmodel-eval) + a learning curve of 5 trainings (~5 min each) + 60 trials a powder",
        "the learning curve and the 60-trial planned-scoop error, with their figures",
        SCOOPING,
    ),
    Target(
        "scoopmodel-held-out",
        (Place("docs/scoopmodel.md", "Held-out powders (`docs/results/scoopmodel_held_out.toml`"),),
        (
            _SCOOP_DATA_STEP,
            _p("scoopmodel", "eval", "--data", SCOOP_DATA, "--materials", "docs/results/scoopmodel_held_out.toml",
               "--only", "cocoa", "glass-beads", "--trials", "60", "--json",
               stdout_to="docs/results/scoopmodel_eval_held_out.json"),
        ),
        600,
        "counted: 2 powders × 60 trials × 2 predictors, after the shared data set",
        "the scoop model on two powders it never saw",
        SCOOPING,
    ),
    Target(
        "scoopmodel-jobs",
        (Place("docs/scoopmodel.md", "### Whole weighings: planner vs Algorithm 2 alone (`scoopmodel jobs`)"),),
        (_p("scoopmodel", "jobs", "--seeds", "5", "--first-seed", "6", "--target-mg", "15",
            "--out", "docs/results/scoopmodel_jobs_seeds6-10.json", output="text"),),
        420,
        "counted: 105 whole weighings at about 4 s each",
        "whole weighings with the planner beside Algorithm 2",
        WEIGHING,
    ),
    Target(
        "throughput",
        (Place("docs/throughput.md", "# Throughput (issue 18): robot time per dose and its accuracy"),),
        (_py("bench/bench_throughput.py", "--seeds", "4", output="text"),),
        420,
        "counted: 112 single doses and 14 batches of 8 vials at about 1.2 s of CPU a dose",
        "robot time per dose and its error, today's method beside the shipped one",
        WEIGHING,
    ),
    Target(
        "throughput-ablation",
        (Place("docs/throughput.md", "## Where the accuracy goes"),),
        (
            _py("bench/bench_throughput.py", "--seeds", "4", "--powders", "flour,pectin,NaHCO3",
                "--ablate", "sampling", "--ablate", "unladen", "--ablate", "warm_start", "--ablate", "overlap_tare",
                "--ablate", "local_moves", "--ablate", "max_topups", "--ablate", "confirm_stable",
                "--ablate", "warm_start+sampling", output="text"),
            _py("bench/bench_throughput.py", "--seeds", "8", "--first-seed", "5", "--powders", "flour,pectin,NaHCO3",
                "--ablate", "warm_start", "--ablate", "sampling", "--ablate", "overlap_tare", output="text"),
            _py("bench/bench_throughput.py", "--seeds", "16", "--first-seed", "13", "--powders",
                "flour,pectin,NaHCO3", "--ablate", "sampling", "--ablate", "overlap_tare", "--ablate", "warm_start",
                output="text"),
        ),
        1500,
        "counted: about 960 single doses at about 1.2 s of CPU a dose, plus each run's batches",
        "which of the throughput settings costs accuracy (three seed sets)",
        WEIGHING,
    ),
    Target(
        "soak",
        (Place("docs/soak.md", "## 1,000 jobs"),),
        (_p("soak", "--jobs", "1000", "--faults", "random", output="text"),),
        1500,
        "1,441 s measured beside a DEM run (docs/soak.md)",
        "the daemon under injected faults, 1,000 jobs",
        WEIGHING,
    ),
    Target(
        "soak-under-load",
        (Place("docs/soak.md", "## Under load: four busy loops beside it"),),
        (_p("soak", "--jobs", "100", "--faults", "none", output="text"),),
        1950,
        "1,952 s measured without the busy loops (docs/soak.md; the jobs are the same with them)",
        "100 fault-free jobs on simulated time (run the busy loops beside it by hand)",
        WEIGHING,
    ),
    Target(
        "audio-eval",
        (Place("docs/audio.md", "## Results (seed 0, 7 powders × 400 clips"),),
        (
            AUDIO_DATA_STEP,
            _p("audio", "eval", "--protocol", "lomo", "--lomo", "SiO2", "--lomo", "NaCl", "--lomo", "flour",
               "--side-epochs", "12", "--side-seconds", "30", "--figures", "docs/results", "--json",
               stdout_to="docs/results/audio_eval.json"),
        ),
        840,
        "dataset ~2 min + eval ≈ 12 min (docs/audio.md)",
        "the audio models' error per powder and mass level, with the figures",
        (MICROPHONE, MATERIALS),
    ),
    Target(
        "audio-curve",
        (Place("docs/audio.md", "### Leave-one-level-out and the learning curve (reduced training budget)"),),
        (
            AUDIO_DATA_STEP,
            _p("audio", "eval", "--protocol", "lolo", "--epochs", "1", "--max-seconds", "1", "--side-epochs", "12",
               "--side-seconds", "25", "--out-dir", "runs/audio/lolo", "--figures", "runs/audio/lolo/figures",
               "--json", output="text"),
            _p("audio", "eval", "--protocol", "lolo", "--epochs", "1", "--max-seconds", "1", "--side-epochs", "30",
               "--side-seconds", "45", "--out-dir", "runs/audio/lolo45", "--figures", "runs/audio/lolo45/figures",
               "--json", output="text"),
            _p("audio", "eval", "--protocol", "curve", "--curve-size", "125", "--curve-size", "250",
               "--curve-size", "500", "--curve-size", "1000", "--curve-size", "1960", "--epochs", "1",
               "--max-seconds", "1", "--side-epochs", "30", "--side-seconds", "45", "--out-dir", "runs/audio/curve",
               "--figures", "runs/audio/curve/figures", "--json", output="text"),
        ),
        1920,
        "11.5 + 10.1 + 10.2 min measured (docs/audio.md)",
        "leave-one-level-out and the audio learning curve",
        (MICROPHONE, MATERIALS),
    ),
    Target(
        "audio-pour",
        (Place("docs/audio.md", "## Pour to mass on audio alone (the thesis's Fig. 3.11)"),),
        (
            _p("audio", "pour", "--trials", "30", "--max-target-mg", "40",
               "--figure", "docs/results/audio_pour_to_mass.png", output="text"),
            _p("audio", "pour", "--trials", "20", "--min-target-mg", "0.5", "--max-target-mg", "10", "--seed", "1",
               "--figure", "docs/results/audio_pour_to_mass_small.png", output="text"),
        ),
        180,
        "counted: 50 simulated pours with the shipped audio model",
        "pouring to a mass on audio alone",
        (MICROPHONE, MATERIALS, AUDIO_MODEL),
    ),
    Target(
        "audio-settle",
        (Place("docs/audio.md", "### What it does (measured)"),),
        (_py("bench/bench_audio_settle.py", "--seeds", "4", output="text"),),
        300,
        "~5 min (docs/audio.md)",
        "dosing on audio against the balance alone",
        # its weighings scoop by Algorithm 2 (bench_audio_settle.py passes no planner): no scoop model
        (SIM, MATERIALS, BALANCES, FLIP, LOAD_BANDS, AUDIO_MODEL),
    ),
)


def target_named(name: str) -> Target:
    """The target called `name`; a one-line error naming the choices otherwise."""
    for target in TARGETS:
        if target.name == name:
            return target
    raise ConfigError(f"no doc target {name!r}: choose from {', '.join(t.name for t in TARGETS)}")


def stamps_in(text: str) -> list[tuple[int, str, str]]:
    """(line number from 1, stamp, target) of every stamp line in a doc."""
    found = []
    for number, line in enumerate(text.splitlines(), start=1):
        match = STAMP_LINE.match(line.strip())
        if match:
            found.append((number, match["stamp"], match["target"]))
    return found


BLOCK_BEGIN = "<!-- begin output of `{command}` -->"
BLOCK_END = "<!-- end output of `{command}` -->"


def write_stamp(text: str, place: Place, target: Target, stamp: str, block: str | None = None) -> str:
    """`text` with `target`'s stamp line at `place` (replacing the one there) and its generated block.

    The block follows the stamp line under a heading, and the paragraph that a paragraph's stamp
    line precedes. `block` None keeps the block already there, if any; a string replaces it (an
    empty one removes it).
    """
    lines = text.splitlines()
    begin, end = BLOCK_BEGIN.format(command=target.command), BLOCK_END.format(command=target.command)
    heading = place.anchor.lstrip().startswith("#")
    at = _anchor_index(lines, place.anchor)
    if at is None:
        if not heading:
            raise ValueError(f"{place.doc}: no line starts {place.anchor!r} (update {target.name} in TARGETS)")
        lines += ["", place.anchor.strip()]
        at = len(lines) - 1
    indent = lines[at][: len(lines[at]) - len(lines[at].lstrip())]
    if heading and at + 1 < len(lines) and _is_stamp_of(lines[at + 1], target.name):
        del lines[at + 1]
    elif not heading and at > 0 and _is_stamp_of(lines[at - 1], target.name):
        del lines[at - 1]
        at -= 1
    # where the block stands: after the heading, or after the paragraph (its first blank line)
    if heading:
        where = at + 1
    else:
        where = next((i for i in range(at, len(lines)) if not lines[i].strip()), len(lines))
    start = where + (0 if heading else 1)
    if start < len(lines) and lines[start].strip() == begin:
        closed = next((j for j in range(start, len(lines)) if lines[j].strip() == end), None)
        if closed is None:
            raise ValueError(f"{place.doc}: the generated block of {target.name} has no end line")
        if block is None:
            block = "\n".join(line[len(indent):] for line in lines[start + 1 : closed])
        del lines[where : closed + 1]
    if block:
        body = [indent + begin, *(indent + line if line else line for line in block.splitlines()), indent + end]
        lines[where:where] = body if heading else ["", *body]
    stamp_at = at + 1 if heading else at
    lines.insert(stamp_at, indent + stamp_line(stamp, target.name))
    return "\n".join(lines) + "\n"


def _is_stamp_of(line: str, name: str) -> bool:
    match = STAMP_LINE.match(line.strip())
    return match is not None and match["target"] == name


def _anchor_index(lines: Sequence[str], anchor: str) -> int | None:
    hits = [i for i, line in enumerate(lines) if line.strip().startswith(anchor.strip())]
    if len(hits) > 1:
        raise ValueError(f"{len(hits)} lines start {anchor!r}: an anchor must be unique")
    return hits[0] if hits else None


def _block(step: Step, out: str) -> str:
    body = out.rstrip("\n")
    if step.output == "markdown":
        return f"`{step.text}`:\n\n{body}\n"
    return f"`{step.text}`:\n\n```text\n{body}\n```\n"


class RegenerationFailed(RuntimeError):
    """A command failed, or a target's inputs changed under the run: nothing of that target was stamped."""


def target_stamp(target: Target, inputs: PhysicsInputs | None = None) -> str:
    """The stamp of `target`'s inputs, by default as the installed package has them."""
    return (inputs or physics_inputs()).stamp(target.inputs)


@dataclass
class RunReport:
    """What one regeneration did: per target its wall time, and the stamp it wrote."""

    stamps: dict[str, str] = field(default_factory=dict)
    wall_s: dict[str, float] = field(default_factory=dict)


def checkout_root() -> Path:
    """The source checkout powderbot runs from (docs/ and bench/ live only there)."""
    import powderbot.controller as controller

    root = Path(controller.__file__).resolve().parents[1]
    if (root / "pyproject.toml").is_file() and (root / "docs").is_dir():
        return root
    raise ConfigError("docs regenerate: powderbot does not run from a source checkout (no docs/ beside it)")


def regenerate(
    targets: Sequence[Target],
    root: Path,
    *,
    log_dir: Path,
    echo: TextIO = sys.stdout,
    runner: Callable[[Step, Path, Path], str] | None = None,
) -> RunReport:
    """Run each target's steps in `root`, then stamp its places; stop at the first failing command.

    Every target's stamp is taken before the first command and checked after the target ran: an
    input of it that changes meanwhile (a model retrained beside it, a pull) stops the run instead
    of stamping results made on two physics (a data set shared by targets is made once per run).
    """
    run = runner or _run_step
    inputs = physics_inputs()
    stamps = {target.name: target_stamp(target, inputs) for target in targets}
    report = RunReport()
    made: set[str] = set()
    total_estimate = sum(t.estimate_s for t in targets)
    print(f"{len(targets)} target(s), about {_minutes(total_estimate)} in all", file=echo)
    started = time.monotonic()
    for number, target in enumerate(targets, start=1):
        stamp = stamps[target.name]
        print(f"[{number}/{len(targets)}] {target.name}: {target.what} (about {_minutes(target.estimate_s)}; "
              f"stamp {stamp})", file=echo, flush=True)
        t0 = time.monotonic()
        blocks: list[str] = []
        for index, step in enumerate(target.steps, start=1):
            if step.creates is not None and step.creates in made:
                print(f"    {index}/{len(target.steps)} {step.text}: made earlier in this run", file=echo)
                continue
            print(f"    {index}/{len(target.steps)} {step.text}", file=echo, flush=True)
            t_step = time.monotonic()
            out = run(step, root, log_dir / f"{target.name}-{index}.log")
            print(f"        done in {time.monotonic() - t_step:.0f} s", file=echo, flush=True)
            if step.creates is not None:
                made.add(step.creates)
            if step.stdout_to is not None:
                (root / step.stdout_to).parent.mkdir(parents=True, exist_ok=True)
                (root / step.stdout_to).write_text(out)
            elif step.output is not None:
                blocks.append(_block(step, out))
        now = target_stamp(target)
        if now != stamp:
            raise RegenerationFailed(
                f"the physics inputs of {target.name} changed while it ran (stamp {stamp} → {now}): nothing of it "
                "stamped; rerun once they settle"
            )
        for i, place in enumerate(target.places):
            path = root / place.doc
            block = "\n".join(blocks) if (i == 0 and blocks) else ("" if i == 0 else None)
            path.write_text(write_stamp(path.read_text(), place, target, stamp, block))
        report.stamps[target.name] = stamp
        report.wall_s[target.name] = time.monotonic() - t0
        print(f"    stamped {', '.join(sorted({p.doc for p in target.places}))} with {stamp} in "
              f"{report.wall_s[target.name]:.0f} s", file=echo, flush=True)
    print(f"done in {time.monotonic() - started:.0f} s", file=echo)
    return report


def _run_step(step: Step, root: Path, log: Path) -> str:
    """Run `step` in `root` on this interpreter; its stdout is returned and logged, its stderr shown."""
    argv = [sys.executable, "-m", "powderbot.controller.cli.main", *step.argv[1:]] if step.argv[0] == "powderbot" \
        else [sys.executable, *step.argv[1:]]
    log.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with log.open("w") as handle:
        handle.write(f"$ {step.text}\n")
        proc = subprocess.run(argv, cwd=root, stdout=subprocess.PIPE, text=True, env=env, check=False)
        handle.write(proc.stdout)
    if proc.returncode != 0:
        raise RegenerationFailed(f"`{step.text}` exited {proc.returncode} (its output: {log})")
    return proc.stdout


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.0f} min"

