"""Errors pytest-pbs raises for bad input.

Each message says what was wrong, where it came from, and how to fix it.
"""


class PbsInputError(ValueError):
    """A value given to pytest-pbs (option, marker argument, file content) is invalid."""


class PbsMissingExtraError(ImportError):
    """An optional dependency (a pip extra of pytest-pbs) is not installed."""

    def __init__(
        self, module: str, extra: str | None = None, *, install: str | None = None
    ) -> None:
        how = install if install is not None else f"pip install 'pytest-pbs[{extra}]'"
        super().__init__(f"{module} is not installed; install it with: {how}")
        self.module = module
        self.extra = extra


class PbsUsageError(PbsInputError):
    """A pbs test uses pytest-pbs wrongly in a way each of its cells repeats (``pbs_cell.run``
    given a built policy instead of a factory, say): the plugin says it once for the session
    and exits with code 4, each cell item fails with one line pointing there."""
