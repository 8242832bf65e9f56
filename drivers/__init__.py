"""I/O only: the typed protocols the controller talks to, and one room per kind of device.

Nothing here decides anything. Rooms: `balances/`, `robotiq/`, `franka/`, `realsense/` (each
device's codec, driver and emulator side by side), `sim/` (the simulated lab), `replay/` (session
recording and replay), `lab/` (the lab's physical layout and powders as plain records). Codecs are
pure functions (bytes in, typed values out), tested with vectors from the manuals.

drivers/ imports nothing from `powderbot.models`, `powderbot.statecharts` or `powderbot.controller`
(the `rooms` import contract in pyproject.toml enforces it).
"""
