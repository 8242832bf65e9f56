"""Simulated-lab results in docs/ carry the physics stamp they were made with, and it is the code's.

A stamp that differs from `physics_stamp()` fails here, naming the doc and the command that
regenerates it. Targets still listed in `regenerate.STALE_TARGETS` carry the marker `stale` and
are reported as expected failures until they are regenerated.
"""

from __future__ import annotations

import importlib.util
import io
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

ROOT = Path(__file__).resolve().parents[1]
CURRENT = stamps.physics_stamp()


def _stamps(doc: str, target: str) -> list[tuple[int, str]]:
    return [(line, stamp) for line, stamp, name in rg.stamps_in((ROOT / doc).read_text()) if name == target]


@pytest.mark.parametrize("target", rg.TARGETS, ids=lambda t: t.name)
def test_doc_stamp_matches_the_physics(target: rg.Target) -> None:
    for doc in dict.fromkeys(p.doc for p in target.places):
        for line, stamp in _stamps(doc, target.name):
            if stamp == CURRENT:
                continue
            if stamp == stamps.STALE_MARKER and target.name in rg.STALE_TARGETS:
                pytest.xfail(f"{doc}:{line}: {target.name} predates the current physics: run `{target.command}`")
            if stamp == stamps.STALE_MARKER:
                pytest.fail(f"{doc}:{line}: {target.name} is marked stale but is not in regenerate.STALE_TARGETS")
            pytest.fail(
                f"{doc}:{line}: {target.name} was made on physics {stamp}, the code's is {CURRENT}: "
                f"run `{target.command}`"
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
    assert f"physics stamp of this code: {CURRENT}" in out
    for target in rg.TARGETS:
        assert f"\n{target.name}: " in out


# The stamp itself: it moves with every physics input, and only with them.


def _copies(tmp_path: Path) -> tuple[Path, Path]:
    import powderbot.drivers.sim as sim
    import powderbot.models as models

    sim_dir, models_dir = tmp_path / "sim", tmp_path / "models"
    shutil.copytree(Path(sim.__file__).resolve().parent, sim_dir, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(Path(models.__file__).resolve().parent, models_dir, ignore=shutil.ignore_patterns("__pycache__"))
    return sim_dir, models_dir


def _stamp_of(sim_dir: Path, models_dir: Path, **kw: object) -> str:
    return stamps.physics_stamp(stamps.physics_inputs(sim_dir, models_dir, **kw))  # type: ignore[arg-type]


def test_a_copy_of_the_inputs_has_the_same_stamp(tmp_path: Path) -> None:
    assert _stamp_of(*_copies(tmp_path)) == CURRENT


def test_a_physics_constant_changes_the_stamp(tmp_path: Path) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    physics = sim_dir / "physics.py"
    text = physics.read_text()
    assert "PACKING_MEAN, PACKING_SD = 0.82, 0.08" in text
    physics.write_text(text.replace("PACKING_MEAN, PACKING_SD = 0.82, 0.08", "PACKING_MEAN, PACKING_SD = 0.83, 0.08"))
    assert _stamp_of(sim_dir, models_dir) != CURRENT


def test_a_comment_or_a_docstring_leaves_the_stamp(tmp_path: Path) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    physics = sim_dir / "physics.py"
    text = physics.read_text()
    assert text.startswith('"""Reduced-order, stochastic powder physics')
    edited = text.replace("Reduced-order, stochastic", "Stochastic, reduced-order", 1)
    edited = edited.replace("PACKING_MEAN, PACKING_SD = 0.82, 0.08", "PACKING_MEAN, PACKING_SD = 0.82, 0.08  # note")
    assert edited != text
    physics.write_text(edited)
    assert _stamp_of(sim_dir, models_dir) == CURRENT


@pytest.mark.parametrize("name", ["flip_random.onnx", "scoopmodel.onnx", "flip_load_bands.json"])
def test_a_shipped_model_changes_the_stamp(tmp_path: Path, name: str) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    with (models_dir / name).open("ab") as handle:
        handle.write(b" ")
    assert _stamp_of(sim_dir, models_dir) != CURRENT


def test_a_dem_record_changes_the_stamp(tmp_path: Path) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    with (sim_dir / "dem_data" / "calibration.json").open("a") as handle:
        handle.write("\n")
    assert _stamp_of(sim_dir, models_dir) != CURRENT


def test_a_material_or_a_balance_changes_the_stamp(tmp_path: Path) -> None:
    sim_dir, models_dir = _copies(tmp_path)
    library = builtin_library()
    powders = [library.get(name) for name in library.names()]
    denser = [replace(powders[0], bulk_density_g_per_cm3=2 * powders[0].bulk_density_g_per_cm3), *powders[1:]]
    assert _stamp_of(sim_dir, models_dir, materials=powders) == CURRENT
    assert _stamp_of(sim_dir, models_dir, materials=denser) != CURRENT
    noisier = {**SIM_SCALE_MODELS, "entris-ii": {**SIM_SCALE_MODELS["entris-ii"], "noise_mg": 0.06}}
    assert _stamp_of(sim_dir, models_dir, balances=noisier) != CURRENT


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
    assert ran == ["powderbot sim dem compare"] and report.stamp == CURRENT
    assert [s for _, s, _ in rg.stamps_in(text)] == [CURRENT, CURRENT]
    assert "`powderbot sim dem compare`:\n\n| x |" in text


def test_regenerate_stamps_nothing_when_the_physics_moves_under_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = _checkout(tmp_path)
    seen = iter(["aaaaaaaaaaaa", "bbbbbbbbbbbb"])
    monkeypatch.setattr(rg, "physics_stamp", lambda: next(seen))
    with pytest.raises(rg.RegenerationFailed, match="changed while demo ran"):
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
