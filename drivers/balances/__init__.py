"""Laboratory balances: one sans-IO codec per wire protocol, one driver per vendor, and an emulator.

`*_codec.py` are named for the protocol (SBI, Ohaus-style lines, MT-SICS) and are pure functions of
bytes; `sartorius.py`, `fisherbrand.py`, `mettler.py` are the drivers over `serial_balance`'s
line transport; `emulator.py` speaks each protocol on a pty for tests and `powderbot emulate`.
"""

from typing import Literal

BalanceProtocol = Literal["sbi", "ohaus", "mtsics"]
PROTOCOLS: tuple[BalanceProtocol, ...] = ("sbi", "ohaus", "mtsics")  # the line formats the emulator speaks
