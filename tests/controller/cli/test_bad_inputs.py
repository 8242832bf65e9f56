"""Every bad command line and bad lab value is exit 2 with one line on stderr, before anything runs.

Two families, each run in-process through `main(argv)` (no subprocess, no wall-clock verdict):

- `CLI_CASES`: hand-written bad options for every command: out-of-range numbers, non-numbers,
  files that are missing or are folders, bad choices, bad URLs, bad fault strings.
- `LAB_CASES`: one lab file per bad value, fed to `weigh --lab`. Most come from the lab schema
  itself: every bounded numeric field of every section (and of every device driver's settings)
  set just outside its bound; the rest are the cases a probe found (a rack vial outside the safe
  zone, powder above the container's rim, a negative velocity, bad TOML, …). A lab file is
  refused while the command line is parsed (`argument --lab:`), so nothing is built or moved.

Held to: exit status 2, exactly one line on stderr, no traceback.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pydantic import BaseModel

from powderbot.controller.cli.common import schema_bounds
from powderbot.controller.cli.main import main
from powderbot.controller.lab import config as lab_config
from powderbot.drivers import settings as drv
from powderbot.drivers.faults import FaultsConfig
from powderbot.drivers.lab import geometry

WEIGH = ["weigh", "--material", "flour", "--target-mg", "15"]
POUR = ["sim", "pour", "--material", "flour", "--actions", "10,0"]
U = ["--url", "http://127.0.0.1:9"]  # nothing listens: a case that got as far as a request would fail


pytestmark = pytest.mark.usefixtures("restore_logging")


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("bad")
    (tmp / "folder").mkdir()
    (tmp / "binary.toml").write_bytes(b"\xff\xfe\x00garbage")
    (tmp / "notoml.toml").write_text("[[[ not toml")
    (tmp / "nomaterial.toml").write_text('name = "x"\n')
    (tmp / "badmaterial.toml").write_text('[[material]]\nname = "x"\nbulk_density_g_ml = -1\n')
    (tmp / "a_file").write_text("x")
    (tmp / "empty_token").write_text("")
    return {p.name: p for p in tmp.iterdir()}


def _f(name: str) -> str:
    return f"{{{name}}}"  # filled in from the `files` fixture


# --- the command line -------------------------------------------------------------------------

CLI_CASES: list[list[str]] = [
    # weigh
    *[[*WEIGH[:3], "--target-mg", v] for v in ("-5", "0", "nan", "inf", "abc", "1e9", "60", "1")],
    *[[*WEIGH, "--tolerance-mg", v] for v in ("-1", "0", "1e6", "nan")],
    *[[*WEIGH, "--container-mass-g", v] for v in ("1e9", "-1", "0", "nan", "2000")],
    *[[*WEIGH, "--seed", v] for v in ("-1", str(2**32), "x", "1.5")],
    *[[*WEIGH, "--vials", v] for v in ("0", "-1", "9", "x")],
    [*WEIGH, "--mode", "bogus"], [*WEIGH, "--scoop-planner", "bogus"], [*WEIGH, "--record-frames", "bogus"],
    ["weigh", "--material", "unobtainium", "--target-mg", "15"],
    [*WEIGH, "--lab", "/no/such/lab.toml"], [*WEIGH, "--lab", _f("folder")], [*WEIGH, "--lab", _f("binary.toml")],
    [*WEIGH, "--lab", _f("notoml.toml")], [*WEIGH, "--materials", "/no/such.toml"],
    [*WEIGH, "--materials", _f("notoml.toml")], [*WEIGH, "--materials", _f("nomaterial.toml")],
    [*WEIGH, "--materials", _f("badmaterial.toml")], [*WEIGH, "--materials", _f("folder")],
    [*WEIGH, "--db", _f("folder")],
    ["weigh", "--target-mg", "15"],
    # sim
    *[["sim", "scoop", "--material", "flour", "--pitch-deg", v] for v in ("100", "-5", "nan")],
    *[["sim", "scoop", "--material", "flour", "--depth-mm", v] for v in ("0", "500")],
    *[["sim", "scoop", "--material", "flour", "--length-mm", v] for v in ("0", "-1", "1000")],
    *[["sim", "scoop", "--material", "flour", "--trials", v] for v in ("0", "-3", "x")],
    *[["sim", "scoop", "--material", "flour", "--lux", v] for v in ("0", "-1", "1e9")],
    ["sim", "scoop", "--material", "flour", "--seed", "-1"], ["sim", "scoop", "--material", "bogus"],
    ["sim", "scoop", "--material", "flour", "--lab", "/no/lab.toml"],
    *[[*POUR, "--velocity", v] for v in ("0", "2", "-0.1")],
    [*POUR, "--start-pitch-deg", "100"], [*POUR, "--pitch-deg", "91"],
    ["sim", "pour", "--material", "flour", "--actions", "bogus"],
    ["sim", "pour", "--material", "flour", "--actions", ";"],
    ["sim", "grid", "--trials", "0"], ["sim", "grid", "--seed", "-1"], ["sim", "grid", "--lab", "/no/lab.toml"],
    ["sim", "dem", "sweep", "--workers", "0"], ["sim", "dem", "sweep", "--seeds", "0"],
    ["sim", "dem", "calibrate", "--timeout", "0"], ["sim", "dem", "resolution", "--scale", "2"],
    ["sim", "dem", "compare", "--data", "/no/such/folder"], ["sim", "dem", "compare", "--data", _f("folder")],
    # doctor
    ["doctor", "--lab", "/no/lab.toml"], ["doctor", "--lab", _f("notoml.toml")],
    # emulate
    *[["emulate", "balance", "--protocol", "mtsics", *a] for a in (
        ["--capacity-g", "0"], ["--capacity-g", "nan"], ["--unit", "lb"], ["--settle-s", "-1"], ["--mass-mg", "1e12"],
        ["--tcp", "70000"], ["--load-rate-mg-s", "inf"], ["--load-rate-mg-s", "10", "--load-until-mg", "-5"],
        ["--faults", "scale_melts=1"], ["--faults", "scale_nan=0.1,scale_nan=0.9"], ["--faults", "scale_nan=2"],
    )],
    ["emulate", "balance", "--protocol", "rs232"],
    *[["emulate", "gripper", *a] for a in (
        ["--device-id", "300"], ["--device-id", "-1"], ["--object-position", "256"], ["--faults", "bogus"],
        ["--fault-seed", "-1"], ["--faults", "gripper_fault=x"],
    )],
    # fill
    ["fill", "/no/image.png"], ["fill", _f("folder")],
    *[["fill", _f("a_file"), *a] for a in (
        ["--tau", "0"], ["--tau", "1000"], ["--spoon-roi", "bogus"], ["--container-roi", "1,2,3"],
        ["--lab", "/no/lab.toml"],
    )],
    # record-frames / play-frames
    ["record-frames", "out.bag"], ["record-frames", "o.db3", "--frames", "0"], ["record-frames", "o.db3", "--fps", "0"],
    ["record-frames", "o.db3", "--fps", "1000"], ["record-frames", "o.db3", "--lux", "0"],
    ["play-frames", "/no/such.db3"], ["play-frames", _f("folder")],
    # policy
    ["policy", "train", "--timesteps", "0"], ["policy", "train", "--dual-share", "2"],
    ["policy", "train", "--seed", "-1"],
    ["policy", "train", "--randomise", "bogus"], ["policy", "train", "--held-out-seed", "x"],
    ["policy", "train", "--eval-episodes", "x"], ["policy", "train", "--loads", "bogus"],
    ["policy", "train", "--algorithm", "dqn"], ["policy", "train", "--net-arch", "0"],
    ["policy", "train", "--net-arch", "x"], ["policy", "train", "--max-wall-s", "0"],
    ["policy", "train", "--max-cpu-s", "nan"], ["policy", "train", "--resume", "/no/run"],
    ["policy", "train", "--algorithm", "recurrent-ppo", "--memory"],
    ["policy", "eval", "--material", "flour", "--target-mg", "-1"],
    ["policy", "eval", "--material", "flour", "--target-mg", "15", "--episodes", "0"],
    ["policy", "eval", "--material", "bogus", "--target-mg", "15"],
    ["policy", "eval", "--material", "flour", "--target-mg", "15", "--speed", "warp"],
    ["policy", "held-out", "--episodes", "x"], ["policy", "held-out", "--held-out-seed", "-1"],
    ["policy", "held-out", "--model", "/no/model.onnx"], ["policy", "held-out", "--no-fixed"],
    # statechart
    ["statechart", "--format", "bogus"], ["statechart", "--out", _f("folder")], ["statechart", "--active", "bogus"],
    ["statechart", "--path", "off,bogus"], ["statechart", "--format", "png"],
    ["statechart", "--out", str(Path("{a_file}") / "x.svg")],
    # daemon
    *[["daemon", "--speedup", v] for v in ("1e-300", "0", "-1", "nan", "1e9")],
    ["daemon", "--port", "70000"], ["daemon", "--port", "x"], ["daemon", "--token", "a b"],
    ["daemon", "--token-file", "/no/token"], ["daemon", "--token-file", _f("empty_token")],
    ["daemon", "--faults", "bogus"], ["daemon", "--lab", "/no/lab.toml"], ["daemon", "--log-level", "LOUD"],
    ["daemon", "--fault-seed", "-1"], ["daemon", "--materials", "/no/m.toml"],
    # the daemon's clients
    ["submit", "--material", "flour", "--target-mg", "nan", *U],
    ["submit", "--material", "flour", "--vials", "5,x", *U],
    ["submit", "--material", "flour", "--vials", "5,-1", *U],
    ["submit", "--material", "flour", "--target-mg", "15", "--tolerance-mg", "inf", *U],
    ["submit", "--material", "flour", "--target-mg", "15", "--mode", "bogus", *U],
    ["submit", "--material", "flour", "--target-mg", "15", "--seed", "-1", *U],
    ["submit", "--material", "flour", "--target-mg", "15", "--url", "notaurl"],
    ["jobs", "--limit", "-1", *U], ["jobs", "--limit", "x", *U], ["jobs", "--url", "ftp://x"],
    ["job", "--url", "http://"], ["cancel", "abc", "--url", "http://127.0.0.1:99999"],
    ["hold", "--url", "127.0.0.1:8765"], ["resume", "--url", "http://[::1"], ["abort", "--url", "notaurl"],
    ["watch", "--url", "x"], ["refill", "--material", "flour", "--mass-g", "-1", *U],
    ["refill", "--material", "flour", "--mass-g", "1e9", *U], ["plot", "abc", "--url", "notaurl"],
    ["hold", "--token", "a b", *U],
    # replay
    ["replay", "/no/session"], ["replay", _f("folder"), "--lab", "/no/lab.toml"],
    # calibrate, experiment
    ["calibrate", "fill", "--trials", "0"], ["calibrate", "fill", "--workers", "0"],
    ["calibrate", "fill", "--resolution", "0"], ["calibrate", "fill", "--seed", "-1"],
    ["calibrate", "lighting", "--t-empty", "200"], ["calibrate", "lighting", "--t-empty", "-1"],
    ["calibrate", "fill", "--lab", "/no/lab.toml"], ["calibrate", "fill", "--materials", _f("notoml.toml")],
    ["experiment", "bogus"], ["experiment", "all", "--runs", "0"], ["experiment", "session", "--jobs", "0"],
    ["experiment", "session", "--target-mg", "-5"], ["experiment", "session", "--container-g", "-1"],
    ["experiment", "all", "--workers", "0"], ["experiment", "grid-search", "--trials", "0"],
    # sila
    ["sila", "--uuid", "x"], ["sila", "--port", "70000"], ["sila", "--url", "notaurl"], ["sila", "--seed", "-1"],
    # audio
    ["audio", "dataset", "--clips-per-powder", "0"], ["audio", "dataset", "--seed", "-1"],
    ["audio", "dataset", "--materials", "/no/m.toml"], ["audio", "train", "--epochs", "0"],
    ["audio", "train", "--lr", "0"], ["audio", "train", "--max-seconds", "0"],
    ["audio", "eval", "--protocol", "bogus"], ["audio", "eval", "--curve-size", "0"],
    ["audio", "eval", "--epochs", "0"],
    ["audio", "eval", "--side-epochs", "0"], ["audio", "pour", "--max-target-mg", "-5"],
    ["audio", "pour", "--min-target-mg", "50", "--max-target-mg", "40"], ["audio", "pour", "--trials", "0"],
    ["audio", "pour", "--model", "/no/model.onnx"],
    # scoopmodel
    ["scoopmodel", "data", "--per-material", "0"], ["scoopmodel", "data", "--seed", "-1"],
    ["scoopmodel", "train", "--epochs", "0"], ["scoopmodel", "eval", "--trials", "0"],
    ["scoopmodel", "jobs", "--seeds", "0"], ["scoopmodel", "jobs", "--first-seed", "-1"],
    ["scoopmodel", "jobs", "--target-mg", "0"], ["scoopmodel", "data", "--lab", "/no/lab.toml"],
    # soak
    ["soak", "--jobs", "0"], ["soak", "--speedup", "0"], ["soak", "--time-limit-s", "-1"],
    ["soak", "--faults", "bogus"],
    ["soak", "--lab", "/no/lab.toml"], ["soak", "--seed", "-1"],
    # docs
    ["docs"], ["docs", "bogus"], ["docs", "regenerate", "--only", "nope"], ["docs", "regenerate", "--only"],
    ["docs", "regenerate", "--list", "--checkout", _f("folder")], ["docs", "stamp", "--inputs"],
    # no command at all, an unknown one
    ["bogus"],
]


def _fill(argv: list[str], files: dict[str, Path]) -> list[str]:
    out = []
    for arg in argv:
        for name, path in files.items():
            arg = arg.replace("{" + name + "}", str(path))
        out.append(arg)
    return out


def run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 2
    return code, capsys.readouterr().err


def assert_refused(argv: list[str], code: int, err: str) -> None:
    lines = err.strip().splitlines()
    assert code == 2, f"{argv}: exit {code}; stderr: {err}"
    assert len(lines) == 1, f"{argv}: {len(lines)} lines on stderr:\n{err}"
    assert "Traceback" not in err and "error" in lines[0], f"{argv}: {err}"


@pytest.mark.parametrize("argv", CLI_CASES, ids=lambda a: " ".join(a)[:80])
def test_a_bad_command_line_is_exit_2_in_one_line(
    argv: list[str], files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    argv = _fill(argv, files)
    code, err = run(argv, capsys)
    assert_refused(argv, code, err)


def test_policy_train_without_the_train_extra_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from powderbot.controller.cli import policy

    monkeypatch.setattr(policy, "TRAIN_MODULES", ("torch", "a_module_that_is_not_installed"))
    code, err = run(["policy", "train", "--timesteps", "10"], capsys)
    assert_refused(["policy", "train"], code, err)
    assert "a_module_that_is_not_installed" in err and "'train' extra" in err


@pytest.mark.parametrize("command", ["calibrate", "sweep", "resolution"])
def test_a_dem_run_without_liggghts_is_one_line(
    command: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from powderbot.controller.research.experiments.dem import runner

    monkeypatch.setattr(runner, "LIGGGHTS", "liggghts-that-is-not-installed")
    code, err = run(["sim", "dem", command], capsys)
    assert_refused(["sim", "dem", command], code, err)
    assert "LIGGGHTS" in err


# --- the lab file -----------------------------------------------------------------------------

def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value == math.inf else repr(value))
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(value)


def dump_toml(data: dict[str, Any]) -> str:
    """TOML for a lab dict: top-level keys, then [tables] and [a.b] sub-tables."""
    out: list[str] = []

    def table(prefix: str, body: dict[str, Any]) -> None:
        scalars = {k: v for k, v in body.items() if not isinstance(v, dict) or prefix == "locations"}
        if prefix:
            out.append(f"[{prefix}]")
        out.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
        for k, v in body.items():
            if isinstance(v, dict) and prefix != "locations":
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", data)
    return "\n".join(out) + "\n"


BASE: dict[str, Any] = tomllib.loads(lab_config.default_lab_text())


def _with(path: tuple[str, ...], value: Any, base: dict[str, Any] | None = None) -> dict[str, Any]:
    import copy

    data = copy.deepcopy(base or BASE)
    node = data
    for key in path[:-1]:
        node = node.setdefault(key, {})
    node[path[-1]] = value
    return data


def _beyond(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool, integer: bool, flip: bool) -> Any:
    """A value just outside the field's range: below its floor or above its ceiling (alternately)."""
    below = None if lo is None else (lo if lo_open else lo - max(1.0, abs(lo)))
    above = None if hi is None else (hi if hi_open else hi + max(1.0, abs(hi)))
    value = (above if above is not None else below) if flip else (below if below is not None else above)
    assert value is not None
    return int(value) if integer else float(value)


