"""The `powderbot` command line: `main` builds the parser, one module per command family.

Only the console script and tests import this package; commands import the rooms below them.
"""
