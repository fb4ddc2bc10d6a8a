"""Subcommands of the ``lightfall`` command line, one module each (see :mod:`lightfall.cli`)."""
