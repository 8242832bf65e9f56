"""The SiLA 2 server over the daemon: the PowderDosing feature, forwarding each call over HTTP.

Implemented on the sila2 package's runtime API (no generated code): the feature is read from
`PowderDosing.sila.xml`, and the servicer finds the methods below by the SiLA identifiers
(`get_<Property>`, `<Command>`). Each call is one HTTP request to the daemon, so the daemon stays
the single source of truth; the server keeps no job state of its own.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from sila2.framework import Feature
from sila2.framework.errors.defined_execution_error import DefinedExecutionError
from sila2.server import (
    FeatureImplementationBase,
    MetadataDict,
    ObservableCommandInstanceWithIntermediateResponses,
    SilaServer,
)

from powderbot.controller.service.client import Client, DaemonUnavailable
from powderbot.controller.service.integrations.daemon_jobs import JobRefused, Progress, follow, submit

FEATURE_XML = Path(__file__).with_name("PowderDosing.sila.xml")
PowderDosingFeature = Feature(FEATURE_XML.read_text())
OUTCOMES = ("ok", "out_of_tolerance", "depleted", "aborted", "fault")
SERVER_TYPE = "PowderbotCell"


class _FeatureError(DefinedExecutionError):
    """A defined execution error of PowderDosing; subclasses name it by their class name."""

    def __init__(self, message: str) -> None:
        super().__init__(PowderDosingFeature.defined_execution_errors[type(self).__name__], message=message)


class UnknownMaterial(_FeatureError):
    pass


class ImpossibleTarget(_FeatureError):
    pass


class DaemonUnreachable(_FeatureError):
    pass


class JobNotFinished(_FeatureError):
    pass


class RequestRefused(_FeatureError):
    pass


class PowderDosingImpl(FeatureImplementationBase):
    """PowderDosing forwarded to the daemon; the materials list is the daemon's library."""

    def __init__(self, parent_server: SilaServer, client: Client, materials: list[str], seed: int | None) -> None:
        super().__init__(parent_server=parent_server)
        self.client = client
        self.materials = list(materials)
        self.seed = seed  # the simulated lab's seed for every job (reproducible runs), or None

    # --- properties -------------------------------------------------------------------------
    def get_CellState(self, *, metadata: MetadataDict) -> dict[str, Any]:
        state = self._call("GET", "/state")
        return {
            "State": str(state["state"]),
            "Held": bool(state["held"]),
            "HeldReason": str(state.get("held_reason") or ""),
            "HoldPending": bool(state.get("hold_pending")),
            "CurrentJob": str(state.get("current_job") or ""),
            "QueuedJobs": int(state.get("queued") or 0),
        }

    def get_Materials(self, *, metadata: MetadataDict) -> list[str]:
        return list(self.materials)

    # --- unobservable commands ----------------------------------------------------------------
    def Abort(self, *, metadata: MetadataDict) -> None:
        self._call("POST", "/abort")

    def Hold(self, Reason: str, *, metadata: MetadataDict) -> None:  # noqa: N803 - SiLA identifier
        self._call("POST", "/hold", {"reason": Reason})

    def Resume(self, *, metadata: MetadataDict) -> None:
        self._call("POST", "/resume")

    # --- the observable command ---------------------------------------------------------------
    def DispensePowder(
        self,
        Material: str,  # noqa: N803 - SiLA identifiers
        TargetMass: float,  # noqa: N803
        Tolerance: float,  # noqa: N803
        *,
        metadata: MetadataDict,
        instance: ObservableCommandInstanceWithIntermediateResponses[Any],
    ) -> dict[str, Any]:
        """Queue the job, relay its progress as intermediate responses, return how it ended."""
        # sila2 logs an observable command's error on a logger of its own per execution.
        command = PowderDosingFeature._observable_commands["DispensePowder"].fully_qualified_identifier
        _one_line(logging.getLogger(f"observable-command-manager-{command}-{instance.execution_uuid}"), drop=True)
        try:
            job_id = submit(
                self.client,
                Material,
                TargetMass,
                Tolerance or None,
                label=f"sila:{instance.execution_uuid}",
                seed=self.seed,
            )
        except JobRefused as exc:
            if exc.field == "material":
                raise UnknownMaterial(f"{exc} (see the Materials property)") from None
            raise ImpossibleTarget(str(exc)) from None
        except DaemonUnavailable as exc:
            raise DaemonUnreachable(str(exc)) from None
        instance.send_intermediate_response({"Stage": "queued", "CurrentMass": 0.0})

        def relay(progress: Progress) -> None:
            if progress.stage != "queued":
                instance.begin_execution()
            instance.progress = progress.overall  # type: ignore[misc]  # sila2 declares its setter oddly
            instance.send_intermediate_response({"Stage": progress.stage, "CurrentMass": progress.mass_mg or 0.0})

        try:
            end = follow(self.client, job_id, relay, target_mg=TargetMass)
        except DaemonUnavailable as exc:
            raise DaemonUnreachable(f"lost the daemon while job {job_id} ran: {exc}") from None
        if end.outcome not in OUTCOMES:
            raise JobNotFinished(f"job {job_id} ended {end.status} without a weighing result: {end.reason}")
        final = end.final_mg or 0.0
        instance.progress = 1.0  # type: ignore[misc]
        return {
            "FinalMass": final,
            "Error": end.error_mg if end.error_mg is not None else final - end.target_mg,
            "Outcome": end.outcome,
            "JobId": job_id,
            "Reason": end.reason if end.outcome != "ok" else "",
        }

    def _call(self, method: str, path: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
        try:
            status, data = self.client.call(method, path, body)
        except DaemonUnavailable as exc:
            raise DaemonUnreachable(str(exc)) from None
        if status == 409:
            raise RequestRefused(str(data.get("detail") or f"{method} {path} refused"))
        return data


class OneLineDefinedErrors(logging.Filter):
    """sila2 logs every error a command raises with its traceback (`logger.exception`). A defined
    execution error is an answer the feature declares, not a fault: one line, no traceback (whose
    rendering took most of a second). Other errors keep theirs.

    `drop`: say nothing of defined errors here (an observable command's error is logged both when
    its execution ends and when the client asks for its result; the second one stays)."""

    def __init__(self, drop: bool = False) -> None:
        super().__init__()
        self.drop = drop

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, DefinedExecutionError):
            if self.drop:
                return False
            record.msg, record.args = "defined execution error %s: %s", (exc.identifier, " ".join(exc.message.split()))
            record.levelno, record.levelname = logging.WARNING, "WARNING"
            record.exc_info, record.exc_text = None, None
        return True


def build_server(
    client: Client, materials: list[str], *, name: str = "powderbot", uuid: str | None = None, seed: int | None = None
) -> SilaServer:
    """A SiLA server with the PowderDosing feature over `client`'s daemon (not started)."""
    from importlib.metadata import version

    server = SilaServer(
        server_name=name,
        server_type=SERVER_TYPE,
        server_description="Weighs out milligrams of powder with a robot arm (powderbot), through its daemon",
        server_version=version("powderbot"),
        server_vendor_url="https://github.com/powderbot/powderbot",
        server_uuid=uuid,
    )
    server.set_feature_implementation(PowderDosingFeature, PowderDosingImpl(server, client, materials, seed))
    _one_line(logging.getLogger(PowderDosingFeature._identifier))  # the logger sila2's servicer uses
    return server


def _one_line(logger: logging.Logger, drop: bool = False) -> None:
    if not any(isinstance(f, OneLineDefinedErrors) for f in logger.filters):
        logger.addFilter(OneLineDefinedErrors(drop))
