"""Re-run the controller against a recorded session, on simulated time, and report what it did.

The controller is built from the session's own lab config, job request and policy (each can be
overridden, which is how a test proves that a changed decision is caught); the replay drivers
check every command. The result is compared with the recorded `result.json` when there is one.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from powderbot.controller.controller import DispensePolicy, WeighingController
from powderbot.controller.events import EventBus
from powderbot.controller.lab.config import LabConfig
from powderbot.controller.policies import SCRIPTED, ScriptedPolicy, load_policy, policy_file
from powderbot.controller.results import JobRequest, JobResult
from powderbot.controller.sessions.record import sha256_of
from powderbot.drivers.clock import FastForwardLoop, LoopClock, run_fast
from powderbot.drivers.lab.materials import Material, MaterialLibrary, builtin_library
from powderbot.drivers.replay import codec
from powderbot.drivers.replay.compare import Difference, first_difference
from powderbot.drivers.replay.replay import Player, describe_call, replay_devices, summarize
from powderbot.drivers.replay.session import POLICY, Session, SessionError
from powderbot.models.load_bands import LoadBands

T = TypeVar("T")
TIMELINE_EVENTS = ("transition", "scoop_attempt", "dispense_step", "fault", "operator_alert", "retreat")
_CLEANUP_S = 60.0  # simulated seconds the stopped controller's tasks get to unwind


class ResultMismatch(AssertionError):
    """Every command matched, but the controller reported another result than the session's."""

    def __init__(self, difference: Difference) -> None:
        self.difference = difference
        super().__init__(f"replayed result differs from the recorded result.json: {difference.describe()}")


@dataclass(frozen=True)
class TimelineEntry:
    t_s: float
    kind: Literal["call", "event"]
    text: str
    data: dict[str, Any] = field(default_factory=dict)


@dataclass
class ReplayReport:
    session: Session
    result: JobResult
    timeline: list[TimelineEntry]
    calls_replayed: int
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "session": str(self.session.path),
            "calls_replayed": self.calls_replayed,
            "wall_s": self.wall_s,
            "state_trace": self.result.state_trace,
            "result": self.result.summary(),
            "timeline": [
                {"t_s": e.t_s, "kind": e.kind, "text": e.text, **({"data": e.data} if e.data else {})}
                for e in self.timeline
            ],
        }


def session_request(session: Session) -> JobRequest:
    try:
        return JobRequest(**session.manifest["request"])
    except TypeError as exc:
        raise SessionError(f"{session.path}: bad request in manifest.json ({exc})") from None


def session_lab(session: Session) -> LabConfig:
    try:
        lab = LabConfig.model_validate(session.manifest["lab"])
    except ValueError as exc:
        raise SessionError(f"{session.path}: the lab config in manifest.json is invalid: {exc}") from None
    lab.source = f"{session.path}/manifest.json"
    return lab


def session_materials(session: Session) -> MaterialLibrary:
    """The built-in powders, with the session's own powder as it was recorded (a user's powder too)."""
    library = builtin_library()
    recorded = session.manifest.get("material")
    if isinstance(recorded, dict):
        try:
            material = Material(**{**recorded, "aliases": tuple(recorded.get("aliases") or ())})
        except TypeError as exc:
            raise SessionError(f"{session.path}: the material in manifest.json is invalid: {exc}") from None
        library.add(material)
    return library


def session_bands(session: Session, lab: LabConfig) -> LoadBands | None:
    """The load bands the session was recorded with (embedded beside its policy), else None: the
    controller then reads the lab's own table."""
    name = (session.manifest.get("policy") or {}).get("load_bands")
    if not name or lab.scoop.aim != "load":
        return None
    return LoadBands.load(session.path / name)


def session_policy(session: Session, spec: str | None = None) -> DispensePolicy:
    """The policy the session was recorded with: its embedded copy, else its spec if the hash matches."""
    if spec is not None:
        return load_policy(spec)
    info = session.manifest.get("policy") or {}
    recorded = info.get("sha256")
    embedded = session.path / POLICY
    if embedded.is_file():
        if recorded is not None and sha256_of(embedded) != recorded:
            raise SessionError(f"{embedded}: does not match the policy hash in manifest.json")
        return load_policy(str(embedded))
    spec = info.get("spec")
    if not spec:
        raise SessionError(f"{session.path}: manifest.json names no policy; pass one explicitly")
    if spec == SCRIPTED:
        return ScriptedPolicy()
    path = policy_file(spec)
    current = sha256_of(path) if path is not None and path.is_file() else None
    if recorded is not None and current != recorded:
        raise SessionError(
            f"{session.path}: recorded with policy {spec} sha256 {recorded[:12]}…, but that model is now "
            f"{(current or 'missing')[:12]}…; the replay would diverge at the first dispense step. "
            "Re-record the session, or replay with an explicit policy."
        )
    return load_policy(spec)


