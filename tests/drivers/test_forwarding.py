"""The typed forwarding bases pass each protocol call on unchanged, and the wrappers built on them
are the protocols they wrap."""

from __future__ import annotations

from typing import Any, cast

from powderbot.controller.lab.config import load_lab
from powderbot.controller.lab.devices import build_devices
from powderbot.drivers.clock import LoopClock
from powderbot.drivers.faults import FaultsConfig, FaultyScale, PlausibleScale, inject_faults
from powderbot.drivers.forwarding import ForwardingArm, ForwardingCamera, ForwardingGripper, ForwardingScale, innermost
from powderbot.drivers.lab.materials import builtin_library
from powderbot.drivers.protocols import Arm, Camera, DynamicsFactor, Gripper, Scale, ScaleReading
from powderbot.drivers.sim.arm import SimArm
from powderbot.drivers.sim.scale import SimScale


class Calls:
    """A device that answers every call with its own name and arguments."""

    name = "fake"
    readability_mg = 0.1

    def __getattr__(self, method: str) -> Any:
        async def call(*args: Any) -> tuple[str, tuple[Any, ...]]:
            return method, args

        return call


async def test_each_base_forwards_every_call_with_its_arguments() -> None:
    fake: Any = Calls()
    dyn = DynamicsFactor(0.5, 0.5, 0.5)
    arm, gripper = ForwardingArm(fake), ForwardingGripper(fake)
    scale, camera = ForwardingScale(fake), ForwardingCamera(fake)
    got: list[Any] = [
        await arm.move_path([], dyn, None),
        await arm.shake(0.002, dyn, 3),
        await gripper.grip(10, 20),
        await scale.read_stable(4.0),
        await scale.zero(),
        await camera.frame(0.5),
    ]
    assert got == [
        ("move_path", ([], dyn, None)),
        ("shake", (0.002, dyn, 3)),
        ("grip", (10, 20)),
        ("read_stable", (4.0,)),
        ("zero", (10.0,)),
        ("frame", (0.5,)),
    ]
    assert (arm.name, scale.readability_mg) == ("fake", 0.1)


async def test_wrappers_are_their_protocols_and_unwrap_to_the_driver() -> None:
    lab = load_lab()
    devices = build_devices(lab, builtin_library().get("sugar"), LoopClock())
    faulty, _ = inject_faults(devices, FaultsConfig(), seed=0)
    assert isinstance(faulty.arm, Arm) and isinstance(faulty.gripper, Gripper)
    assert isinstance(faulty.scale, Scale) and isinstance(faulty.camera, Camera)
    assert isinstance(devices.scale, PlausibleScale) and isinstance(faulty.scale, FaultyScale)
    assert isinstance(innermost(faulty.scale), SimScale) and isinstance(innermost(faulty.arm), SimArm)
    # a driver's extras, at run time (not part of the Arm protocol, hence untyped)
    assert cast(Any, faulty.arm).path_log is cast(Any, innermost(faulty.arm)).path_log
    await faulty.scale.connect()
    assert isinstance(await faulty.scale.read(), ScaleReading)
