"""Subcommands of the ``persense`` command line, one module each."""
