"""The Intel RealSense D405: the pyrealsense2 driver and `.db3` recording playback."""
