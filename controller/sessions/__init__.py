"""Recording a weighing session to a folder, and replaying one against the controller.

The file format and the replay drivers live in `powderbot.drivers.replay`; this room wires them to
a whole job (`powderbot weigh --record`, `powderbot replay`).
"""
