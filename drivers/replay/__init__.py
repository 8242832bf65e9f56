"""Session recording and replay drivers."""
