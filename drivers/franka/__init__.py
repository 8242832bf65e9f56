"""The Franka FR3: the franky driver and the arm's kinematics (reach and joint limits)."""
