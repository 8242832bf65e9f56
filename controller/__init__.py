"""The procedure (the controller object the statechart drives, the scoop and dispense loops, the fill
sampler, motions, configuration, events) and, above it, sessions, the service, research and the CLI."""
