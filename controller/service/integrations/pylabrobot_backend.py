"""A PyLabRobot `PowderDispenserBackend` that doses through a running powderbot daemon.

PyLabRobot's `PowderDispenser` frontend hands `dispense` a list of `PowderDispense` (resource,
powder, amount); each becomes one daemon job, run in order, and returns the weighed mass as
`actual_amount`. Amounts are milligrams, as the frontend's docstring states. The cell doses into the
one vial on its balance, so the PyLabRobot resource is not a location here: its name is kept as the
job's label, for the record.
"""

from __future__ import annotations

import asyncio
from typing import Any

from pylabrobot.powder_dispensing.backend import (  # type: ignore[import-untyped]
    DispenseResults,
    PowderDispense,
    PowderDispenserBackend,
)

from powderbot.controller.service.client import DEFAULT_URL, Client
from powderbot.controller.service.integrations.daemon_jobs import JobEnd, follow, submit
from powderbot.drivers.errors import PowderbotError

COMPLETED = ("ok", "out_of_tolerance")  # outcomes whose mass is a finished dose


class DispenseFailed(PowderbotError):
    """A dose did not complete (depleted, fault, aborted, cancelled, interrupted).

    `results` holds the doses of the same call that did complete, in order, and `end` the failed one.
    """

    def __init__(self, message: str, results: list[DispenseResults], end: JobEnd) -> None:
        super().__init__(message)
        self.results = results
        self.end = end


class PowderbotDispenserBackend(PowderDispenserBackend):
    """Doses each PowderDispense as a daemon job and returns the balance's final reading."""

    def __init__(
        self,
        url: str = DEFAULT_URL,
        token: str | None = None,
        tolerance_mg: float | None = None,
        seed: int | None = None,
    ) -> None:
        """`tolerance_mg`: default accepted error (else the lab file's); `seed`: simulated lab seed per job."""
        super().__init__()
        self.url = url
        self.tolerance_mg = tolerance_mg
        self.seed = seed
        self._client = Client(url, token)

    async def setup(self) -> None:
        """Check the daemon answers, so a protocol fails at setup rather than at its first dose."""
        await asyncio.to_thread(self._client.call, "GET", "/state")

    async def stop(self) -> None:
        """Nothing to close: every call is its own HTTP request. Jobs already queued keep running."""

    async def dispense(
        self, dispense_parameters: list[PowderDispense], tolerance_mg: float | None = None, seed: int | None = None
    ) -> list[DispenseResults]:
        """Dose each entry in order; `tolerance_mg` and `seed` override the backend's for this call."""
        results: list[DispenseResults] = []
        tolerance = tolerance_mg if tolerance_mg is not None else self.tolerance_mg
        seed = seed if seed is not None else self.seed
        for dispense in dispense_parameters:
            end = await asyncio.to_thread(self._dose, dispense, tolerance, seed)
            if end.outcome not in COMPLETED or end.final_mg is None:
                raise DispenseFailed(
                    f"{dispense.powder.name} {dispense.amount} mg into {dispense.resource.name}: job {end.job_id} "
                    f"ended {end.status} ({end.outcome or 'no outcome'}): {end.reason}",
                    results,
                    end,
                )
            results.append(
                DispenseResults(
                    actual_amount=end.final_mg,
                    error_mg=end.error_mg,
                    outcome=end.outcome,
                    job_id=end.job_id,
                    resource=dispense.resource.name,
                    powder=dispense.powder.name,
                )
            )
        return results

    def _dose(self, dispense: PowderDispense, tolerance_mg: float | None, seed: int | None) -> JobEnd:
        label = f"pylabrobot:{dispense.resource.name}"
        amount = float(dispense.amount)
        job_id = submit(self._client, dispense.powder.name, amount, tolerance_mg, label=label, seed=seed)
        return follow(self._client, job_id)

    def serialize(self) -> dict[str, Any]:
        """PyLabRobot's serialisation (the token stays out: it is a secret)."""
        return {**super().serialize(), "url": self.url, "tolerance_mg": self.tolerance_mg, "seed": self.seed}
