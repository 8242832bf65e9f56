"""Bridges from lab-automation frameworks to a running powderbot daemon.

Here live the SiLA 2 server (`powderbot sila`, `sila_server.py` with its Feature Definition
`PowderDosing.sila.xml`) and the PyLabRobot `PowderDispenserBackend` (`pylabrobot_backend.py`), both
forwarding to the daemon through the public HTTP client (`controller/service/client.py`), with
`daemon_jobs.py` holding what they share: submitting a job and following it on the event stream.

They import third-party frameworks (sila2, pylabrobot) that the controller itself does not need,
so only the CLI (`controller/cli/sila.py`, inside its run function) and the tests import this room.
"""
