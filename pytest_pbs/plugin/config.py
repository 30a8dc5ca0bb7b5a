"""``PbsConfig``: the options of one pytest run, read once and sent to every xdist worker.

The process that sees the command line (the only one without xdist, else the controller)
reads every ``--pbs-*`` flag and ``pbs_*`` ini key once
(:func:`pytest_pbs.options.read_session_options`: command line > ini > default), validates the
executor options, draws the session's random seed and run id, and freezes it all in a
:class:`PbsConfig`. xdist workers get that very object through ``workerinput`` (pytest-randomly
sends its seed the same way), so every process of a run agrees on every value.
"""

from __future__ import annotations

import secrets
import tempfile
import uuid
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import pytest

from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import (
    OPTIONS,
    OPTIONS_BY_NAME,
    SESSION_OPTIONS,
    SessionOptions,
    read_session_options,
)
from pytest_pbs.options.values import is_random
from pytest_pbs.run.executors import ExecutorSettings, executor_settings

__all__ = ["ERROR_PREFIX", "WORKERINPUT_KEY", "PbsConfig", "is_worker", "read_config"]

#: The one ``workerinput`` key the plugin sends to xdist workers.
WORKERINPUT_KEY = "pbs_config"
#: What every pytest-pbs usage error begins with (the controller recognises them by it).
ERROR_PREFIX = "pytest-pbs:"


@dataclass(frozen=True)
class PbsConfig:
    """Every option of one pytest run, and the values its processes must share.

    Attributes
    ----------
    options : SessionOptions
        The ``--pbs-*`` flags and ``pbs_*`` ini keys, validated.
    executor : ExecutorSettings
        ``--pbs-executor`` and the Ray options, validated.
    random_seed : int
        The session's one draw behind every ``seed="random"`` (markers included).
    run_id : str
        Id of this run in the rollout journals.
    early_dir : str
        Folder of ``--pbs-early-stop``'s decision board (made by its first decision).
    journal_root : str or None
        Where this run journals its rollouts: the report directory, a session temporary
        folder under xdist (see :attr:`journal_is_temp`), or None.
    journal_is_temp : bool
        Whether :attr:`journal_root` is a temporary folder the controller removes at the end.
    """

    options: SessionOptions
    executor: ExecutorSettings
    random_seed: int
    run_id: str
    early_dir: str
    journal_root: str | None = None
    journal_is_temp: bool = False

    @property
    def report_dir(self) -> Path | None:
        """``--pbs-report`` (None: no reports)."""
        return Path(self.options.report) if self.options.report else None

    @property
    def run_seed(self) -> int:
        """The session's seed: ``--pbs-seed`` / ``pbs_seed``, the random draw, or the default."""
        raw = self.raw_seed
        if raw is None:
            return int(OPTIONS_BY_NAME["seed"].default)
        return self.random_seed if is_random(raw) else int(str(raw).strip())

    @property
    def raw_seed(self) -> object:
        """The seed as given on the command line or in the ini file (None: not given)."""
        options = self.options
        return options.test_command_line.get("seed", options.test_ini.get("seed"))

    @property
    def seed_was_random(self) -> bool:
        """Whether the session's seed is ``random``."""
        return is_random(self.raw_seed)

    @property
    def gated(self) -> bool:
        """Whether a baseline gates the run (``--pbs-baseline`` or ``--pbs-compare``)."""
        return bool(self.options.baseline) or self.options.compare is not None

    @property
    def early_stop_run_wide(self) -> bool:
        """Whether ``--pbs-early-stop`` / ini ``pbs_early_stop`` asks it of every test."""
        return bool(self.options.test_value("early_stop"))

    def to_workerinput(self) -> dict[str, object]:
        """The plain form that travels in ``workerinput``."""
        data = asdict(self)
        data["options"] = self.options.to_json()
        return data

    @classmethod
    def from_workerinput(cls, workerinput: dict[str, Any]) -> PbsConfig:
        """The controller's :class:`PbsConfig`, in an xdist worker."""
        data = dict(workerinput[WORKERINPUT_KEY])
        data["options"] = SessionOptions.from_json(data["options"])
        data["executor"] = ExecutorSettings(**data["executor"])
        return cls(**data)


