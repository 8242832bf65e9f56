"""`powderbot emulate balance|gripper`: a fake device on a pty, to try a driver or a lab file without hardware."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    from powderbot.drivers.balances import BalanceProtocol
    from powderbot.drivers.faults import FaultsConfig


_DRIVERS = {"sbi": "sartorius-sbi", "ohaus": "fisherbrand", "mtsics": "mt-sics"}


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from powderbot.drivers.balances import PROTOCOLS

    emulate = subparsers.add_parser("emulate", help="serve an emulated device until Ctrl-C")
    devices = emulate.add_subparsers(dest="device", metavar="DEVICE", required=True)
    balance = devices.add_parser(
        "balance",
        help="a balance speaking SBI, the Ohaus-style protocol or MT-SICS on a pty",
        description="Prints the pty path; point the scale's `port` at it with bytesize 8, parity N "
        "(a pty accepts only 8N1).",
    )
    balance.add_argument("--protocol", choices=PROTOCOLS, required=True)
    balance.add_argument("--mass-mg", type=float, default=0.0, help="load on the pan (default 0)")
    balance.add_argument("--auto-print", action="store_true", help="print weights continuously")
    _fault_options(balance, "scale_silent=0.01,scale_nan=0.02")
    balance.set_defaults(func=_run_balance)
    gripper = devices.add_parser(
        "gripper",
        help="a Robotiq 2F-85 speaking Modbus RTU on a pty",
        description="Prints the pty path; point the gripper's `port` at it (driver 'robotiq-rtu').",
    )
    gripper.add_argument("--device-id", type=int, default=9, help="Modbus device id (default 9)")
    gripper.add_argument(
        "--object-position", type=int, default=None, help="gPO at which closing fingers meet an object"
    )
    _fault_options(gripper, "gripper_fault=0.05")
    gripper.set_defaults(func=_run_gripper)


def _fault_options(parser: argparse.ArgumentParser, example: str) -> None:
    parser.add_argument(
        "--faults",
        default="none",
        help=f"injected faults, as the lab file's [faults]: none, random or kind=rate,… (e.g. {example})",
    )
    parser.add_argument("--fault-seed", type=int, default=0, help="seed of the injected faults (default 0)")


def _faults(args: argparse.Namespace) -> FaultsConfig:
    from powderbot.drivers.faults import parse_faults

    return parse_faults(args.faults, seed=args.fault_seed)  # ConfigError (exit 2) names a wrong kind


def _run_balance(args: argparse.Namespace) -> int:
    import asyncio

    faults = _faults(args)
    asyncio.run(_serve_balance(args.protocol, args.mass_mg, args.auto_print, faults))
    return 0


async def _serve_balance(
    protocol: BalanceProtocol, mass_mg: float, auto_print: bool, faults: FaultsConfig | None = None
) -> None:
    import asyncio

    from powderbot.drivers.balances.emulator import BalanceEmulator

    emulator = BalanceEmulator(protocol, mass_mg=mass_mg, faults=faults)
    emulator.auto_print = auto_print
    path = await emulator.start_pty()
    print(
        f"{protocol} balance emulator on {path} (driver {_DRIVERS[protocol]!r}, 8N1); Ctrl-C to stop",
        flush=True,
    )
    try:
        await asyncio.Event().wait()
    finally:
        await emulator.close()


def _run_gripper(args: argparse.Namespace) -> int:
    import asyncio

    faults = _faults(args)
    asyncio.run(_serve_gripper(args.device_id, args.object_position, faults))
    return 0


async def _serve_gripper(device_id: int, object_position: int | None, faults: FaultsConfig | None = None) -> None:
    import asyncio

    from powderbot.drivers.robotiq.emulator import RobotiqEmulator  # imported when run, not for --help

    emulator = RobotiqEmulator(device_id=device_id, object_position=object_position, faults=faults)
    path = await emulator.start()
    print(
        f"Robotiq 2F-85 emulator on {path} (driver 'robotiq-rtu', device id {device_id}, Modbus RTU); Ctrl-C to stop",
        flush=True,
    )
    try:
        await asyncio.Event().wait()
    finally:
        await emulator.stop()
