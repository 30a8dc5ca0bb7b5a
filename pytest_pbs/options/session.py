"""The session-wide options: one value for the whole pytest run, read once.

:data:`SESSION_OPTIONS` declares every ``--pbs-*`` flag that is not a per-test setting
(``--pbs-report``, ``--pbs-baseline``, ``--pbs-resume`` ...). :func:`read_session_options` is the
one place the rule "command line > ini file > default" is written: it takes what pytest parsed
(every flag and ini key, per-test ones included), validates each value naming where it came
from, and returns a frozen :class:`SessionOptions`. The plugin calls it once per run, in the
process that sees the command line, and sends the result to its xdist workers.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pytest_pbs.core.defaults import DEFAULT_DEMOS, DEFAULT_STORE
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import values as parse
from pytest_pbs.options.settings import OPTIONS

#: Default of --pbs-max-error-rate: more errored rollouts than this share fail the session.
DEFAULT_MAX_ERROR_RATE = 0.1
#: The options ``--pbs-executor`` and the Ray ones (validated where the executors live).
EXECUTOR_OPTIONS = ("executor", "ray_address", "ray_cpus", "ray_gpus", "ray_actors")


@dataclass(frozen=True)
class SessionOptionSpec:
    """A session-wide option (one value for the whole pytest run, not per test).

    Attributes
    ----------
    name : str
        ``config.getoption`` destination without the ``pbs_`` prefix, e.g. ``"report"``.
    help : str
        Help text.
    kind : str
        ``"value"`` (takes an argument), ``"optional"`` (argument optional, ``""`` when bare),
        ``"flag"`` (no argument) or ``"append"`` (repeatable).
    default : object
        Value when not given.
    metavar : str
        Placeholder shown in help.
    ini : bool
        Whether an ini key ``pbs_<name>`` may set it (command line wins).
    parse : callable or None
        ``parse(value, where, name) -> value`` validating a given value; None keeps it as
        given (a flag, a name, a path, or the executor options, checked by the executors).
    """

    name: str
    help: str
    kind: str = "value"
    default: object = None
    metavar: str = "VALUE"
    ini: bool = False
    parse: Callable[[object, str, str], object] | None = None

    @property
    def flag(self) -> str:
        """The pytest command-line flag, e.g. ``--pbs-compare-fail``."""
        return "--pbs-" + self.name.replace("_", "-")

    @property
    def ini_key(self) -> str:
        """The ini key, e.g. ``pbs_report``."""
        return "pbs_" + self.name


SESSION_OPTIONS: tuple[SessionOptionSpec, ...] = (
    SessionOptionSpec(
        "report",
        "write <stem>.report.json, <stem>.rollouts.jsonl, HTML and manifest per pbs test into "
        "DIR; <stem>.report.json is the baseline file --pbs-baseline reads (commit those, not "
        "the folder: it also holds the rollout journals and lock files)",
        metavar="DIR",
        ini=True,
    ),
    SessionOptionSpec(
        "baseline",
        "gate against an earlier run's <stem>.report.json (a file, a directory of them, or a "
        "stored run id): "
        "fail only on a new or grown blind spot or a significant rise; given 2 or more times, "
        "the runs are a family of retrained checkpoints and the gate passes what is within "
        "their variation",
        kind="append",
        default=[],
        metavar="REPORT",
    ),
    SessionOptionSpec(
        "baseline_strict",
        "fail a pbs test the baseline (--pbs-baseline / --pbs-compare) has no entry for; "
        "without it such a test runs ungated, reported as 'not gated: no baseline entry'",
        kind="flag",
    ),
    SessionOptionSpec(
        "save",
        f"save this run's reports into the store ({DEFAULT_STORE}/), optionally named",
        kind="optional",
        metavar="NAME",
    ),
    SessionOptionSpec("autosave", f"save every run into the store ({DEFAULT_STORE}/)", kind="flag"),
    SessionOptionSpec(
        "compare",
        "gate against a stored run of this machine (the latest by default; "
        "<machine>/<stem> names another machine's), like --pbs-baseline",
        kind="optional",
        metavar="ID",
    ),
    SessionOptionSpec(
        "compare_fail",
        "fail when a field rose too much against the baseline or stored run, e.g. fr:+0.05 or "
        "region_llr:+20%% (repeatable)",
        kind="append",
        default=[],
        metavar="EXPR",
    ),
    SessionOptionSpec(
        "store",
        f"directory of the run store (default {DEFAULT_STORE})",
        default=DEFAULT_STORE,
        metavar="DIR",
    ),
    SessionOptionSpec(
        "demos",
        f"demonstrations the demo-collection manifest asks for (default {DEFAULT_DEMOS})",
        metavar="N",
        parse=parse.positive_int,
    ),
    SessionOptionSpec(
        "control",
        "also run every cell's seeds with the distractor removed (pbs_cell.distractor_present is "
        "False there) and report both arms side by side",
        kind="flag",
    ),
    SessionOptionSpec(
        "resume",
        "reuse every rollout journaled in the --pbs-report directory by an interrupted run with "
        "the same settings, and run only the missing ones",
        kind="flag",
    ),
    SessionOptionSpec(
        "rollout_timeout",
        "a rollout run with run_rollout that takes longer than S seconds becomes an error "
        "outcome (SIGALRM in the worker's main thread; see pytest_pbs.run.deadline for the limits)",
        metavar="S",
        ini=True,
        parse=parse.positive_seconds,
    ),
    SessionOptionSpec(
        "max_error_rate",
        "fail the session when more than this share of a test's rollouts ended in an error "
        "(default 0.1), whatever the blind-spot verdict",
        default=None,
        metavar="RATE",
        ini=True,
        parse=parse.bounded_rate,
    ),
    SessionOptionSpec(
        "allow_pickle",
        "let load_policy load pickle-based weight files (.bin, .pt, .pth, .ckpt): only for "
        "checkpoints you trust, since unpickling runs code",
        kind="flag",
    ),
    SessionOptionSpec(
        "executor",
        "where pbs_cell.run's rollouts run: 'process' (the pytest process or xdist worker, "
        "default) or 'ray' (actors on a Ray cluster, see --pbs-ray-address)",
        metavar="NAME",
        ini=True,
    ),
    SessionOptionSpec(
        "ray_address",
        "the Ray cluster of --pbs-executor=ray: 'local' (start one on this machine's cores, "
        "default), 'auto' (join the one 'ray start' made) or ray://HOST:PORT",
        metavar="ADDRESS",
        ini=True,
    ),
    SessionOptionSpec(
        "ray_cpus",
        "CPUs each Ray rollout actor reserves (default 1; fractions allowed)",
        metavar="N",
        ini=True,
    ),
    SessionOptionSpec(
        "ray_gpus",
        "GPUs each Ray rollout actor reserves (default 0; fractions such as 0.25 share a GPU)",
        metavar="N",
        ini=True,
    ),
    SessionOptionSpec(
        "ray_actors",
        "Ray rollout actors to start (default: as many as the cluster's CPUs and GPUs fit)",
        metavar="N",
        ini=True,
    ),
)

SESSION_OPTIONS_BY_NAME: dict[str, SessionOptionSpec] = {s.name: s for s in SESSION_OPTIONS}


@dataclass(frozen=True)
class SessionOptions:
    """Every option of one pytest run, validated (see :data:`SESSION_OPTIONS` for each).

    Per-test options given on the command line or in the ini file are kept apart
    (:attr:`test_command_line`, :attr:`test_ini`): a marker argument still overrides them,
    test by test, in :func:`~pytest_pbs.options.resolve_settings`.

    Attributes
    ----------
    report, store : str or None
        ``--pbs-report`` (None: no reports), ``--pbs-store``.
    baseline : tuple of str
        Every ``--pbs-baseline`` given (several: a family of checkpoints).
    baseline_strict : bool
        ``--pbs-baseline-strict``: a test the baseline has no entry for fails.
    save, compare : str or None
        ``--pbs-save`` / ``--pbs-compare``: None when absent, ``""`` when given bare.
    autosave, control, resume, allow_pickle : bool
        The flags of the same names.
    compare_fail : tuple of str
        The ``--pbs-compare-fail`` expressions, as given.
    demos : int
        ``--pbs-demos``.
    rollout_timeout : float or None
        ``--pbs-rollout-timeout`` in seconds (None: no limit).
    max_error_rate : float
        ``--pbs-max-error-rate``.
    executor : dict
        ``name -> (value, where)`` of :data:`EXECUTOR_OPTIONS` that were set, for
        :func:`pytest_pbs.run.executors.executor_settings`.
    test_command_line, test_ini : dict
        Per-test option values from the command line and from the ini file, validated
        (as given: ``seed`` may be ``"random"``); the ini holds only what the command line
        left unset.
    """

    report: str | None = None
    baseline: tuple[str, ...] = ()
    baseline_strict: bool = False
    save: str | None = None
    autosave: bool = False
    compare: str | None = None
    compare_fail: tuple[str, ...] = ()
    store: str = DEFAULT_STORE
    demos: int = DEFAULT_DEMOS
    control: bool = False
    resume: bool = False
    rollout_timeout: float | None = None
    max_error_rate: float = DEFAULT_MAX_ERROR_RATE
    allow_pickle: bool = False
    executor: dict[str, tuple[object, str]] = field(default_factory=dict)
    test_command_line: dict[str, object] = field(default_factory=dict)
    test_ini: dict[str, object] = field(default_factory=dict)

    def test_value(self, name: str) -> object:
        """The parsed run-wide value of per-test option ``name`` (None when set nowhere)."""
        from pytest_pbs.options.settings import OPTIONS_BY_NAME

        spec = OPTIONS_BY_NAME[name]
        for source, where in (
            (self.test_command_line, f"command-line option {spec.flag}"),
            (self.test_ini, f"ini option {spec.ini}"),
        ):
            if name in source:
                return spec.parse(source[name], where, name)
        return None

    def to_json(self) -> dict[str, object]:
        """A plain form (lists, dicts, strings and numbers) for xdist's ``workerinput``."""
        data = dict(self.__dict__)
        data["compare_fail"] = list(self.compare_fail)
        data["baseline"] = list(self.baseline)
        data["executor"] = {name: list(pair) for name, pair in self.executor.items()}
        return data

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> SessionOptions:
        """Inverse of :meth:`to_json`."""
        fields = dict(data)
        fields["compare_fail"] = tuple(fields.get("compare_fail", ()))
        fields["baseline"] = tuple(fields.get("baseline", ()))
        fields["executor"] = {k: (v[0], str(v[1])) for k, v in fields.get("executor", {}).items()}
        return cls(**fields)


