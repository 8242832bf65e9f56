"""powderbot's tests, laid out like the code: controller/, drivers/, models/, statecharts/ hold each room's
unit tests, system/ the whole-system ones (daemon and CLI subprocesses, installs), peers/ the checks
against third-party software. The data the tests read lives here by name, wherever a test sits."""

from pathlib import Path

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent  # the checkout: pyproject.toml, the rooms' sources, docs/, bench/
SESSIONS = TESTS / "sessions"  # the golden sessions (make_golden.py)
SNAPSHOTS = TESTS / "snapshots"
