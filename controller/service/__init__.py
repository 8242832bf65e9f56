"""The daemon: the job store, the event bus, the HTTP API and the loop that runs queued jobs.

`client` is the public HTTP client for it. Nothing in the procedure imports this package.
"""
