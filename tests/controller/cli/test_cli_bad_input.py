"""Issue 19, the command line: bad input is exit 2 and one line naming what is wrong, never a traceback.

A bad daemon URL, port or token file is refused before any request or bind; an overlay OpenCV
cannot write is refused before any work; a corrupt recording, lab file or log path is one line.
"""

from __future__ import annotations

import shutil
import socket
from pathlib import Path

import cv2
import numpy as np
import pytest

from powderbot.controller.cli.main import main
from tests import SESSIONS

pytestmark = pytest.mark.usefixtures("restore_logging")


def run_cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """(exit status, stderr) of `powderbot ARGV`, whether argparse or the command refused it."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


def assert_one_line(err: str, *words: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert "error: " in lines[0] and all(w in lines[0] for w in words), lines[0]


# --- --url -------------------------------------------------------------------------------------
CLIENT_COMMANDS = [
    ["submit", "--material", "sugar", "--target-mg", "15"],
    ["submit", "--material", "sugar", "--target-mg", "15", "--wait"],
    ["watch"],
    ["watch", "--job", "abc"],
    ["hold", "--reason", "lunch"],
    ["resume"],
    ["refill", "--material", "sugar"],
    ["jobs"],
    ["job", "abc"],
    ["cancel", "abc"],
    ["abort"],
    ["plot", "abc"],
    ["sila", "--insecure", "--no-discovery"],
]


@pytest.mark.parametrize("command", CLIENT_COMMANDS, ids=lambda c: "-".join(c[:2]))
def test_a_url_that_is_not_a_url_is_exit_2_for_every_client(
    command: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = run_cli([*command, "--url", "notaurl"], capsys)
    assert code == 2
    assert_one_line(err, "--url", "notaurl")


@pytest.mark.parametrize(
    "url, words",
    [
        ("ftp://127.0.0.1:8765", "http"),
        ("http://", "http"),
        ("http://[::1", "IPv6"),
        ("http://127.0.0.1:99999", "out of range"),
        ("http://127.0.0.1:port", "port"),
        ("127.0.0.1:8765", "http"),
    ],
)
def test_bad_urls_name_the_url(url: str, words: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = run_cli(["jobs", "--url", url], capsys)
    assert code == 2
    assert_one_line(err, repr(url), words)


def test_a_bad_powderbot_url_in_the_environment_is_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("POWDERBOT_URL", "localhost:8765")
    code, err = run_cli(["hold"], capsys)
    assert code == 2
    assert_one_line(err, "'localhost:8765'")


def test_a_good_url_gets_as_far_as_the_connection(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code, err = run_cli(["jobs", "--url", f"http://127.0.0.1:{port}/"], capsys)
    assert code == 2
    assert_one_line(err, "cannot reach the daemon", str(port))


# --- tokens ------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["missing", "directory", "empty", "two-words", "binary"])
def test_a_bad_token_file_is_exit_2_and_never_shows_the_token(
    kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = tmp_path / "token"
    if kind == "directory":
        path.mkdir()
    elif kind == "empty":
        path.write_text("\n")
    elif kind == "two-words":
        path.write_text("secret-0123456789 secret-abcdefghij\n")
    elif kind == "binary":
        path.write_bytes(b"\xff\xfe\x00secret")
    code, err = run_cli(["jobs", "--token-file", str(path)], capsys)
    assert code == 2
    assert_one_line(err, "--token-file", str(path))
    assert "secret" not in err


def test_token_and_token_file_together_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "token"
    path.write_text("0123456789abcdef0123\n")
    code, err = run_cli(["daemon", "--token", "0123456789abcdef0123", "--token-file", str(path)], capsys)
    assert code == 2
    assert_one_line(err, "--token", "--token-file")


def test_a_token_that_cannot_be_an_http_header_is_refused(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("POWDERBOT_TOKEN", "jeton-très-secret-0123")
    code, err = run_cli(["resume"], capsys)
    assert code == 2
    assert_one_line(err, "printable ASCII")
    assert "secret" not in err


# --- fill, replay ------------------------------------------------------------------------------
@pytest.fixture
def frame_png(tmp_path: Path) -> Path:
    path = tmp_path / "frame.png"
    cv2.imwrite(str(path), np.full((480, 640, 3), 120, np.uint8))
    return path


@pytest.mark.parametrize(
    "overlay, words",
    [
        ("x.xyz", "cannot write .xyz"),
        ("overlay", "without suffix"),
        ("missing-folder/x.png", "no such folder"),
        (".", "is a directory"),
    ],
)
def test_fill_refuses_an_overlay_it_cannot_write(
    overlay: str, words: str, frame_png: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / overlay
    code, err = run_cli(["fill", str(frame_png), "--overlay", str(target)], capsys)
    assert code == 2
    assert_one_line(err, "--overlay", words)
    assert not target.is_file()
    assert capsys.readouterr().out == ""  # refused before any estimate was printed


def test_fill_writes_a_png_overlay(frame_png: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _ = run_cli(["fill", str(frame_png), "--overlay", str(tmp_path / "o.png")], capsys)
    assert code == 0 and cv2.imread(str(tmp_path / "o.png")) is not None


@pytest.mark.parametrize("damage", ["truncated", "not-a-zip", "empty", "flipped-byte"])
def test_replay_of_a_corrupt_frame_store_is_exit_2(
    damage: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    session = tmp_path / "session"
    shutil.copytree(SESSIONS / "flour_over_then_ok", session)
    frames = session / "frames.npz"
    data = frames.read_bytes()
    middle = len(data) // 2
    damaged = {
        "truncated": data[:middle],
        "not-a-zip": b"PK this is not a zip archive\n",
        "empty": b"",
        "flipped-byte": data[:middle] + bytes([data[middle] ^ 0xFF]) + data[middle + 1 :],
    }[damage]
    frames.write_bytes(damaged)
    code, err = run_cli(["replay", str(session)], capsys)
    assert code == 2
    assert_one_line(err, "frames.npz", "not a readable frame store")


# --- files and numbers the daemon and doctor take ----------------------------------------------
@pytest.mark.parametrize(
    "argv, words",
    [
        (["daemon", "--port", "99999"], "--port"),
        (["daemon", "--port", "-1"], "--port"),
        (["daemon", "--speedup", "nan"], "--speedup"),
        (["daemon", "--speedup", "inf"], "--speedup"),
        (["daemon", "--fault-seed", "-1"], "--fault-seed"),
        (["sila", "--port", "70000"], "--port"),
        (["submit", "--material", "sugar", "--target-mg", "nan"], "--target-mg"),
        (["submit", "--material", "sugar", "--target-mg", "15", "--seed", "-1"], "--seed"),
        (["refill", "--material", "sugar", "--mass-g", "inf"], "--mass-g"),
        (["daemon", "--faults", "scale_silent=2"], "'scale_silent'"),
        (["soak", "--faults", "arm_reflex=-0.5"], "'arm_reflex'"),
        (["soak", "--seed", "-1"], "--seed"),
        (["soak", "--time-limit-s", "nan"], "--time-limit-s"),
    ],
)
def test_bad_numbers_are_refused_before_anything_starts(
    argv: list[str], words: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = run_cli(argv, capsys)
    assert code == 2
    assert_one_line(err, words)


@pytest.mark.parametrize("command", [["daemon", "--port", "0"], ["doctor"], ["fill", "x.png"]])
@pytest.mark.parametrize("kind", ["directory", "binary"])
def test_a_lab_file_that_is_a_directory_or_binary_is_exit_2(
    command: list[str], kind: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lab = tmp_path / "lab.toml"
    if kind == "directory":
        lab.mkdir()
    else:
        lab.write_bytes(bytes(range(256)) * 8)
    code, err = run_cli(
        [*command, "--lab", str(lab), *(["--db", str(tmp_path / "j.sqlite")] * (command[0] == "daemon"))], capsys
    )
    assert code == 2
    assert_one_line(err, str(lab), "is a directory" if kind == "directory" else "not UTF-8")


def test_a_daemon_log_file_that_is_a_directory_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = run_cli(
        ["daemon", "--port", "0", "--db", str(tmp_path / "j.sqlite"), "--log-file", str(tmp_path)], capsys
    )
    assert code == 2
    assert_one_line(err, "log file is a directory")


def test_a_daemon_record_folder_that_is_a_file_is_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    record = tmp_path / "sessions"
    record.write_text("a file where the sessions folder should be\n")
    code, err = run_cli(["daemon", "--port", "0", "--db", str(tmp_path / "j.sqlite"), "--record", str(record)], capsys)
    assert code == 2
    assert_one_line(err, "--record", "not a directory")


# --- the daemon's port -------------------------------------------------------------------------
def test_a_port_in_use_is_exit_2_naming_it_and_the_queued_job_stays_queued(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from powderbot.controller.results import JobRequest
    from powderbot.controller.service.store import JobStore

    db = tmp_path / "jobs.sqlite"
    store = JobStore(db)
    store.add(JobRequest("sugar", 15.0, id="waiting-job"))
    store.close()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        code, err = run_cli(["daemon", "--port", str(port), "--db", str(db)], capsys)
    assert code == 2
    last = err.strip().splitlines()[-1]  # the JSON log lines of start-up come before it
    assert "Traceback" not in err and last.startswith("powderbot: error: ")
    assert f"port {port}" in last and "address already in use" in last
    store = JobStore(db)
    job = store.get("waiting-job")
    store.close()
    assert job is not None and job["status"] == "queued" and job["started_at"] is None


@pytest.mark.parametrize("command", [["scoopmodel", "eval"], ["scoopmodel", "train"]])
def test_scoopmodel_without_its_data_file_is_exit_2(
    command: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    missing = tmp_path / "data.npz"
    code, err = run_cli([*command, "--data", str(missing)], capsys)
    assert code == 2
    assert_one_line(err, "--data", str(missing), "scoopmodel data")


def test_watch_of_a_job_the_daemon_does_not_have_is_exit_2_not_a_reconnect_loop(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.lab_processes import daemon

    with daemon(tmp_path) as url:
        code, err = run_cli(["watch", "--job", "no-such-job", "--url", url], capsys)
    assert code == 2
    assert_one_line(err, "404", "no-such-job")


@pytest.mark.parametrize(
    "argv, words",
    [
        (["sim", "scoop", "--material", "flour", "--seed", "-1"], "--seed"),
        (["sim", "grid", "--seed", "-1"], "--seed"),
        (["experiment", "grid-search", "--seed", "-1"], "--seed"),
        (["audio", "dataset", "--seed", "-1"], "--seed"),
    ],
)
def test_negative_seeds_are_usage_errors(argv: list[str], words: str, capsys: pytest.CaptureFixture[str]) -> None:
    code, err = run_cli(argv, capsys)
    assert code == 2
    assert_one_line(err, words)


def test_outputs_under_a_file_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    session = SESSIONS / "flour_over_then_ok"
    code, err = run_cli(["replay", str(session), "--diagram", str(blocker / "chart.svg")], capsys)
    assert code == 2
    assert_one_line(err, "--diagram", "cannot write it")
    code, err = run_cli(["experiment", "grid-search", "--out", str(blocker / "grid")], capsys)
    assert code == 2
    assert_one_line(err, "--out", "cannot make the folder")


@pytest.mark.parametrize("command", [["audio", "eval"], ["audio", "train"]])
def test_audio_without_its_dataset_is_exit_2(
    command: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = run_cli([*command, "--data", str(tmp_path / "none.npz")], capsys)
    assert code == 2
    assert_one_line(err, "--data", "audio dataset")


def test_weigh_record_into_a_file_is_exit_2_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "not-a-folder"
    target.write_text("keep me")
    code, err = run_cli(["weigh", "--material", "sugar", "--target-mg", "15", "--record", str(target)], capsys)
    assert code == 2
    assert_one_line(err, "--record", "is a file")
    assert target.read_text() == "keep me"


def test_a_session_writer_refuses_a_file_or_an_uncreatable_folder_by_name(tmp_path: Path) -> None:
    from powderbot.drivers.replay.session import SessionError, SessionWriter

    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SessionError, match="file: is a file"):
        SessionWriter(blocker, {})
    with pytest.raises(SessionError, match="cannot create the session folder"):
        SessionWriter(blocker / "inside", {})  # a folder under a file
