"""The Robotiq 2F-85 gripper over Modbus RTU: register codec, asyncio driver, and a pty emulator."""