def _numeric_fields(model: type[BaseModel]) -> Iterator[tuple[str, bool]]:
    for name, info in model.model_fields.items():
        if info.exclude:
            continue
        lo, hi, _, _ = schema_bounds(model, name)
        if lo is None and hi is None:
            continue
        integer = info.annotation in (int, int | None)
        yield name, integer


SECTIONS: dict[tuple[str, ...], type[BaseModel]] = {
    ("fill",): lab_config.FillConfig,
    ("scoop",): lab_config.ScoopConfig,
    ("dispense",): lab_config.DispenseConfig,
    ("velocity",): lab_config.VelocityConfig,
    ("throughput",): lab_config.ThroughputConfig,
    ("audio",): lab_config.AudioSettleConfig,
    ("watchdogs",): lab_config.WatchdogConfig,
    ("daemon",): lab_config.DaemonConfig,
    ("faults",): FaultsConfig,
    ("sim",): geometry.SimConfig,
    ("container",): geometry.ContainerGeometry,
    ("camera",): geometry.CameraConfig,
    ("camera", "spoon_roi"): geometry.Roi,
    ("safe_zone",): geometry.SafeZone,
    ("locations", "home"): geometry.PoseConfig,
}
DEVICES: dict[str, list[type[BaseModel]]] = {
    "arm": [drv.FrankyArmSettings],
    "gripper": [drv.RobotiqRtuSettings],
    "scale": [drv.SimScaleSettings, drv.SartoriusSbiSettings, drv.FisherbrandSettings, drv.MtSicsSettings],
    "camera": [drv.SimCameraSettings, drv.RealSenseSettings],
    "microphone": [drv.SimMicrophoneSettings, drv.SoundDeviceMicrophoneSettings],
}


