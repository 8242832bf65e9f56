"""I/O only: the typed protocols the controller talks to, and one module per real device.

Nothing here decides anything. `drivers.sim` is the simulated lab, `drivers.replay` records and
replays sessions. Codecs are pure functions (bytes in, typed values out) so they can be tested with
vectors from the manuals. Drivers may import `powderbot.controller.config` and
`powderbot.controller.materials` (plain data), nothing else of the controller.
"""