def _given(value: object) -> bool:
    return value is not None and value != ""


def _per_test(
    command_line: Mapping[str, object], ini: Mapping[str, object]
) -> tuple[dict[str, object], dict[str, object]]:
    """The per-test options set run-wide, validated: ``(from the command line, from the ini)``."""
    from_command_line: dict[str, object] = {}
    from_ini: dict[str, object] = {}
    for spec in OPTIONS:
        raw = command_line.get(spec.name)
        if raw == "":
            raise PbsInputError(
                f"empty value from command-line option {spec.flag}: give a value or leave the "
                "option out"
            )
        if raw is not None:
            spec.parse(raw, f"command-line option {spec.flag}", spec.name)
            from_command_line[spec.name] = raw
        elif _given(ini.get(spec.name)):
            raw = ini[spec.name]
            spec.parse(raw, f"ini option {spec.ini}", spec.name)
            from_ini[spec.name] = raw
    return from_command_line, from_ini


def read_session_options(
    command_line: Mapping[str, object], ini: Mapping[str, object]
) -> SessionOptions:
    """Every option of the run, command line over ini file over default, validated once.

    Parameters
    ----------
    command_line
        ``name -> value`` as pytest parsed the flags (``config.getoption("pbs_<name>")``) for
        every per-test and session option; None (or ``""`` for a value option) = not given.
    ini
        ``name -> value`` of the ini keys (``config.getini("pbs_<name>")``); None or ``""``
        = not set.

    Raises
    ------
    PbsInputError
        For an invalid value, naming the flag or ini key it came from.
    """
    test_command_line, test_ini = _per_test(command_line, ini)
    values: dict[str, Any] = {"test_command_line": test_command_line, "test_ini": test_ini}
    executor: dict[str, tuple[object, str]] = {}
    for spec in SESSION_OPTIONS:
        raw, where = command_line.get(spec.name), f"command-line option {spec.flag}"
        if spec.kind == "value" and not _given(raw) and spec.ini:
            raw, where = ini.get(spec.name), f"ini option {spec.ini_key}"
        if spec.name in EXECUTOR_OPTIONS:
            if _given(raw):
                executor[spec.name] = (raw, where)
        elif spec.kind == "flag":
            values[spec.name] = bool(raw)
        elif spec.kind == "append":
            values[spec.name] = tuple(str(v) for v in raw) if isinstance(raw, (list, tuple)) else ()
        elif spec.kind == "optional":
            values[spec.name] = None if raw is None else str(raw)
        elif _given(raw):
            values[spec.name] = raw if spec.parse is None else spec.parse(raw, where, spec.name)
    values["executor"] = executor
    return SessionOptions(**values)


