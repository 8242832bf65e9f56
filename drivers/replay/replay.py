"""Replay drivers: answer the controller from a session, in order, and insist on the same commands.

One `Player` holds the session's calls; the four drivers ask it for the next record on every
call. A call must be the next recorded one (same device and method) with the same arguments, to
the tolerances of `compare`; then the driver waits out the recorded robot time (so clocks,
watchdogs and durations match the recording) and returns the recorded reply or raises the recorded
error. Anything else is a `ReplayDivergence`.

A divergence must not look like a device fault to the controller (it would retreat, and the next
call would diverge too), so the diverging call never returns: the player sets `failed`, and the
runner stops the controller and raises the divergence.
"""

from __future__ import annotations

import asyncio
from typing import Any

from powderbot.drivers.devices import Devices
from powderbot.drivers.protocols import Clock
from powderbot.drivers.replay import codec
from powderbot.drivers.replay.compare import Difference, first_difference
from powderbot.drivers.replay.session import CallRecord, Session
from powderbot.drivers.replay.surface import ArmCalls, CameraCalls, GripperCalls, MicrophoneCalls, ScaleCalls

_CANCEL_GRACE_S = 1e-3  # a recorded cancellation must reach the replayed call within this


class ReplayDivergence(AssertionError):
    """The controller did not do what the session recorded; the message is a readable diff."""

    def __init__(
        self,
        reason: str,
        *,
        seq: int,
        device: str,
        method: str,
        expected: str,
        came: str,
        difference: Difference | None = None,
        previous: CallRecord | None = None,
    ) -> None:
        self.reason = reason
        self.seq = seq
        self.device = device
        self.method = method
        self.expected = expected
        self.came = came
        self.difference = difference
        self.previous = previous
        after = (
            f"after step {previous.seq} ({previous.label}, t={previous.t_end:.3f} s)"
            if previous is not None
            else "at the first call"
        )
        lines = [f"replay diverged at step {seq} ({device}.{method}), {after}: {reason}"]
        if difference is not None:
            lines.append(f"  first difference: {difference.describe()}")
        lines.append(f"  expected (session):  {expected}")
        lines.append(f"  came (controller):   {came}")
        super().__init__("\n".join(lines))

    def to_dict(self) -> dict[str, Any]:
        return {
            "reason": self.reason,
            "seq": self.seq,
            "device": self.device,
            "method": self.method,
            "expected": self.expected,
            "came": self.came,
            "difference": None if self.difference is None else self.difference.describe(),
        }


def describe_call(device: str, method: str, args: dict[str, Any], limit: int = 160) -> str:
    """`arm.move_path(waypoints=[3 × Waypoint → (0.5, 0.0, 0.3) pitch 0°], …)`, shortened."""
    text = f"{device}.{method}({', '.join(f'{k}={summarize(v)}' for k, v in args.items())})"
    return text if len(text) <= limit else text[: limit - 1] + "…"


def summarize(value: Any) -> str:
    """A short, human view of an encoded value (poses as positions, long lists counted)."""
    if isinstance(value, list):
        if value and isinstance(value[0], dict) and value[0].get("type") == "Waypoint":
            return f"[{len(value)} × Waypoint → {summarize(value[-1]['pose'])}]"
        return "[" + ", ".join(summarize(v) for v in value[:6]) + (", …" if len(value) > 6 else "") + "]"
    if isinstance(value, dict):
        tag = value.get("type")
        if tag == "ToolPose":
            x, y, z = value["x_m"], value["y_m"], value["z_m"]
            return f"({x:.4f}, {y:.4f}, {z:.4f}) pitch {value['pitch_deg']:.2f}°"
        if tag == "ArmState":
            return f"ArmState {summarize(value['pose'])}"
        if tag == "Frame":
            return f"Frame #{value['index']} (store {value['frame']})"
        if tag == "ScaleReading":
            return f"{value['mass_mg']:g} mg{' stable' if value['stable'] else ''}"
        if tag == "GripperStatus":
            return f"gripper {value['object_status']['name']} pos {value['position']}"
        if tag == "DynamicsFactor":
            return f"dyn({value['velocity']:g}, {value['acceleration']:g}, {value['jerk']:g})"
        body = ", ".join(f"{k}={summarize(v)}" for k, v in value.items() if k != "type")
        return f"{tag or ''}({body})"
    if isinstance(value, float):
        return f"{value:.6g}"
    return repr(value)


