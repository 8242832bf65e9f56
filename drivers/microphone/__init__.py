"""Contact microphones: the sounddevice (PortAudio) driver. The simulated one is drivers/sim/microphone.py."""