async def replay_session(
    source: Session | Path | str,
    *,
    lab: LabConfig | None = None,
    policy: DispensePolicy | None = None,
    check_result: bool = True,
) -> ReplayReport:
    """Run the controller against `source` on the running FastForwardLoop; raise on any divergence."""
    if not isinstance(asyncio.get_running_loop(), FastForwardLoop):
        raise RuntimeError("replay runs on simulated time: use run_fast() or a test marked simtime")
    started = time.perf_counter()
    session = source if isinstance(source, Session) else Session.load(source)
    request = session_request(session)
    lab = lab or session_lab(session)
    policy = policy or session_policy(session)
    clock = LoopClock()
    devices, player = replay_devices(session, clock)
    events = EventBus(log_events=False)
    timeline: list[TimelineEntry] = []
    before = asyncio.all_tasks()
    collector = asyncio.create_task(_collect(events, clock, timeline))
    controller = WeighingController(
        lab, devices, policy, events, materials=session_materials(session), load_bands=session_bands(session, lab)
    )
    try:
        result = await _unless_diverged(player, controller.run_job(request))
        await _unless_diverged(player, devices.close())
        player.check_finished()
    finally:
        await _stop_new_tasks(before)  # also the collector, referenced until here
    assert collector.done()
    timeline.extend(_call_entries(player))
    timeline.sort(key=lambda e: e.t_s)
    if check_result and session.result is not None:
        expected, actual = session.result, codec.encode(result.to_dict())
        if not session.manifest.get("clock", {}).get("simulated_time", True):
            # Recorded in real time: durations held computation and I/O waits; decisions must match.
            expected, actual = _without_timings(expected), _without_timings(actual)
        difference = first_difference(expected, actual)
        if difference is not None:
            raise ResultMismatch(difference)
    return ReplayReport(session, result, timeline, len(player.played), time.perf_counter() - started)


def replay(source: Session | Path | str, **kwargs: Any) -> ReplayReport:
    """`replay_session` on a fresh FastForwardLoop (for the CLI and benchmarks)."""
    return run_fast(replay_session(source, **kwargs))


async def _unless_diverged(player: Player, work: Coroutine[Any, Any, T]) -> T:
    """Await `work` unless the player diverges first (a diverged call never returns): then raise."""
    task = asyncio.ensure_future(work)
    failed = asyncio.ensure_future(player.failed.wait())
    await asyncio.wait({task, failed}, return_when=asyncio.FIRST_COMPLETED)
    failed.cancel()
    if player.divergence is not None:
        raise player.divergence
    return task.result()


def _without_timings(tree: Any) -> Any:
    """The result without its durations and timestamps (keys ending in `_s`)."""
    if isinstance(tree, dict):
        return {k: _without_timings(v) for k, v in tree.items() if not k.endswith("_s")}
    if isinstance(tree, list):
        return [_without_timings(v) for v in tree]
    return tree


async def _collect(events: EventBus, clock: LoopClock, out: list[TimelineEntry]) -> None:
    queue = events.subscribe()
    while True:
        event = await queue.get()
        if event.kind in TIMELINE_EVENTS:
            out.append(TimelineEntry(clock.now(), "event", _event_text(event.kind, event.data), event.data))


def _event_text(kind: str, data: dict[str, Any]) -> str:
    if kind == "transition":
        return f"→ {data.get('state')}"
    if kind == "scoop_attempt":
        return (
            f"scoop {data['index']}: θ={data['pitch_deg']:g}° D={data['depth_mm']:g} mm "
            f"P_fill={data['p_fill']:.1f}% → {data['verdict']}"
        )
    if kind == "dispense_step":
        return f"dispense {data['index']}: pitch {data['pitch_deg']:.2f}° → {data['reading_mg']:g} mg"
    return f"{kind}: {data.get('reason') or data.get('message') or data.get('stage') or ''}"


def _call_entries(player: Player) -> list[TimelineEntry]:
    entries = []
    for record, t_start, _ in player.played:
        outcome = f"raises {record.error['type']}" if record.error is not None else f"→ {summarize(record.reply)}"
        text = f"#{record.seq} {describe_call(record.device, record.method, record.args, 110)} {outcome}"
        entries.append(TimelineEntry(t_start, "call", text))
    return entries


async def _stop_new_tasks(before: set[asyncio.Task[Any]]) -> None:
    """Cancel what the replay started (the controller's activities, the collector) and let it unwind."""
    current = asyncio.current_task()
    tasks = [t for t in asyncio.all_tasks() if t not in before and t is not current and not t.done()]
    for task in tasks:
        task.cancel()
    if tasks:
        await asyncio.wait(tasks, timeout=_CLEANUP_S)
