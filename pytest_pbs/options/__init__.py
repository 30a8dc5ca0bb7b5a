"""Every pytest-pbs option, defined once and shared by the plugin and the CLI (pure: no pytest).

- :mod:`~pytest_pbs.options.settings`: the per-test options (:data:`OPTIONS`), resolved
  marker > command line > ini > default into one test's :class:`PbsSettings`.
- :mod:`~pytest_pbs.options.session`: the session-wide options (:data:`SESSION_OPTIONS`), read
  once per run, command line > ini > default, into :class:`SessionOptions`; and
  :func:`register_options`, which declares every flag and ini key.
- :mod:`~pytest_pbs.options.values`: the validators, each naming where a bad value came from.
"""

from __future__ import annotations

from pytest_pbs.options.session import (
    DEFAULT_MAX_ERROR_RATE,
    EXECUTOR_OPTIONS,
    SESSION_OPTIONS,
    SESSION_OPTIONS_BY_NAME,
    SessionOptions,
    SessionOptionSpec,
    parse_session_float,
    read_session_options,
    register_options,
)
from pytest_pbs.options.settings import (
    DEFAULT_MAX_ROLLOUTS,
    MARKER_ARGS,
    MARKER_HELP,
    MAX_GRID,
    OPTIONS,
    OPTIONS_BY_NAME,
    OptionSpec,
    PbsSettings,
    parse_option,
    parse_positive_int,
    resolve_settings,
)

__all__ = [
    "DEFAULT_MAX_ERROR_RATE",
    "DEFAULT_MAX_ROLLOUTS",
    "EXECUTOR_OPTIONS",
    "MARKER_ARGS",
    "MARKER_HELP",
    "MAX_GRID",
    "OPTIONS",
    "OPTIONS_BY_NAME",
    "SESSION_OPTIONS",
    "SESSION_OPTIONS_BY_NAME",
    "OptionSpec",
    "PbsSettings",
    "SessionOptionSpec",
    "SessionOptions",
    "parse_option",
    "parse_positive_int",
    "parse_session_float",
    "read_session_options",
    "register_options",
    "resolve_settings",
]
