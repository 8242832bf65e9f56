"""The exit codes every `powderbot` command uses; scripts and the daemon's clients rely on them."""

EXIT_OK = 0
EXIT_FAILED = 1  # the job ran but missed its tolerance, or a check failed
EXIT_USAGE = 2  # bad usage, configuration or job
EXIT_DEVICE = 3  # a device fault
EXIT_ABORTED = 4  # aborted, or the source is depleted
EXIT_INTERRUPTED = 130