def _schema_cases() -> list[tuple[str, dict[str, Any]]]:
    cases: list[tuple[str, dict[str, Any]]] = []
    flip = False
    for path, model in SECTIONS.items():
        for name, integer in _numeric_fields(model):
            flip = not flip
            value = _beyond(*schema_bounds(model, name), integer, flip)
            cases.append((f"[{'.'.join(path)}] {name} = {value}", _with((*path, name), value)))
    for role, models in DEVICES.items():
        for model in models:
            driver = model.model_fields["driver"].default
            if driver is None or not isinstance(driver, str):
                driver = model.model_fields["driver"].annotation.__args__[0]  # type: ignore[union-attr]
            for name, integer in _numeric_fields(model):
                flip = not flip
                value = _beyond(*schema_bounds(model, name), integer, flip)
                table = {"driver": driver, name: value}
                cases.append((f"[devices.{role}] driver={driver} {name} = {value}", _with(("devices", role), table)))
    return cases


VIALS = BASE["locations"]["vials"]
LAB_HAND_CASES: list[tuple[str, dict[str, Any] | str]] = [
    ("a rack vial outside the safe zone",
     _with(("locations", "vials"), [*VIALS[:3], {"x_m": 0.90, "y_m": 0.18, "z_m": 0.16}, *VIALS[4:]])),
    ("a rack vial below the zone floor", _with(("locations", "vials"), [{"x_m": 0.6, "y_m": 0.18, "z_m": 0.01}])),
    ("a rack of 97 vials", _with(("locations", "vials"), [VIALS[0]] * 97)),
    ("powder above the container's rim", _with(("sim", "fill_height_mm"), 45.0)),
    ("[sim] fill_height_mm = 1e6", _with(("sim", "fill_height_mm"), 1e6)),
    ("[scoop] t_empty = -5", _with(("scoop", "t_empty"), -5.0)),
    ("a scoop deeper than the container",
     _with(("container", "depth_mm"), 15.0, _with(("sim", "fill_height_mm"), 10.0))),
    ("a negative slow velocity", _with(("velocity", "slow"), [-0.25, 0.15, 0.15])),
    ("a fast jerk above 1", _with(("velocity", "fast"), [0.4, 0.22, 1.5])),
    ("a transfer velocity of 0", _with(("velocity", "transfer"), [0.0, 0.13, 0.05])),
    ("a stiffness beyond the FR3's", _with(("velocity", "scoop_stiffness"), [600, 600, 6000, 40, 40, 40])),
    ("a negative torsional stiffness", _with(("velocity", "scoop_stiffness"), [600, 600, 600, 40, -40, 40])),
    ("unladen dynamics of 2", _with(("throughput", "unladen"), [2.0, 0.5, 0.4])),
    ("[sim] speedup = 1e-300", _with(("sim", "speedup"), 1e-300)),
    ("a NaN safe zone", _with(("safe_zone", "z_max_m"), math.nan)),
    ("an infinite tolerance", _with(("dispense", "tolerance_mg"), math.inf)),
    ("a number as a string", _with(("dispense", "tolerance_mg"), "two")),
    ("an unknown key", _with(("dispense", "tolerence_mg"), 2.0)),
    ("an unknown section", _with(("dispensing",), {"tolerance_mg": 2.0})),
    ("an unknown scale driver", _with(("devices", "scale"), {"driver": "ohaus-ranger"})),
    ("a real arm and no camera table", {k: v for k, v in _with(("devices", "arm"), {"driver": "franky"}).items()}),
    ("a pitch range upside down", _with(("scoop", "pitch_min_deg"), 70.0)),
    ("t_empty above t_clumps", _with(("scoop", "t_empty"), 30.0)),
    ("a target range upside down", _with(("dispense", "target_min_mg"), 60.0)),
    ("a safe zone upside down", _with(("safe_zone", "x_min_m"), 0.80)),
    ("an ROI outside the frame", _with(("camera", "spoon_roi"), {"x": 600, "y": 220, "w": 90, "h": 55})),
    ("a transit height above the zone", _with(("locations", "transit_z_m"), 0.9)),
    ("a fault rate above one", _with(("faults", "scale_nan"), 1.5)),
    ("an unknown planner", _with(("scoop", "planner"), "magic")),
    ("an unknown audio settle", _with(("audio", "settle"), "sometimes")),
    ("audio settle with the wrong sample rate",
     _with(("devices", "microphone"), {"driver": "sim", "sample_rate_hz": 48000},
           _with(("audio", "settle"), "shorten"))),
    ("a daemon token shorter than 16", _with(("daemon", "token"), "short")),
    ("a missing [locations]", {k: v for k, v in BASE.items() if k != "locations"}),
    ("not TOML", "[[[ this is not toml"),
    ("an empty file", ""),
]


