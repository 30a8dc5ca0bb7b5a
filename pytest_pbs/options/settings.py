"""The per-test options: one value per pbs test, resolved marker > command line > ini > default.

Each option has a command-line flag (``--pbs-grid``), an ini key (``pbs_grid``), possibly a
marker argument (``@pytest.mark.pbs(grid=...)``) and a CLI flag of ``pytest-pbs analyze``
(``--grid``). Values are validated with the place they came from, so an error says e.g.
"invalid grid '0' from marker argument grid= of test_x: must be an integer >= 1".
:func:`resolve_settings` combines them into one test's :class:`PbsSettings`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from pytest_pbs.core.factors import FactorSpec, parse_factors
from pytest_pbs.core.seeding import Feasibility
from pytest_pbs.core.stats.selection import SelectionRule
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError
from pytest_pbs.options import values as parse

#: Default ceiling on one test's budget grid^2 x K (a guard against typos such as grid=10000).
DEFAULT_MAX_ROLLOUTS = 200_000
#: The most cells per side; far above any useful grid, below what exhausts memory in collection.
MAX_GRID = 200


@dataclass(frozen=True)
class OptionSpec:
    """One option and every place it can be set.

    Attributes
    ----------
    name : str
        Field name in :class:`PbsSettings` (and marker argument, where ``marker`` is true).
    help : str
        Help text shown by ``pytest --help`` and ``pytest-pbs analyze --help``.
    parse : callable
        ``parse(value, where, name) -> value`` validating a raw value.
    default : object
        Value when set nowhere (already parsed).
    marker : bool
        Whether ``@pytest.mark.pbs`` accepts it.
    cli : bool
        Whether ``pytest-pbs analyze`` accepts it (as ``--<name with dashes>``).
    metavar : str
        Placeholder shown in help.
    ini_type : type
        The plain type a TOML config may give besides a string (``int`` for ``pbs_grid = 3``).
    const : str or None
        The value of the bare flag (``--pbs-early-stop`` means ``on``); ``None``: a value is
        required.
    """

    name: str
    help: str
    parse: Callable[[object, str, str], Any]
    default: Any
    marker: bool = True
    cli: bool = True
    metavar: str = "VALUE"
    ini_type: type = str
    const: str | None = None

    @property
    def flag(self) -> str:
        """The pytest command-line flag, e.g. ``--pbs-max-window``."""
        return "--pbs-" + self.name.replace("_", "-")

    @property
    def cli_flag(self) -> str:
        """The ``pytest-pbs`` flag, e.g. ``--max-window``."""
        return "--" + self.name.replace("_", "-")

    @property
    def ini(self) -> str:
        """The ini key, e.g. ``pbs_max_window``."""
        return "pbs_" + self.name


OPTIONS: tuple[OptionSpec, ...] = (
    OptionSpec(
        "grid",
        "grid cells per side N (default 7)",
        parse.positive_int,
        7,
        metavar="N",
        ini_type=int,
    ),
    OptionSpec(
        "k",
        "rollouts per cell K (default 20)",
        parse.positive_int,
        20,
        cli=False,
        metavar="K",
        ini_type=int,
    ),
    OptionSpec(
        "seed",
        "run seed (default 0; 'random' draws one and prints it); seeds positions, rollouts and "
        "permutations",
        parse.seed,
        0,
        metavar="S",
        ini_type=int,
    ),
    OptionSpec(
        "alpha",
        "family-wise error level of the scan (default 0.05)",
        parse.probability,
        0.05,
        metavar="A",
        ini_type=float,
    ),
    OptionSpec(
        "permutations",
        "label permutations of the scan (default 999; 0 skips it)",
        parse.nonnegative_int,
        999,
        marker=False,
        metavar="R",
        ini_type=int,
    ),
    OptionSpec(
        "select",
        "cell selection: significant (default), mixture, kneedle, top:M, subset (any shape) or "
        "margin:D (the estimated region {p >= mean + D})",
        parse.selection,
        SelectionRule("significant"),
        metavar="RULE",
    ),
    OptionSpec(
        "max_window",
        "largest scan window side W in cells (default 3)",
        parse.positive_int,
        3,
        metavar="W",
        ini_type=int,
    ),
    OptionSpec(
        "strategy",
        "search strategy: uniform (default; the paper's), random, adaptive, sequential or "
        "refine (splits the blind spot's edge cells 2 x 2); "
        "multi-stage strategies run one stage per pytest run and need --pbs-report",
        parse.strategy,
        "uniform",
        cli=False,
        metavar="NAME",
    ),
    OptionSpec(
        "max_fr",
        "fail when the overall failure rate exceeds this",
        parse.bounded_rate,
        None,
        cli=False,
        metavar="FR",
        ini_type=float,
    ),
    OptionSpec(
        "max_llr",
        "fail when the region LLR exceeds this",
        parse.nonnegative_float,
        None,
        cli=False,
        metavar="LLR",
        ini_type=float,
    ),
    OptionSpec(
        "max_rollouts",
        f"refuse a test whose budget grid^2 x K exceeds this many rollouts (default "
        f"{DEFAULT_MAX_ROLLOUTS:,}); raise it when you mean it",
        parse.positive_int,
        DEFAULT_MAX_ROLLOUTS,
        cli=False,
        metavar="Q",
        ini_type=int,
    ),
    OptionSpec(
        "early_stop",
        "decide within one run in S stages (bare flag: 10; off by default): every cell gets its "
        "first rollouts before any gets more, and the run stops once the verdict is settled "
        "(group-sequential scan, alpha spent over the stages; later items skip as not needed)",
        parse.early_stop,
        0,
        cli=False,
        metavar="S",
        const="on",
    ),
    OptionSpec(
        "batch",
        "rollouts pbs_cell.run steps in lockstep per worker, one batched policy call per step "
        "(default 1); outcomes do not depend on it",
        parse.positive_int,
        1,
        cli=False,
        metavar="B",
        ini_type=int,
    ),
)


OPTIONS_BY_NAME: dict[str, OptionSpec] = {spec.name: spec for spec in OPTIONS}
MARKER_ARGS = ("workspace", "feasible", *[s.name for s in OPTIONS if s.marker], "factors")
#: The marker's signature, as ``pytest --markers`` shows it (generated, so it cannot drift).
MARKER_HELP = (
    "pbs(workspace=None, feasible=None, "
    + ", ".join(f"{name}=None" for name in MARKER_ARGS[2:])
    + "): search the distractor workspace for positional blind spots; the test runs once per "
    "grid cell with the pbs_cell fixture (workspace and feasible default to the scene's own "
    "when the test calls pbs_cell.run)"
)


@dataclass(frozen=True)
class PbsSettings:
    """Resolved settings of one pbs-marked test.

    Attributes
    ----------
    workspace : Workspace or None
        Distractor workspace; None until :meth:`PbsCell.run <pytest_pbs.run.cell.PbsCell.run>`
        takes the scene's (a marker without ``workspace=``).
    grid, k, seed, permutations, max_window : int
        See the options of the same names.
    alpha : float
        Family-wise error level.
    select : SelectionRule
        Cell selection rule.
    max_fr, max_llr : float or None
        Extra thresholds.
    strategy : str
        Search strategy (budget ``Q = grid**2 * k``).
    max_rollouts : int
        Ceiling on the budget (a guard against typos).
    batch : int
        Rollouts :meth:`PbsCell.run <pytest_pbs.run.cell.PbsCell.run>` steps in lockstep (an
        execution setting: not in :meth:`to_json`, the statistics never see it).
    early_stop : int
        Stages of ``--pbs-early-stop`` (0: off, the whole budget in one stage).
    feasible : callable or None
        Scene feasibility test for sampling positions.
    factors : tuple of FactorSpec
        Factor axes crossed with the grid (marker argument ``factors=``; empty: none). In
        :meth:`to_json` only when there are some, so a test without factors is unchanged.
    from_scene : frozenset of str
        ``"workspace"`` and / or ``"feasible"``: what the marker left out, which
        :meth:`PbsCell.run <pytest_pbs.run.cell.PbsCell.run>` takes from the scene it builds
        (``scene.workspace``, ``scene.is_feasible``). Not in :meth:`to_json`.
    """

    workspace: Workspace | None
    grid: int = 7
    k: int = 20
    seed: int = 0
    alpha: float = 0.05
    permutations: int = 999
    select: SelectionRule = field(default_factory=lambda: SelectionRule("significant"))
    max_window: int = 3
    max_fr: float | None = None
    max_llr: float | None = None
    strategy: str = "uniform"
    max_rollouts: int = DEFAULT_MAX_ROLLOUTS
    batch: int = 1
    early_stop: int = 0
    feasible: Feasibility | None = None
    factors: tuple[FactorSpec, ...] = ()
    from_scene: frozenset[str] = frozenset()

    def require_workspace(self) -> Workspace:
        """The workspace, or a usage error saying where it should have come from.

        Raises
        ------
        PbsInputError
            When the marker gave none and no scene has given one yet.
        """
        if self.workspace is None:
            raise PbsInputError(
                "the pbs marker gives no workspace=: pbs_cell.run(scene=...) takes the scene's "
                "own workspace; a test that drives its rollouts itself (pbs_cell.positions, "
                "pbs_cell.record) must give workspace=(xmin, xmax, ymin, ymax)"
            )
        return self.workspace

    def to_json(self) -> dict[str, object]:
        """JSON-serialisable form (without ``feasible``; ``workspace`` None until taken from
        the scene)."""
        factors = {"factors": [f.to_json() for f in self.factors]} if self.factors else {}
        workspace = None if self.workspace is None else list(self.workspace.as_tuple())
        return factors | {
            "workspace": workspace,
            "grid": self.grid,
            "k": self.k,
            "seed": self.seed,
            "alpha": self.alpha,
            "permutations": self.permutations,
            "select": str(self.select),
            "max_window": self.max_window,
            "max_fr": self.max_fr,
            "max_llr": self.max_llr,
            "strategy": self.strategy,
            "max_rollouts": self.max_rollouts,
            **({"early_stop": self.early_stop} if self.early_stop else {}),
        }

    @classmethod
    def from_json(cls, obj: Mapping[str, Any]) -> PbsSettings:
        """Inverse of :meth:`to_json`."""
        workspace = obj["workspace"]
        return cls(
            workspace=None if workspace is None else Workspace.from_sequence(workspace),
            grid=obj["grid"],
            k=obj["k"],
            seed=obj["seed"],
            alpha=obj["alpha"],
            permutations=obj["permutations"],
            select=SelectionRule.parse(obj["select"]),
            max_window=obj["max_window"],
            max_fr=obj["max_fr"],
            max_llr=obj["max_llr"],
            strategy=obj.get("strategy", "uniform"),
            max_rollouts=obj.get("max_rollouts", DEFAULT_MAX_ROLLOUTS),
            early_stop=obj.get("early_stop", 0),
            factors=tuple(FactorSpec.from_json(f) for f in obj.get("factors", ())),
        )


def resolve_settings(
    marker_kwargs: Mapping[str, object],
    command_line: Mapping[str, object],
    ini: Mapping[str, object],
    test_name: str,
    *,
    session_random_seed: int | None = None,
    seed_was_random: bool = False,
) -> PbsSettings:
    """Combine marker, command-line and ini values (in that precedence) and validate them.

    Parameters
    ----------
    marker_kwargs
        Keyword arguments of ``@pytest.mark.pbs``.
    command_line
        Raw ``--pbs-*`` values by option name (``None`` = not given). Values already parsed
        (e.g. a seed drawn by the controller) are accepted too.
    ini
        Raw ini values by option name (``None`` or ``""`` = not set).
    test_name
        Named in errors about marker arguments.
    session_random_seed
        The one seed this session drew for ``seed="random"`` (the controller's, so every
        xdist worker uses the same); ``None`` refuses ``"random"`` here.
    seed_was_random
        Whether the command-line / ini seed was ``random`` (already drawn into an integer).

    Raises
    ------
    PbsInputError
        For an unknown marker argument, an invalid value (the message names where it came
        from), or a staged strategy without a workspace.
    """
    unknown = sorted(set(marker_kwargs) - set(MARKER_ARGS))
    if unknown:
        raise PbsInputError(
            f"unknown argument(s) {', '.join(unknown)} in @pytest.mark.pbs of {test_name}; "
            f"valid: {', '.join(MARKER_ARGS)}"
        )
    workspace, feasible, from_scene = _scene_arguments(marker_kwargs, test_name)
    values, sources, random_seed = _option_values(
        marker_kwargs, command_line, ini, test_name, session_random_seed
    )
    _leave_own_stages_alone(values, sources, bool(marker_kwargs.get("factors")))
    _check_combination(values, sources, test_name, random_seed or seed_was_random)
    factors = parse_factors(
        marker_kwargs.get("factors"), f"marker argument factors= of {test_name}"
    )
    _check_factors_and_staging(values, sources, factors, workspace is not None, test_name)
    return PbsSettings(
        workspace=workspace,
        feasible=feasible,
        factors=factors,
        from_scene=from_scene,
        **values,
    )


def _option_values(
    marker_kwargs: Mapping[str, object],
    command_line: Mapping[str, object],
    ini: Mapping[str, object],
    test_name: str,
    session_random_seed: int | None,
) -> tuple[dict[str, Any], dict[str, str], bool]:
    """Every option's parsed value and where it came from (marker > command line > ini >
    default), and whether the seed was drawn for ``random``."""
    values: dict[str, Any] = {}
    sources: dict[str, str] = {}
    random_seed = False
    for spec in OPTIONS:
        if spec.marker and marker_kwargs.get(spec.name) is not None:
            raw, where = marker_kwargs[spec.name], f"marker argument {spec.name}= of {test_name}"
        elif command_line.get(spec.name) is not None:
            raw, where = command_line[spec.name], f"command-line option {spec.flag}"
        elif ini.get(spec.name) not in (None, ""):
            raw, where = ini[spec.name], f"ini option {spec.ini}"
        else:
            values[spec.name] = spec.default
            sources[spec.name] = "the default"
            continue
        sources[spec.name] = where
        if spec.name == "seed" and parse.is_random(raw):
            if session_random_seed is None:
                raise PbsInputError(
                    f"seed 'random' from {where} cannot be drawn here: give an integer seed"
                )
            # one draw per session, shared by every worker, so the run can be reproduced
            values["seed"] = session_random_seed
            random_seed = True
            continue
        values[spec.name] = spec.parse(raw, where, spec.name)
    return values, sources, random_seed


def _leave_own_stages_alone(
    values: dict[str, Any], sources: dict[str, str], has_factors: bool
) -> None:
    """A run-wide ``--pbs-early-stop`` (or ini) leaves a test with stages of its own (its
    marker's strategy) or with factor axes at its full budget instead of failing it."""
    if not values["early_stop"] or sources["early_stop"].startswith("marker"):
        return
    own_stages = sources["strategy"].startswith("marker") and values["strategy"] != "uniform"
    if own_stages or has_factors:
        values["early_stop"] = 0
        sources["early_stop"] = "the default"


def _check_factors_and_staging(
    values: Mapping[str, Any],
    sources: Mapping[str, str],
    factors: tuple[FactorSpec, ...],
    has_workspace: bool,
    test_name: str,
) -> None:
    """Refuse factor axes with a staged strategy or past the rollout budget, and a staged
    strategy without a workspace."""
    if factors and values["strategy"] != "uniform":
        raise PbsInputError(
            f"marker argument factors= of {test_name} needs strategy 'uniform' (got "
            f"{values['strategy']!r} from {sources['strategy']}): a staged search plans its "
            "positions per test, not per level combination"
        )
    combos = math.prod(len(f.levels) for f in factors)
    budget = values["grid"] ** 2 * values["k"] * combos
    if factors and budget > values["max_rollouts"]:
        raise PbsInputError(
            f"{test_name} would run grid^2 x K x level combinations = {values['grid']}^2 x "
            f"{values['k']} x {combos} = {budget:,} rollouts, more than max_rollouts "
            f"{values['max_rollouts']:,}; pass --pbs-max-rollouts={budget} if you mean it"
        )
    if not has_workspace and values["strategy"] != "uniform":
        raise PbsInputError(
            f"@pytest.mark.pbs of {test_name} gives no workspace=, but strategy "
            f"{values['strategy']!r} (from {sources['strategy']}) plans its positions at "
            "collection, before any scene is built: give workspace=(xmin, xmax, ymin, ymax) "
            "(and feasible=)"
        )


def _scene_arguments(
    marker_kwargs: Mapping[str, object], test_name: str
) -> tuple[Workspace | None, Feasibility | None, frozenset[str]]:
    """The marker's ``workspace=`` and ``feasible=``, and which of them it left to the scene.

    ``workspace=`` may be a scene (anything with a ``workspace``); ``feasible=`` a callable or
    an object with ``is_feasible``. An argument left out is the scene's own: ``pbs_cell.run``
    takes it from the scene it builds.
    """
    from_scene = frozenset(name for name in ("workspace", "feasible") if name not in marker_kwargs)
    workspace = None
    if "workspace" in marker_kwargs:
        value = marker_kwargs["workspace"]
        value = getattr(value, "workspace", value)
        workspace = Workspace.from_sequence(
            value, where=f"marker argument workspace= of {test_name}"
        )
    feasible = marker_kwargs.get("feasible")
    if feasible is not None and not callable(feasible):
        feasible = getattr(feasible, "is_feasible", None)
        if not callable(feasible):
            raise PbsInputError(
                f"marker argument feasible= of {test_name} must be a callable (x, y) -> bool "
                "or an object with is_feasible(x, y)"
            )
    return workspace, feasible, from_scene


def _check_combination(
    values: Mapping[str, Any], sources: Mapping[str, str], test_name: str, random_seed: bool
) -> None:
    """Settings that are valid alone but not together (each message names both sources)."""
    from pytest_pbs.core.stats.selection import check_permutations

    problem = check_permutations(values["permutations"], values["alpha"])
    if problem is not None:
        raise PbsInputError(
            f"{problem} (R from {sources['permutations']}, alpha from {sources['alpha']}, "
            f"in {test_name})"
        )
    grid, k = values["grid"], values["k"]
    if grid > MAX_GRID:
        raise PbsInputError(
            f"grid {grid} (from {sources['grid']}) of {test_name} is above the limit of "
            f"{MAX_GRID} cells per side ({grid * grid:,} test items)"
        )
    budget = grid * grid * k
    if budget > values["max_rollouts"]:
        raise PbsInputError(
            f"{test_name} would run grid^2 x K = {grid}^2 x {k} = {budget:,} rollouts (grid from "
            f"{sources['grid']}, K from {sources['k']}), more than max_rollouts "
            f"{values['max_rollouts']:,}; pass --pbs-max-rollouts={budget} if you mean it"
        )
    if values["early_stop"]:
        where = sources["early_stop"]
        if values["strategy"] != "uniform":
            raise PbsInputError(
                f"early stop (from {where}) of {test_name} runs the uniform search in stages "
                f"within one run; strategy {values['strategy']!r} (from {sources['strategy']}) "
                "has stages of its own: drop one of them"
            )
        if values["permutations"] <= 0:
            raise PbsInputError(
                f"early stop (from {where}) of {test_name} decides with the permutation scan, "
                f"and permutations is 0 (from {sources['permutations']}): give R >= 1/alpha"
            )
        if values["max_fr"] is not None or values["max_llr"] is not None:
            raise PbsInputError(
                f"early stop (from {where}) of {test_name} decides on the scan alone; max_fr / "
                "max_llr are thresholds on the whole run's numbers, which a stopped run does "
                "not have: drop them or early stop"
            )
    if random_seed and values["strategy"] != "uniform":
        from pytest_pbs.core.search import get_strategy

        if get_strategy(values["strategy"]).n_stages > 1:
            raise PbsInputError(
                f"strategy {values['strategy']!r} (from {sources['strategy']}) of {test_name} "
                "runs in stages, one per pytest run, and every stage must use the same seed: "
                f"a 'random' seed (from {sources['seed']}) would restart it at stage 1 every run; "
                "give a fixed --pbs-seed"
            )
    if values["strategy"] != "uniform":
        _check_strategy_budget(values, sources, test_name)


def _check_strategy_budget(
    values: Mapping[str, Any], sources: Mapping[str, str], test_name: str
) -> None:
    """Refuse a budget grid^2 x K the strategy cannot spend (checked per stage otherwise, in
    every cell item of the test)."""
    from pytest_pbs.core.search import get_strategy

    grid, k = values["grid"], values["k"]
    try:
        get_strategy(values["strategy"]).check_budget(grid * grid, grid * grid * k)
    except PbsInputError as exc:
        raise PbsInputError(
            f"{exc}: {test_name} has grid^2 x K = {grid}^2 x {k} (grid from {sources['grid']}, "
            f"K from {sources['k']}, strategy from {sources['strategy']}); raise K or choose "
            "another strategy"
        ) from None


def parse_positive_int(value: object, where: str, name: str) -> int:
    """Validate an integer >= 1 (for session-wide options outside :data:`OPTIONS`)."""
    return parse.positive_int(value, where, name)


def parse_option(name: str, raw: object, where: str) -> Any:
    """Validate a single option value (used by the CLI and by session-wide options)."""
    spec = OPTIONS_BY_NAME[name]
    return spec.parse(raw, where, name)
