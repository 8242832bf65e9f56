"""Simulated-lab results in docs/ carry the stamp of their target's physics inputs, and it is the code's.

A stamp that differs from its target's `target_stamp()` fails here, naming the doc and the command
that regenerates it. Targets still listed in `regenerate.STALE_TARGETS` carry the marker `stale`
and are reported as expected failures until they are regenerated. A target's stamp covers only
the inputs it reads: a DEM record stales the DEM comparison, not the whole-weighing experiments.
"""

from __future__ import annotations

import importlib.util
import io
import json
import shutil
from dataclasses import replace
from pathlib import Path

import pytest

from powderbot.controller.cli.main import build_parser
from powderbot.controller.cli.main import main as cli_main
from powderbot.controller.research import regenerate as rg
from powderbot.controller.research import stamps
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.settings import SIM_SCALE_MODELS
from tests import REPO

ROOT = REPO
INPUTS = stamps.physics_inputs()
CURRENT = {target.name: rg.target_stamp(target, INPUTS) for target in rg.TARGETS}


def _stamps(doc: str, target: str) -> list[tuple[int, str]]:
    return [(line, stamp) for line, stamp, name in rg.stamps_in((ROOT / doc).read_text()) if name == target]


@pytest.mark.parametrize("target", rg.TARGETS, ids=lambda t: t.name)
def test_doc_stamp_matches_the_physics(target: rg.Target) -> None:
    for doc in dict.fromkeys(p.doc for p in target.places):
        for line, stamp in _stamps(doc, target.name):
            if stamp == CURRENT[target.name]:
                continue
            if stamp == stamps.STALE_MARKER and target.name in rg.STALE_TARGETS:
                pytest.xfail(f"{doc}:{line}: {target.name} predates the current physics: run `{target.command}`")
            if stamp == stamps.STALE_MARKER:
                pytest.fail(f"{doc}:{line}: {target.name} is marked stale but is not in regenerate.STALE_TARGETS")
            pytest.fail(
                f"{doc}:{line}: {target.name} was made on inputs {stamp}, the code's are {CURRENT[target.name]} "
                f"({', '.join(target.inputs)}): run `{target.command}`"
            )


@pytest.mark.parametrize("target", rg.TARGETS, ids=lambda t: t.name)
def test_every_place_of_a_target_carries_its_stamp(target: rg.Target) -> None:
    for doc in dict.fromkeys(p.doc for p in target.places):
        lines = (ROOT / doc).read_text().splitlines()
        places = [p for p in target.places if p.doc == doc]
        assert len(_stamps(doc, target.name)) == len(places), f"{doc}: {target.name} has not one stamp a place"
        for place in places:
            at = rg._anchor_index(lines, place.anchor)
            assert at is not None, f"{doc}: no line starts {place.anchor!r} ({target.name})"
            near = lines[at + 1] if place.anchor.startswith("#") else lines[at - 1]
            assert rg._is_stamp_of(near, target.name), f"{doc}:{at + 1}: no stamp of {target.name} next to it"


def test_every_stamp_in_docs_stands_at_a_place_of_its_target() -> None:
    docs = {t.name: {p.doc for p in t.places} for t in rg.TARGETS}
    for path in sorted((ROOT / "docs").rglob("*.md")):
        doc = path.relative_to(ROOT).as_posix()
        for line, _, name in rg.stamps_in(path.read_text()):
            assert name in docs, f"{doc}:{line}: a stamp of {name!r}, which is no target"
            assert doc in docs[name], f"{doc}:{line}: {name} has no place in {doc}"


def test_stale_list_names_only_targets_still_stale() -> None:
    names = {t.name for t in rg.TARGETS}
    assert rg.STALE_TARGETS <= names, f"not targets: {sorted(rg.STALE_TARGETS - names)}"
    for target in rg.TARGETS:
        if target.name in rg.STALE_TARGETS:
            found = [s for doc in {p.doc for p in target.places} for _, s in _stamps(doc, target.name)]
            assert stamps.STALE_MARKER in found, f"{target.name} is regenerated: take it out of STALE_TARGETS"


