"""The lab as the controller reads it: the validated lab file, the devices it names, logging.

The physical records the drivers also need (poses, safe zone, container, camera ROIs, powders) live
one layer down in `powderbot.drivers.lab`; this room adds the procedure's parameters on top.
"""
