"""Subcommands of the ``linebackend`` command line, one module each."""
