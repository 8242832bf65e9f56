"""Issue 19: the token need not be on the command line (where /proc/PID/cmdline shows it to every user).

`--token-file PATH` and `POWDERBOT_TOKEN` work for the daemon and for every client command.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from powderbot.controller.cli.main import main
from tests.lab_processes import powderbot_process

TOKEN = "file-token-0123456789abcdef"


pytestmark = pytest.mark.usefixtures("restore_logging")


def _token_file(tmp_path: Path, token: str = TOKEN) -> Path:
    path = tmp_path / "token"
    path.write_text(token + "\n")  # a trailing newline, as `echo` writes it
    path.chmod(0o600)
    return path


def _daemon_args(tmp_path: Path, *extra: str) -> list[str]:
    return ["daemon", "--port", "0", "--db", str(tmp_path / "jobs.sqlite"), "--speedup", "100", *extra]


def _jobs(url: str, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str]:
    try:
        code = main(["jobs", "--url", url, "--json", *extra])
    except SystemExit as exc:
        code = int(exc.code or 0)
    captured = capsys.readouterr()
    return code, captured.out + captured.err


def test_daemon_and_clients_take_the_token_from_a_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    token_file = _token_file(tmp_path)
    args = _daemon_args(tmp_path, "--token-file", str(token_file))
    with powderbot_process(args, tmp_path / "stderr.txt", " listening on http://") as (proc, line):
        url = line.rsplit(" on ", 1)[1]
        cmdline = Path(f"/proc/{proc.pid}/cmdline")
        if cmdline.exists():
            assert TOKEN.encode() not in cmdline.read_bytes()
        code, out = _jobs(url, capsys, "--token-file", str(token_file))
        assert code == 0 and json.loads(out)["jobs"] == []
        code, out = _jobs(url, capsys)  # no token: the daemon wants one
        assert code == 2 and "401" in out
        other = tmp_path / "other"
        other.mkdir()
        code, out = _jobs(url, capsys, "--token-file", str(_token_file(other, "wrong-token-0123456789")))
        assert code == 2 and "401" in out


def test_daemon_and_clients_take_the_token_from_the_environment(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("POWDERBOT_TOKEN", TOKEN)  # the daemon subprocess inherits it
    with powderbot_process(_daemon_args(tmp_path), tmp_path / "stderr.txt", " listening on http://") as (_, line):
        url = line.rsplit(" on ", 1)[1]
        code, out = _jobs(url, capsys)
        assert code == 0 and json.loads(out)["jobs"] == []
        monkeypatch.delenv("POWDERBOT_TOKEN")
        code, out = _jobs(url, capsys)
        assert code == 2 and "401" in out
        code, out = _jobs(url, capsys, "--token-file", str(_token_file(tmp_path)))
        assert code == 0