class Player:
    """The session's calls in order, shared by the replay drivers; times follow the recording."""

    def __init__(self, session: Session, clock: Clock) -> None:
        self.session = session
        self.clock = clock
        self.calls = session.calls
        self.position = 0  # index of the next call to answer
        self.divergence: ReplayDivergence | None = None
        self.failed = asyncio.Event()
        self.played: list[tuple[CallRecord, float, float]] = []  # record, replay t_start, t_end

    @property
    def remaining(self) -> list[CallRecord]:
        return self.calls[self.position :]

    async def play(self, device: str, method: str, args: dict[str, Any]) -> Any:
        """Answer one call from the session, or diverge."""
        if self.divergence is not None:
            await _forever()
        encoded = codec.encode(args)
        record = self.calls[self.position] if self.position < len(self.calls) else None
        if record is None:
            if method == "close":
                return None  # a session may end before the bundle is closed again
            self._diverge(
                "the session has no more calls",
                len(self.calls) + 1,
                device,
                method,
                "(end of session)",
                encoded,
            )
        elif (record.device, record.method) != (device, method):
            self._diverge(
                f"expected {record.label}, the controller called {device}.{method}",
                record.seq,
                device,
                method,
                describe_call(record.device, record.method, record.args),
                encoded,
            )
        else:
            difference = first_difference(record.args, encoded)
            if difference is not None:
                self._diverge(
                    "different arguments",
                    record.seq,
                    device,
                    method,
                    describe_call(device, method, record.args),
                    encoded,
                    difference,
                )
        if self.divergence is not None:
            await _forever()
        assert record is not None
        self.position += 1
        return await self._answer(record)

    def check_finished(self) -> None:
        """Called once the job is over and the devices closed: every recorded call must have come."""
        if self.divergence is not None:
            raise self.divergence
        left = [c for c in self.remaining if c.method != "close"]
        if left:
            first = left[0]
            self._diverge(
                f"the controller finished, but the session has {len(left)} more call(s)",
                first.seq,
                first.device,
                first.method,
                describe_call(first.device, first.method, first.args),
                None,
            )
            raise self.divergence  # type: ignore[misc]

    async def _answer(self, record: CallRecord) -> Any:
        """Take as long as the recorded call took, then answer as it did.

        Only the call's own duration is replayed, not the gap before it: the gap is the
        controller's own time (its sleeps, which it repeats by itself), and in a session recorded
        in real time it also holds computation that simulated time does not charge for.
        """
        start = self.clock.now()
        duration = max(0.0, record.t_end - record.t_start)
        if record.error is not None and record.error.get("type") == "CancelledError":
            await self.clock.sleep(duration + _CANCEL_GRACE_S)
            self._diverge(
                "the recorded call was cancelled; the replayed one was not",
                record.seq,
                record.device,
                record.method,
                "cancelled at t_end",
                codec.encode(record.args),
            )
            await _forever()
        await self.clock.sleep(duration)
        self.played.append((record, start, self.clock.now()))
        if record.error is not None:
            raise codec.decode_error(record.error)
        return codec.decode(record.reply, self.session.frames.frame)

    def _diverge(
        self,
        reason: str,
        seq: int,
        device: str,
        method: str,
        expected: str,
        came_args: Any,
        difference: Difference | None = None,
    ) -> None:
        came = "(nothing)" if came_args is None else describe_call(device, method, came_args)
        previous = self.calls[self.position - 1] if self.position > 0 else None
        self.divergence = ReplayDivergence(
            reason,
            seq=seq,
            device=device,
            method=method,
            expected=expected,
            came=came,
            difference=difference,
            previous=previous,
        )
        self.failed.set()


async def _forever() -> None:
    await asyncio.get_running_loop().create_future()


class _Replaying:
    def __init__(self, role: str, name: str, player: Player) -> None:
        self.name = name
        self._role = role
        self._player = player

    async def _call(self, method: str, args: dict[str, Any]) -> Any:
        return await self._player.play(self._role, method, args)


class ReplayArm(ArmCalls, _Replaying):
    pass


class ReplayGripper(GripperCalls, _Replaying):
    pass


class ReplayScale(ScaleCalls, _Replaying):
    def __init__(self, role: str, name: str, player: Player, readability_mg: float) -> None:
        super().__init__(role, name, player)
        self.readability_mg = readability_mg


class ReplayCamera(CameraCalls, _Replaying):
    pass


class ReplayMicrophone(MicrophoneCalls, _Replaying):
    def __init__(self, role: str, name: str, player: Player, sample_rate_hz: int) -> None:
        super().__init__(role, name, player)
        self.sample_rate_hz = sample_rate_hz


def replay_devices(session: Session, clock: Clock) -> tuple[Devices, Player]:
    """A `Devices` bundle that answers from `session`, and the player behind it."""
    player = Player(session, clock)
    names = session.device_names
    readability = float(session.manifest.get("devices", {}).get("scale", {}).get("readability_mg", 0.1))
    devices = Devices(
        ReplayArm("arm", names["arm"], player),
        ReplayGripper("gripper", names["gripper"], player),
        ReplayScale("scale", names["scale"], player, readability),
        ReplayCamera("camera", names["camera"], player),
        clock,
    )
    recorded_microphone = session.manifest.get("devices", {}).get("microphone")
    if recorded_microphone is not None:  # sessions before issue 17, and labs without one, have none
        rate = int(recorded_microphone.get("sample_rate_hz", 25600))
        devices.microphone = ReplayMicrophone("microphone", names["microphone"], player, rate)
    return devices, player
