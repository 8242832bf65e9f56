"""The physical lab as plain validated records: where things are, and what the powders are.

Drivers, the simulated lab, the models and the controller all read these; nothing here does I/O
or decides anything. The controller's lab file (`controller.lab.config.LabConfig`) extends
`LabLayout` with the procedure's parameters.
"""
