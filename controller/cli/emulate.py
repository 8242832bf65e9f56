"""`powderbot emulate balance|gripper`: a fake device on a pty, to try a driver or a lab file without hardware."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from powderbot.controller.cli.arg_types import finite_float, port_number, seed_int
from powderbot.controller.cli.common import integer

if TYPE_CHECKING:  # the CLI's start-up imports only argparse; each command imports what it runs
    from powderbot.drivers.balances import BalanceProtocol
    from powderbot.drivers.balances.emulator import BalanceEmulator
    from powderbot.drivers.faults import FaultsConfig
    from powderbot.drivers.protocols import Clock


_DRIVERS = {"sbi": "sartorius-sbi", "ohaus": "fisherbrand", "mtsics": "mt-sics"}


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from powderbot.drivers.balances import PROTOCOLS

    emulate = subparsers.add_parser("emulate", help="serve an emulated device until Ctrl-C")
    devices = emulate.add_subparsers(dest="device", metavar="DEVICE", required=True)
    balance = devices.add_parser(
        "balance",
        help="a balance speaking SBI, the Ohaus-style protocol or MT-SICS on a pty or TCP",
        description="Prints where it listens: a pty path (point the scale's `port` at it with bytesize 8, "
        "parity N: a pty accepts only 8N1) or, with --tcp, a socket:// URL (a serial-to-Ethernet "
        "converter). --load-rate-mg-s changes the load while it runs, as powder pouring onto the pan "
        "would; the reading is unstable while it changes.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    balance.add_argument("--protocol", choices=PROTOCOLS, required=True, help="the wire protocol")
    balance.add_argument("--mass-mg", type=_mass_mg, default=0.0, help="load on the pan at start, mg")
    balance.add_argument("--capacity-g", type=_capacity_g, default=220.0, help="capacity (MT-SICS: beyond it `S +`)")
    balance.add_argument("--unit", choices=("g", "mg", "kg"), default="g", help="the displayed unit")
    balance.add_argument(
        "--settle-s", type=_non_negative, default=0.3, help="unstable this long after a tare or zero, s"
    )
    balance.add_argument("--unstable", action="store_true", help="never stable (a draught, a vibrating bench)")
    balance.add_argument(
        "--load-rate-mg-s", type=finite_float, default=0.0, help="change the load by this many mg per second"
    )
    balance.add_argument(
        "--load-until-mg", type=_mass_mg, default=None, help="stop changing the load here (default: capacity or 0)"
    )
    balance.add_argument("--tcp", type=port_number, default=None, metavar="PORT",
                         help="serve TCP on this port (0: any free one) instead of a pty")
    balance.add_argument("--host", default="127.0.0.1", help="address to bind with --tcp")
    balance.add_argument("--auto-print", action="store_true", help="print weights continuously")
    _fault_options(balance, "scale_silent=0.01,scale_nan=0.02")
    balance.set_defaults(func=_run_balance)
    gripper = devices.add_parser(
        "gripper",
        help="a Robotiq 2F-85 speaking Modbus RTU on a pty",
        description="Prints the pty path; point the gripper's `port` at it (driver 'robotiq-rtu').",
    )
    gripper.add_argument("--device-id", type=integer(0, 247), default=9, help="Modbus device id (default 9)")
    gripper.add_argument("--object-position", type=integer(0, 255), default=None,
    help="gPO at which closing fingers meet an object",
    )
    _fault_options(gripper, "gripper_fault=0.05")
    gripper.set_defaults(func=_run_gripper)


def _fault_options(parser: argparse.ArgumentParser, example: str) -> None:
    parser.add_argument(
        "--faults",
        default="none",
        help=f"injected faults, as the lab file's [faults]: none, random or kind=rate,… (e.g. {example})",
    )
    parser.add_argument("--fault-seed", type=seed_int, default=0, help="seed of the injected faults (default 0)")


def _faults(args: argparse.Namespace) -> FaultsConfig:
    from powderbot.drivers.faults import parse_faults

    return parse_faults(args.faults, seed=args.fault_seed)  # ConfigError (exit 2) names a wrong kind


def _non_negative(text: str) -> float:
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be ≥ 0, got {text!r}")
    return value


def _mass_mg(text: str) -> float:
    """A load in mg: finite and within ±10 kg (no balance the emulator plays weighs more)."""
    value = finite_float(text)
    if abs(value) > 1e7:
        raise argparse.ArgumentTypeError(f"a load must be within ±1e7 mg (10 kg), got {text!r}")
    return value


def _capacity_g(text: str) -> float:
    value = finite_float(text)
    if not 0 < value <= 1e4:
        raise argparse.ArgumentTypeError(f"a capacity must be in (0, 10000] g, got {text!r}")
    return value


def _run_balance(args: argparse.Namespace) -> int:
    import asyncio

    faults = _faults(args)
    until = args.load_until_mg
    if until is not None and args.load_rate_mg_s != 0 and (until - args.mass_mg) * args.load_rate_mg_s < 0:
        from powderbot.drivers.errors import ConfigError

        raise ConfigError(  # main() prints it as one line, exit 2
            f"--load-until-mg {until:g} lies behind a load that starts at {args.mass_mg:g} mg "
            f"and changes by {args.load_rate_mg_s:g} mg/s"
        )
    asyncio.run(_serve_balance(args, faults))
    return 0


async def _serve_balance(args: argparse.Namespace, faults: FaultsConfig | None = None) -> None:
    import asyncio

    from powderbot.drivers.balances.emulator import BalanceEmulator
    from powderbot.drivers.clock import real_clock

    protocol: BalanceProtocol = args.protocol
    emulator = BalanceEmulator(
        protocol, mass_mg=args.mass_mg, unit=args.unit, capacity_g=args.capacity_g, settle_s=args.settle_s,
        faults=faults,
    )
    emulator.auto_print = args.auto_print
    emulator.stable = not args.unstable
    if args.tcp is not None:
        where = await emulator.start_tcp(args.host, args.tcp)
        link = "TCP"
    else:
        where = await emulator.start_pty()
        link = "8N1"
    print(f"{protocol} balance emulator on {where} (driver {_DRIVERS[protocol]!r}, {link}); Ctrl-C to stop", flush=True)
    ramp = None
    if args.load_rate_mg_s:
        until = args.load_until_mg
        if until is None:
            until = args.capacity_g * 1000.0 * 1.05 if args.load_rate_mg_s > 0 else 0.0
        ramp = asyncio.get_running_loop().create_task(
            _ramp(emulator, args.load_rate_mg_s, until, not args.unstable, real_clock())
        )
    try:
        await asyncio.Event().wait()
    finally:
        if ramp is not None:
            ramp.cancel()
        await emulator.close()


async def _ramp(emulator: BalanceEmulator, rate_mg_s: float, until_mg: float, settles: bool, clock: Clock) -> None:
    """Change the load at `rate_mg_s` until `until_mg`; unstable while it changes, then as configured."""
    emulator.stable = False
    last = clock.now()
    while (until_mg - emulator.mass_mg) * rate_mg_s > 0:
        await clock.sleep(0.05)
        now = clock.now()
        moved = emulator.mass_mg + rate_mg_s * (now - last)
        last = now
        emulator.mass_mg = min(moved, until_mg) if rate_mg_s > 0 else max(moved, until_mg)
    emulator.stable = settles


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
