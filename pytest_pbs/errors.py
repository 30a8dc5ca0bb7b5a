"""Errors pytest-pbs raises for bad input.

Each message says what was wrong, where it came from, and how to fix it.
"""


class PbsInputError(ValueError):
    """A value given to pytest-pbs (option, marker argument, file content) is invalid."""


class PbsMissingExtraError(ImportError):
    """An optional dependency (a pip extra of pytest-pbs) is not installed."""

    def __init__(self, module: str, extra: str) -> None:
        super().__init__(
            f"{module} is not installed; install it with: pip install 'pytest-pbs[{extra}]'"
        )
        self.module = module
        self.extra = extra