def _lab_cases() -> list[tuple[str, dict[str, Any] | str]]:
    return [*LAB_HAND_CASES, *_schema_cases()]


LAB_CASES = _lab_cases()
# the real arm's case must really lack a camera table to test that validator
_NO_CAMERA = LAB_CASES[[name for name, _ in LAB_CASES].index("a real arm and no camera table")][1]
assert isinstance(_NO_CAMERA, dict)
del _NO_CAMERA["devices"]["camera"]


@pytest.mark.parametrize("case", LAB_CASES, ids=[name[:80] for name, _ in LAB_CASES])
def test_a_bad_lab_value_is_exit_2_in_one_line_before_anything_runs(
    case: tuple[str, dict[str, Any] | str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    name, data = case
    lab = tmp_path / "lab.toml"
    lab.write_text(data if isinstance(data, str) else dump_toml(data))
    argv = [*WEIGH, "--lab", str(lab)]
    code, err = run(argv, capsys)
    assert_refused([name], code, err)
    assert "argument --lab:" in err, f"{name}: not refused while parsing: {err}"  # before anything is built


def test_the_dumped_shipped_lab_is_accepted(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The cases above differ from a good lab file only in their one bad value."""
    from powderbot.controller.cli.common import lab_file

    lab = tmp_path / "lab.toml"
    lab.write_text(dump_toml(BASE))
    assert lab_file(str(lab)) == lab


def test_there_are_at_least_200_cases() -> None:
    assert len(CLI_CASES) + len(LAB_CASES) >= 200
    commands = {argv[0] for argv in CLI_CASES}
    import argparse

    from powderbot.controller.cli.main import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) - commands == set(), "a command without a bad-input case"