def test_every_powderbot_step_parses_and_every_script_exists() -> None:
    parser = build_parser()
    for target in rg.TARGETS:
        for step in target.steps:
            if step.argv[0] == "powderbot":
                parser.parse_args(list(step.argv[1:]))  # a changed option exits 2 here
            elif step.argv[1] == "-m":
                assert importlib.util.find_spec(step.argv[2]) is not None, step.text
            else:
                assert (ROOT / step.argv[1]).is_file(), step.text


def test_list_shows_every_target_and_its_state(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["docs", "regenerate", "--list"]) == 0
    out = capsys.readouterr().out
    for target in rg.TARGETS:
        assert f"\n{target.name}: " in out
        assert f"  stamp of this code: {CURRENT[target.name]} (inputs: {', '.join(target.inputs)})" in out


def test_stamp_shows_every_target_and_every_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["docs", "stamp", "--json"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert {name: t["stamp"] for name, t in shown["targets"].items()} == CURRENT
    assert shown["inputs"] == dict(INPUTS.digests)
    assert "sim/spatula.py" in shown["targets"]["dem-compare"]["inputs"]  # physics imports it


# The stamps themselves: each moves with the inputs its target reads, and only with them.

WEIGHINGS = {"results", "robustness", "scoopmodel-jobs", "throughput", "throughput-ablation", "soak",
             "soak-under-load", "audio-settle"}  # whole weighings on the simulated lab
SCOOP_MODEL = {"scoopmodel-eval", "scoopmodel-curve", "scoopmodel-held-out"}
AUDIO_ONLY = {"audio-eval", "audio-curve", "audio-pour"}  # the synthesised sound alone
EVERY = set(CURRENT)


def _copies(tmp_path: Path) -> tuple[Path, Path]:
    import powderbot.drivers.sim as sim
    import powderbot.models as models

    sim_dir, models_dir = tmp_path / "sim", tmp_path / "models"
    shutil.copytree(Path(sim.__file__).resolve().parent, sim_dir, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(Path(models.__file__).resolve().parent, models_dir, ignore=shutil.ignore_patterns("__pycache__"))
    return sim_dir, models_dir


def _inputs_of(sim_dir: Path, models_dir: Path, **kw: object) -> stamps.PhysicsInputs:
    return stamps.physics_inputs(sim_dir, models_dir, **kw)  # type: ignore[arg-type]


def _stamps_of(sim_dir: Path, models_dir: Path, **kw: object) -> dict[str, str]:
    inputs = _inputs_of(sim_dir, models_dir, **kw)
    return {target.name: rg.target_stamp(target, inputs) for target in rg.TARGETS}


def _changed(sim_dir: Path, models_dir: Path, **kw: object) -> set[str]:
    """The targets whose stamp the copies (edited) no longer share with the code."""
    now = _stamps_of(sim_dir, models_dir, **kw)
    return {name for name in CURRENT if now[name] != CURRENT[name]}


def _append(path: Path, data: bytes) -> None:
    with path.open("ab") as handle:
        handle.write(data)


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text, f"{path.name}: {old!r} is gone: update this test"
    path.write_text(text.replace(old, new, 1))


def test_a_copy_of_the_inputs_has_the_same_stamps(tmp_path: Path) -> None:
    assert _stamps_of(*_copies(tmp_path)) == CURRENT


def test_the_combined_stamp_of_every_input_is_the_plain_hash(tmp_path: Path) -> None:
    inputs = _inputs_of(*_copies(tmp_path))
    assert stamps.stamp_of(inputs.digests) == stamps.stamp_of(INPUTS.digests)
    assert inputs.stamp(["*"]) == stamps.stamp_of(INPUTS.digests)


def test_a_physics_constant_changes_every_stamp(tmp_path: Path) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    _edit(sim_dir / "physics.py", "PACKING_MEAN, PACKING_SD = 0.82, 0.08", "PACKING_MEAN, PACKING_SD = 0.83, 0.08")
    assert _changed(sim_dir, models_dir) == EVERY  # every target reads the scoop and dispensing laws


def test_a_comment_or_a_docstring_leaves_the_stamps(tmp_path: Path) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    physics = sim_dir / "physics.py"
    text = physics.read_text()
    assert text.startswith('"""Reduced-order, stochastic powder physics')
    edited = text.replace("Reduced-order, stochastic", "Stochastic, reduced-order", 1)
    edited = edited.replace("PACKING_MEAN, PACKING_SD = 0.82, 0.08", "PACKING_MEAN, PACKING_SD = 0.82, 0.08  # note")
    assert edited != text
    physics.write_text(edited)
    assert _stamps_of(sim_dir, models_dir) == CURRENT


def test_a_resolution_record_stales_the_dem_comparison_only(tmp_path: Path) -> None:
    """What a resolution-study run appending a record does: `sim dem compare` reads it, no weighing does."""
    sim_dir, models_dir = _copies(tmp_path)
    _append(sim_dir / "dem_data" / "resolution.jsonl", b'{"powder": "SiO2"}\n')
    assert _changed(sim_dir, models_dir) == {"dem-compare"}
    docs = _doc_stamps()
    assert docs["results"] == CURRENT["results"] == _stamps_of(sim_dir, models_dir)["results"]


@pytest.mark.parametrize("name", ["calibration.json", "heap.jsonl", "scoop.csv", "scoop.jsonl", "new_run.jsonl"])
def test_any_dem_record_stales_the_dem_comparison_only(tmp_path: Path, name: str) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    _append(sim_dir / "dem_data" / name, b"\n")
    assert _changed(sim_dir, models_dir) == {"dem-compare"}


@pytest.mark.parametrize(
    ("name", "stales"),
    [
        ("flip_random.onnx", WEIGHINGS | {"policy-accuracy"}),
        ("flip_load_bands.json", WEIGHINGS),
        ("scoopmodel.onnx", WEIGHINGS - {"audio-settle"} | SCOOP_MODEL),  # the audio bench plans no strokes
        ("audio_sumgru.onnx", {"audio-pour", "audio-settle"}),
    ],
)
def test_a_shipped_model_stales_the_targets_that_run_it(tmp_path: Path, name: str, stales: set[str]) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    _append(models_dir / name, b" ")
    assert _changed(sim_dir, models_dir) == stales


def test_the_flip_policy_stales_results_and_policy_accuracy_not_the_dem_comparison(tmp_path: Path) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    _append(models_dir / "flip_random.onnx", b" ")
    changed = _changed(sim_dir, models_dir)
    assert {"results", "policy-accuracy"} <= changed and "dem-compare" not in changed


@pytest.mark.parametrize(
    ("module", "stales"),
    [
        ("spatula.py", EVERY),  # physics imports the spatula's geometry: it reaches every law
        ("world.py", WEIGHINGS),  # the whole lab's, not the laws' or the bed's
        ("bed.py", WEIGHINGS | SCOOP_MODEL),  # the carved bed the scoop model's strokes scoop from
        ("microphone.py", AUDIO_ONLY | WEIGHINGS),
        ("scale.py", WEIGHINGS),
    ],
)
def test_a_lab_module_stales_the_targets_that_read_it(tmp_path: Path, module: str, stales: set[str]) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    _append(sim_dir / module, b"\n_EDITED_BY_THE_TEST = 1\n")
    assert _changed(sim_dir, models_dir) == stales


@pytest.mark.parametrize(
    "statement",
    ["from powderbot.drivers.sim import world", "import powderbot.drivers.sim.world", "from .world import PowderWorld"],
)
def test_a_module_a_target_reads_brings_what_it_imports(tmp_path: Path, statement: str) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    dem = rg.target_named("dem-compare")
    assert "sim/world.py" not in _inputs_of(sim_dir, models_dir).select(dem.inputs)
    _append(sim_dir / "physics.py", f"\n\ndef _late() -> None:\n    {statement}\n".encode())
    assert "sim/world.py" in _inputs_of(sim_dir, models_dir).select(dem.inputs)


def test_a_material_or_a_balance_changes_the_stamps_that_read_it(tmp_path: Path) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    library = builtin_library()
    powders = [library.get(name) for name in library.names()]
    denser = [replace(powders[0], bulk_density_g_per_cm3=2 * powders[0].bulk_density_g_per_cm3), *powders[1:]]
    assert _stamps_of(sim_dir, models_dir, materials=powders) == CURRENT
    assert _changed(sim_dir, models_dir, materials=denser) == EVERY
    noisier = {**SIM_SCALE_MODELS, "entris-ii": {**SIM_SCALE_MODELS["entris-ii"], "noise_mg": 0.06}}
    assert _changed(sim_dir, models_dir, balances=noisier) == WEIGHINGS | {"policy-accuracy"}


def _unread(inputs: stamps.PhysicsInputs) -> set[str]:
    read = {label for target in rg.TARGETS for label in inputs.select(target.inputs)}
    return set(inputs.digests) - read


def test_every_input_is_read_by_some_target(tmp_path: Path) -> None:
    assert not _unread(INPUTS), "inputs no target declares: add them to the targets that read them"
    sim_dir, models_dir = _copies(tmp_path)
    _append(models_dir / "new_model.onnx", b"onnx")  # a model shipped and declared nowhere is caught
    assert _unread(_inputs_of(sim_dir, models_dir)) == {"models/new_model.onnx"}


def test_an_input_a_target_names_must_exist(tmp_path: Path) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    (models_dir / "audio_sumgru.onnx").unlink()
    with pytest.raises(ValueError, match="no physics input matches 'models/audio_sumgru.onnx'"):
        _stamps_of(sim_dir, models_dir)


def _doc_stamps() -> dict[str, str]:
    """Each target's stamp in the docs (its first place's)."""
    found: dict[str, str] = {}
    for target in rg.TARGETS:
        for doc in dict.fromkeys(p.doc for p in target.places):
            for _, stamp in _stamps(doc, target.name):
                found.setdefault(target.name, stamp)
    return found


# Writing stamps and generated blocks into a doc.

DOC = """# Title

Intro.

## Section

Paragraph one.

Anchor paragraph starts here
and goes on.
"""
TARGET = rg.Target(
    "demo",
    (rg.Place("docs/demo.md", "## Section"), rg.Place("docs/demo.md", "Anchor paragraph starts")),
    (rg.Step(("powderbot", "sim", "dem", "compare"), output="markdown"),),
    1,
    "test",
    "a demo",
    (rg.PHYSICS, rg.MATERIALS, rg.DEM_RECORDS),
)


def test_a_stamp_goes_after_a_heading_and_before_a_paragraph() -> None:
    text = rg.write_stamp(DOC, TARGET.places[0], TARGET, "abc123", "| a |\n|---|\n| 1 |")
    text = rg.write_stamp(text, TARGET.places[1], TARGET, "abc123")
    lines = text.splitlines()
    at = lines.index("## Section")
    assert lines[at + 1] == stamps.stamp_line("abc123", "demo")
    assert lines[at + 2] == rg.BLOCK_BEGIN.format(command=TARGET.command)
    assert lines[at + 3 : at + 6] == ["| a |", "|---|", "| 1 |"]
    anchor = next(i for i, line in enumerate(lines) if line.startswith("Anchor paragraph"))
    assert lines[anchor - 1] == stamps.stamp_line("abc123", "demo")
    assert [s for _, s, _ in rg.stamps_in(text)] == ["abc123", "abc123"]


def test_a_paragraph_block_follows_the_paragraph_and_is_replaced_in_place() -> None:
    once = rg.write_stamp(DOC, TARGET.places[1], TARGET, "abc123", "first")
    assert once.splitlines()[-7:] == [
        stamps.stamp_line("abc123", "demo"),
        "Anchor paragraph starts here",
        "and goes on.",
        "",
        rg.BLOCK_BEGIN.format(command=TARGET.command),
        "first",
        rg.BLOCK_END.format(command=TARGET.command),
    ]
    again = rg.write_stamp(once, TARGET.places[1], TARGET, "def456", "second")
    assert again == once.replace("abc123", "def456").replace("first", "second")


def test_restamping_replaces_the_stamp_and_the_block() -> None:
    once = rg.write_stamp(DOC, TARGET.places[0], TARGET, "abc123", "old output")
    kept = rg.write_stamp(once, TARGET.places[0], TARGET, "def456")
    assert "old output" in kept and "abc123" not in kept and kept.count("physics-stamp") == 1
    twice = rg.write_stamp(once, TARGET.places[0], TARGET, "def456", "new output")
    assert "old output" not in twice and "new output" in twice and twice.count("begin output") == 1
    cleared = rg.write_stamp(twice, TARGET.places[0], TARGET, "def456", "")
    assert "new output" not in cleared and "begin output" not in cleared


def test_a_missing_heading_is_appended_and_a_missing_paragraph_refused() -> None:
    text = rg.write_stamp("# Title\n", TARGET.places[0], TARGET, "abc123")
    assert text.splitlines()[-2:] == ["## Section", stamps.stamp_line("abc123", "demo")]
    with pytest.raises(Exception, match="no line starts 'Anchor paragraph starts'"):
        rg.write_stamp("# Title\n", TARGET.places[1], TARGET, "abc123")


def _checkout(tmp_path: Path) -> Path:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "demo.md").write_text(DOC)
    return tmp_path


def test_regenerate_runs_the_steps_then_stamps_the_places(tmp_path: Path) -> None:
    root = _checkout(tmp_path)
    ran: list[str] = []

    def fake(step: rg.Step, where: Path, log: Path) -> str:
        ran.append(step.text)
        assert where == root
        return "| x |\n|---|\n| 2 |\n"

    report = rg.regenerate([TARGET], root, log_dir=tmp_path / "logs", echo=io.StringIO(), runner=fake)
    text = (root / "docs" / "demo.md").read_text()
    assert ran == ["powderbot sim dem compare"] and report.stamps == {"demo": CURRENT["dem-compare"]}
    assert [s for _, s, _ in rg.stamps_in(text)] == [CURRENT["dem-compare"]] * 2
    assert "`powderbot sim dem compare`:\n\n| x |" in text


def test_regenerate_stamps_nothing_when_the_physics_moves_under_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = _checkout(tmp_path)
    seen = iter(["aaaaaaaaaaaa", "bbbbbbbbbbbb"])
    monkeypatch.setattr(rg, "target_stamp", lambda target, inputs=None: next(seen))
    with pytest.raises(rg.RegenerationFailed, match="inputs of demo changed while it ran"):
        rg.regenerate([TARGET], root, log_dir=tmp_path / "logs", echo=io.StringIO(), runner=lambda *a: "out")
    assert (root / "docs" / "demo.md").read_text() == DOC


def test_a_failing_command_stops_the_run(tmp_path: Path) -> None:
    root = _checkout(tmp_path)
    step = rg.Step(("python", "-c", "import sys; print('partial'); sys.exit(3)"), output="text")
    failing = replace(TARGET, steps=(step,))
    with pytest.raises(rg.RegenerationFailed, match="exited 3"):
        rg.regenerate([failing], root, log_dir=tmp_path / "logs", echo=io.StringIO())
    assert (root / "docs" / "demo.md").read_text() == DOC
    assert "partial" in (tmp_path / "logs" / "demo-1.log").read_text()