def parse_session_float(value: object, where: str, name: str, *, rate: bool) -> float:
    """Validate a session-wide number: a rate in [0, 1], or a positive number of seconds."""
    if rate:
        return parse.bounded_rate(value, where, name)
    return parse.positive_seconds(value, where, name)


def register_options(
    addoption: Callable[..., object], addini: Callable[..., object], *, typed_ini: bool = False
) -> None:
    """Declare every ``--pbs-*`` flag and ini key, per-test and session-wide, in one place.

    Parameters
    ----------
    addoption
        ``parser.getgroup("pbs").addoption`` (pytest's argparse-like signature).
    addini
        ``parser.addini``.
    typed_ini
        Declare ini keys as ``int | str`` etc. (pytest >= 9.2), so that a TOML config may give
        ``pbs_grid = 3`` as a number; the value is then validated as from the command line.
    """
    for spec in OPTIONS:
        extra: dict[str, str] = {} if spec.const is None else {"nargs": "?", "const": spec.const}
        addoption(
            spec.flag,
            dest=f"pbs_{spec.name}",
            default=None,
            metavar=spec.metavar,
            help=spec.help,
            **extra,
        )
        if typed_ini and spec.ini_type is not str:
            addini(spec.ini, help=spec.help, type=spec.ini_type | str, default=None)
        else:
            addini(spec.ini, help=spec.help, default=None)
    for session_spec in SESSION_OPTIONS:
        _register_session_option(addoption, session_spec)
        if session_spec.ini:
            addini(session_spec.ini_key, help=session_spec.help, default=None)


def _register_session_option(addoption: Callable[..., object], spec: SessionOptionSpec) -> None:
    dest = f"pbs_{spec.name}"
    if spec.kind == "flag":
        addoption(spec.flag, dest=dest, action="store_true", help=spec.help)
    elif spec.kind == "append":
        addoption(
            spec.flag,
            dest=dest,
            action="append",
            default=[],
            metavar=spec.metavar,
            help=spec.help,
        )
    elif spec.kind == "optional":
        addoption(
            spec.flag,
            dest=dest,
            nargs="?",
            const="",
            default=None,
            metavar=spec.metavar,
            help=spec.help,
        )
    else:
        addoption(spec.flag, dest=dest, default=spec.default, metavar=spec.metavar, help=spec.help)
