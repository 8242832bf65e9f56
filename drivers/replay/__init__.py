"""Session recording and replay drivers (PyLabRobot's capture/validate, for the whole lab).

`recorder` wraps a `Devices` bundle and writes a session folder; `replay` answers from one and
checks every command; `session`, `codec`, `compare`, `frames` and `surface` are their parts.
The file format is described in docs/replay.md. Only tests, the CLI and the daemon import this.
"""
