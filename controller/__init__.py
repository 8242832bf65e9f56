"""Orchestration: the controller object the statechart drives, the scoop and dispense loops,
the fill sampler, motions, configuration, the job store, the daemon and the CLI."""
