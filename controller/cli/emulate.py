"""`powderbot emulate balance`: a fake balance on a pty, to try a driver or a lab file without hardware."""

from __future__ import annotations

import argparse
import asyncio

from powderbot.drivers.balances.emulator import PROTOCOLS, BalanceEmulator, BalanceProtocol

_DRIVERS = {"sbi": "sartorius-sbi", "ohaus": "fisherbrand", "mtsics": "mt-sics"}


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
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
    balance.set_defaults(func=_run_balance)


def _run_balance(args: argparse.Namespace) -> int:
    asyncio.run(_serve_balance(args.protocol, args.mass_mg, args.auto_print))
    return 0


async def _serve_balance(protocol: BalanceProtocol, mass_mg: float, auto_print: bool) -> None:
    emulator = BalanceEmulator(protocol, mass_mg=mass_mg)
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
