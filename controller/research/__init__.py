"""Offline research tooling above the procedure and the service: the paper's experiments (with the
DEM pipeline), training the policy and the scoop and audio models, and the daemon soak.

Nothing that runs a weighing imports this package; only the CLI and the tests do.
"""
