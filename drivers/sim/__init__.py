"""The simulated lab: one seeded PowderWorld shared by simulated arm, gripper, scale and camera."""
