"""Fake devices that speak the real wire protocols over a pty or TCP, for driver tests and demos.

Unlike `drivers.sim` (a physics world behind the Scale protocol), these exercise the real drivers
byte for byte. Only tests and `powderbot emulate` import them.
"""
