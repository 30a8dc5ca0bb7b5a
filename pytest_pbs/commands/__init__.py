"""Subcommands of the ``pytest-pbs`` console script (see :mod:`pytest_pbs.cli`)."""