def is_worker(config: pytest.Config) -> bool:
    """Whether this process is an xdist worker."""
    return hasattr(config, "workerinput")


def read_config(config: pytest.Config) -> PbsConfig:
    """This process's :class:`PbsConfig`: sent by the controller to a worker, else read here.

    Raises
    ------
    PbsInputError
        For an invalid value or combination, naming the option it came from.
    """
    if is_worker(config):
        return PbsConfig.from_workerinput(config.workerinput)  # type: ignore[attr-defined]
    command_line = {spec.name: config.getoption(f"pbs_{spec.name}") for spec in OPTIONS}
    command_line |= {spec.name: config.getoption(f"pbs_{spec.name}") for spec in SESSION_OPTIONS}
    ini = {spec.name: config.getini(spec.ini) for spec in OPTIONS}
    ini |= {spec.name: config.getini(spec.ini_key) for spec in SESSION_OPTIONS if spec.ini}
    options = read_session_options(command_line, ini)
    executor = executor_settings(options.executor)
    _check_combinations(options, executor, config.getoption("numprocesses", None))
    # the one draw behind every seed="random" of this session (markers included)
    random_seed = secrets.randbits(32)
    # only named here: the first early-stop decision creates it (removed at the end)
    early = Path(tempfile.gettempdir()) / f"pytest-pbs-early-{uuid.uuid4().hex}"
    pbs = PbsConfig(options, executor, random_seed, uuid.uuid4().hex, str(early))
    return _with_journal(pbs, config)


def _with_journal(pbs: PbsConfig, config: pytest.Config) -> PbsConfig:
    """Where the run journals: the report directory, or under xdist a session temporary
    folder (a crashed worker's finished rollouts are read back from it)."""
    report_dir = pbs.report_dir
    if report_dir is not None:
        _check_writable_dir(report_dir, "report directory --pbs-report")
        return replace(pbs, journal_root=str(report_dir))
    if getattr(config.option, "dist", "no") != "no":
        temp = tempfile.mkdtemp(prefix="pytest-pbs-journal-")
        return replace(pbs, journal_root=temp, journal_is_temp=True)
    return pbs


def _check_combinations(
    options: SessionOptions, executor: ExecutorSettings, workers: object
) -> None:
    """Refuse options that are valid alone but not together, before any rollout runs."""
    if options.baseline and options.compare is not None:
        raise PbsInputError("--pbs-baseline and --pbs-compare are exclusive: give one")
    for flag, given in (
        ("--pbs-compare-fail", bool(options.compare_fail)),
        ("--pbs-baseline-strict", options.baseline_strict),
    ):
        if given and not options.baseline and options.compare is None:
            raise PbsInputError(f"{flag} needs --pbs-baseline or --pbs-compare")
    if options.resume and not options.report:
        raise PbsInputError(
            "--pbs-resume needs --pbs-report=DIR: the journal of the interrupted run lives "
            "in that directory"
        )
    if options.save is not None or options.autosave:
        _check_writable_dir(Path(options.store), "run store --pbs-store")
    if executor.name == "ray" and workers not in (None, 0, "0"):
        raise PbsInputError(
            f"--pbs-executor=ray cannot be combined with -n {workers}: the Ray executor runs "
            "every cell's rollouts on its actors from one pytest process (the first item of a "
            "test submits all its cells), so xdist workers would each submit the whole test "
            "again; drop -n (or use -n 0) and size the pool with --pbs-ray-cpus / "
            "--pbs-ray-actors"
        )


def _check_writable_dir(path: Path, where: str) -> None:
    """Refuse, before any rollout runs, an output folder that cannot be created or written.

    A file is created and removed there: ``os.access`` calls a read-only folder writable for
    root, a real write does not.
    """
    if path.exists() and not path.is_dir():
        raise PbsInputError(f"{where} {str(path)!r} is a file, not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".pbs-write-check-"):
            pass
    except OSError as exc:
        raise PbsInputError(
            f"{where} {str(path)!r} is not writable ({type(exc).__name__}: "
            f"{exc.strerror or exc}); give a directory you can write to"
        ) from None
