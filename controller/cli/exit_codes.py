"""The exit codes every `powderbot` command uses: one table, which the README, the docs, `--help`
and every command that ends with a job's outcome take from here (tests/controller/cli/test_exit_codes.py)."""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAILED = 1  # the job ran but missed its tolerance, a check failed, or the daemon refused it now (409)
EXIT_USAGE = 2  # bad usage, configuration or job
EXIT_DEVICE = 3  # a device fault
EXIT_ABORTED = 4  # aborted or cancelled, or the source is depleted
EXIT_INTERRUPTED = 130

EXIT_CODES: dict[int, str] = {
    EXIT_OK: "ok",
    EXIT_FAILED: "out of tolerance, a failed check, or refused by the daemon now",
    EXIT_USAGE: "bad usage, configuration or job",
    EXIT_DEVICE: "device fault",
    EXIT_ABORTED: "aborted, cancelled or source depleted",
    EXIT_INTERRUPTED: "interrupted",
}

# A job's outcome (controller/results.py `Outcome` values) → the exit status of the command that ran
# or followed it (`weigh`, `submit --wait`, `watch --job`).
OUTCOME_EXIT: dict[str, int] = {
    "ok": EXIT_OK,
    "out_of_tolerance": EXIT_FAILED,
    "fault": EXIT_DEVICE,
    "aborted": EXIT_ABORTED,
    "depleted": EXIT_ABORTED,
}
# A finished job with no outcome recorded (it never dispensed) by its store status.
STATUS_EXIT: dict[str, int] = {
    "done": EXIT_OK,
    "failed": EXIT_DEVICE,
    "interrupted": EXIT_DEVICE,
    "aborted": EXIT_ABORTED,
    "cancelled": EXIT_ABORTED,
}


def job_exit(status: str, outcome: str | None) -> int:
    """The exit status for a finished job: its outcome when it has one, else its status."""
    if outcome is not None:
        return OUTCOME_EXIT.get(outcome, EXIT_FAILED)
    return STATUS_EXIT.get(status, EXIT_FAILED)


def table_text() -> str:
    """The table as one sentence, as `--help` and the README print it."""
    return "Exit codes: " + "; ".join(f"{code} {text}" for code, text in EXIT_CODES.items()) + "."
