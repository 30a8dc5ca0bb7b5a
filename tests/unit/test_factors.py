"""Factor specs, level seeds and the factor tests, against statsmodels and by simulation."""

from __future__ import annotations

import numpy as np
import pytest

from pytest_pbs.core.analysis import analyze
from pytest_pbs.core.factor_analysis import LevelRun, analyze_factors
from pytest_pbs.core.factors import (
    escaped_id,
    level_combinations,
    level_id,
    level_indices,
    level_seed,
    parse_factors,
)
from pytest_pbs.core.records import RolloutRecord
from pytest_pbs.core.seeding import cell_positions
from pytest_pbs.core.stats.factors import additive_deviance, factor_test, strata_deviance
from pytest_pbs.core.stats.multiple_testing import holm
from pytest_pbs.core.workspace import Grid, Workspace
from pytest_pbs.errors import PbsInputError

WHERE = "marker argument factors= of test_x"


# ---------------------------------------------------------------- specs
def test_categorical_and_continuous_specs() -> None:
    specs = parse_factors({"distractor": ["orange_cube", "red_mug"], "yaw": (-15, 15, 3)}, WHERE)
    assert [s.name for s in specs] == ["distractor", "yaw"]
    assert specs[0].kind == "categorical" and specs[0].levels == ("orange_cube", "red_mug")
    assert specs[1].kind == "continuous" and specs[1].levels == (-15.0, 0.0, 15.0)
    combos = level_combinations(specs)
    assert len(combos) == 6 and combos[0] == {"distractor": "orange_cube", "yaw": -15.0}
    assert level_id(combos[1]) == "distractor=orange_cube-yaw=0"
    assert level_indices(specs, combos[5]) == (1, 2)
    assert parse_factors(None, WHERE) == () and parse_factors({}, WHERE) == ()


@pytest.mark.parametrize(
    ("raw", "named"),
    [
        ({"d": ["a"]}, "1 level"),
        ({"d": ["a", "a"]}, "level 'a' twice"),
        ({"d": ["a", {"x": 1}]}, "level {'x': 1}"),
        ({"d": "abc"}, "'abc'"),
        ({"yaw": (15, -15, 3)}, "lo 15 must be below hi -15"),
        ({"yaw": (-15, 15, 1)}, "levels 1"),
        ({"yaw": (-15, 15, 2.5)}, "levels 2.5"),
        ({"yaw": (-15, float("nan"), 3)}, "nan"),
        ({"camera yaw": [1, 2]}, "'camera yaw'"),
        ({"k": [1, 2]}, "'k' "),
        ([("d", [1, 2])], "must be a dict"),
        ({"d": ["", "b"]}, "empty level"),
    ],
)
def test_bad_specs_name_the_bad_value(raw: object, named: str) -> None:
    with pytest.raises(PbsInputError, match="test_x") as info:
        parse_factors(raw, WHERE)
    assert named in str(info.value)


def test_level_seeds_are_pure_and_leave_the_no_factor_case_alone() -> None:
    assert level_seed(7, ()) == 7
    assert level_seed(7, (0,)) == level_seed(7, (0,))
    seeds = {level_seed(7, (i, j)) for i in range(3) for j in range(3)}
    assert len(seeds) == 9 and 7 not in seeds
    assert level_seed(8, (0,)) != level_seed(7, (0,))
    grid = Grid(Workspace(0, 1, 0, 1), 3)
    a = cell_positions(grid, 1, 2, 4, level_seed(7, (0,)))
    b = cell_positions(grid, 1, 2, 4, level_seed(7, (1,)))
    assert [p.x for p in a] != [p.x for p in b]  # each level draws its own positions


# ---------------------------------------------------------------- models vs statsmodels
def _glm_deviance(n: np.ndarray, f: np.ndarray, with_levels: bool) -> float:
    sm = pytest.importorskip("statsmodels.api")
    s, levels = n.shape
    rows, y = [], []
    for i in range(s):
        for j in range(levels):
            x = np.zeros(s + (levels - 1 if with_levels else 0))
            x[i] = 1
            if with_levels and j > 0:
                x[s + j - 1] = 1
            rows.append(x)
            y.append([f[i, j], n[i, j] - f[i, j]])
    fit = sm.GLM(np.array(y), np.array(rows), family=sm.families.Binomial()).fit()
    return float(fit.deviance)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_deviances_match_statsmodels(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = rng.integers(4, 12, (12, 3))
    p = np.clip(rng.uniform(0.15, 0.6, (12, 1)) * np.array([1.0, 1.4, 0.7]), 0, 1)
    f = rng.binomial(n, p)
    f[:, 0] = np.maximum(f[:, 0], 1)  # keep every stratum informative for the GLM
    f = np.minimum(f, n - 1)
    assert additive_deviance(n, f)[0] == pytest.approx(_glm_deviance(n, f, True), abs=1e-6)
    assert strata_deviance(n, f) == pytest.approx(_glm_deviance(n, f, False), abs=1e-6)


def test_decomposition_and_uninformative_strata() -> None:
    rng = np.random.default_rng(5)
    n = rng.integers(3, 9, (20, 2))
    f = rng.binomial(n, 0.3)
    result = factor_test(n, f, replicates=0, rng=rng)
    assert result.any_lr == pytest.approx(result.main_lr + result.interaction_lr, abs=1e-7)
    # strata with no failure (or no success) change nothing
    padded_n = np.vstack([n, [[5, 5], [4, 6]]])
    padded_f = np.vstack([f, [[0, 0], [4, 6]]])
    again = factor_test(padded_n, padded_f, replicates=0, rng=rng)
    assert again.any_lr == pytest.approx(result.any_lr)
    assert again.strata == result.strata


def test_separation_converges() -> None:
    # level 1 never fails: its log-odds drift to -inf, the deviance still converges
    n = np.full((6, 2), 8)
    f = np.array([[3, 0], [4, 0], [2, 0], [5, 0], [1, 0], [6, 0]])
    deviance, fitted = additive_deviance(n, f)
    assert np.isfinite(deviance) and fitted[:, 1].max() < 1e-6
    assert factor_test(n, f, replicates=99, rng=np.random.default_rng(0)).any_p <= 0.05


def test_holm_matches_statsmodels() -> None:
    multitest = pytest.importorskip("statsmodels.stats.multitest")
    p = [0.01, 0.04, 0.03, 0.5]
    expected = multitest.multipletests(p, method="holm")[1]
    assert holm(p) == pytest.approx(list(expected))


# ---------------------------------------------------------------- by simulation
def _simulate(effect: float, local: bool, rng: np.random.Generator) -> np.ndarray:
    """A 16-cell x 2-level table: base rate 0.15, a 4-cell blind spot at 0.5 in level 0;
    level 1 adds ``effect`` in the blind spot only (local) or everywhere."""
    base = np.full(16, 0.15)
    base[:4] = 0.5
    p = np.stack([base, base.copy()], axis=1)
    if local:
        p[:4, 1] = np.clip(p[:4, 1] + effect, 0, 1)
    else:
        p[:, 1] = np.clip(p[:, 1] + effect, 0, 1)
    n = np.full((16, 2), 6)
    return np.stack([n, rng.binomial(n, p)])


@pytest.mark.slow
def test_false_alarms_at_alpha_without_a_factor_effect() -> None:
    rng = np.random.default_rng(11)
    sims, alpha = 150, 0.05
    hits = {"any": 0, "main": 0, "interaction": 0}
    for _ in range(sims):
        n, f = _simulate(0.0, True, rng)
        result = factor_test(n, f, replicates=39, rng=rng)
        hits["any"] += result.any_p <= alpha
        hits["main"] += result.main_p <= alpha
        hits["interaction"] += result.interaction_p <= alpha
    bound = alpha + 3 * np.sqrt(alpha * (1 - alpha) / sims)  # 0.103
    assert max(hits.values()) / sims <= bound, hits


@pytest.mark.slow
def test_power_with_a_factor_effect() -> None:
    """The blind spot gone at level 1 (local), or every cell +0.25 at level 1 (a shift):
    the factor's p-value min(1, 2 min(any, main)) finds them (benchmarks/factor_tests.py
    has the full power curves)."""
    rng = np.random.default_rng(12)
    sims, alpha = 30, 0.05

    def factor_p(n: np.ndarray, f: np.ndarray) -> float:
        result = factor_test(n, f, replicates=99, rng=rng)
        return min(1.0, 2 * min(result.any_p, result.main_p))

    local = sum(factor_p(*_simulate(-0.4, True, rng)) <= alpha for _ in range(sims))
    shift = sum(factor_p(*_simulate(0.25, False, rng)) <= alpha for _ in range(sims))
    # far above the 5 % of no effect (the local effect sits in 4 of 16 cells at K = 6)
    assert local / sims >= 0.25 and shift / sims >= 0.75, (local, shift)


def _tables_with_margins(n: np.ndarray, f: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
    """Brute force: every table with f's row and column sums, and its exact conditional law
    ``prod C(n, f)`` (normalised)."""
    import itertools

    from scipy.special import comb

    rows, cols = f.sum(axis=1), f.sum(axis=0)
    tables, weights = [], []
    for values in itertools.product(*[range(int(v) + 1) for v in n.ravel()]):
        table = np.array(values).reshape(n.shape)
        if (table.sum(axis=1) == rows).all() and (table.sum(axis=0) == cols).all():
            tables.append(table)
            weights.append(float(np.prod(comb(n, table))))
    return tables, np.array(weights) / sum(weights)


@pytest.mark.slow
def test_margin_tables_follow_the_exact_conditional_law() -> None:
    from scipy.stats import chisquare

    from pytest_pbs.core.stats.factors import margin_tables

    n = np.array([[3, 2, 2], [2, 4, 1], [4, 3, 2]])
    f = np.array([[2, 0, 1], [1, 3, 0], [3, 1, 2]])
    tables, law = _tables_with_margins(n, f)
    draws = margin_tables(n, f, 20_000, np.random.default_rng(0))
    assert (draws.sum(axis=2) == f.sum(axis=1)).all() and (draws.sum(axis=1) == f.sum(axis=0)).all()
    assert (draws >= 0).all() and (draws <= n).all()
    index = {tuple(t.ravel()): i for i, t in enumerate(tables)}
    observed = np.bincount([index[tuple(d.ravel())] for d in draws], minlength=len(tables))
    keep = law * 20_000 >= 5
    expected = law[keep] * 20_000
    stat = chisquare(observed[keep], expected * observed[keep].sum() / expected.sum())
    assert stat.pvalue > 1e-3, (observed, law * 20_000)


@pytest.mark.slow
def test_interaction_p_matches_the_enumerated_conditional_p() -> None:
    """The Monte Carlo p estimates the exact conditional P(D* >= D | both margins)."""
    n = np.array([[3, 3], [3, 3], [3, 3], [2, 4]])
    f = np.array([[3, 0], [0, 2], [2, 1], [1, 2]])
    tables, law = _tables_with_margins(n, f)
    observed = additive_deviance(n, f)[0]
    exact = float(
        sum(
            w
            for t, w in zip(tables, law, strict=True)
            if additive_deviance(n, t)[0] >= observed - 1e-9
        )
    )
    result = factor_test(n, f, replicates=3999, rng=np.random.default_rng(4))
    se = np.sqrt(exact * (1 - exact) / 3999)
    assert abs(result.interaction_p - exact) <= 4 * se + 1 / 4000, (result.interaction_p, exact)


@pytest.mark.slow
@pytest.mark.parametrize(("levels", "k", "logit_shift"), [(2, 4, 0.0), (3, 6, 1.0)])
def test_interaction_size_holds_on_the_seven_by_seven_grid(
    levels: int, k: int, logit_shift: float
) -> None:
    """No interaction (the field of docs/factors-simulation.md; or a logit-additive shift at the
    last level): P(interaction p <= 0.05) <= 0.05 + 2 SE."""
    rng = np.random.default_rng([21, levels, k, round(logit_shift)])
    field = np.full((7, 7), 0.15)
    field[1:3, 1:3] = 0.5
    logit = np.log(field / (1 - field)).reshape(-1, 1).repeat(levels, axis=1)
    logit[:, -1] += logit_shift
    p = 1 / (1 + np.exp(-logit))
    n = np.full(p.shape, k)
    sims, hits = 200, 0
    for _ in range(sims):
        hits += factor_test(n, rng.binomial(n, p), replicates=19, rng=rng).interaction_p <= 0.05
    assert hits / sims <= 0.05 + 2 * np.sqrt(0.05 * 0.95 / sims), hits


# ---------------------------------------------------------------- across level combinations
def _runs(grid: Grid, rng: np.random.Generator, yaw_levels: tuple[float, ...]) -> list[LevelRun]:
    runs = []
    for d in ("a", "b"):
        for yaw in yaw_levels:
            records = []
            for row in range(grid.n):
                for col in range(grid.n):
                    for _ in range(6):
                        x0, x1, y0, y1 = grid.cell_bounds(row, col)
                        x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
                        rate = 0.1 + (0.7 if d == "b" and row < 2 and col < 2 else 0.0)
                        records.append(RolloutRecord(x=x, y=y, failed=bool(rng.random() < rate)))
            runs.append(LevelRun({"d": d, "yaw": yaw}, tuple(records), f"t[d={d}-yaw={yaw}]"))
    return runs


def test_analyze_factors_finds_the_factor_the_blind_spot_depends_on() -> None:
    grid = Grid(Workspace(0, 1, 0, 1), 4)
    specs = parse_factors({"d": ["a", "b"], "yaw": (-10, 10, 2)}, WHERE)
    runs = _runs(grid, np.random.default_rng(3), specs[1].levels)
    result = analyze_factors(runs, specs, grid, permutations=99, seed=1)
    assert result.depends_on == ("d",) and result.interacts == ("d",)
    d, yaw = result.effects
    assert d.holm_p <= 0.05 < yaw.holm_p
    # the per-level map of b finds the blind spot, the same scan as a test of its own
    b = d.levels[1].analysis
    pooled = [r for run in runs if run.levels["d"] == "b" for r in run.records]
    assert b.scan_p == analyze(pooled, grid, permutations=99, seed=1).scan_p
    assert b.scan_p is not None and b.scan_p <= 0.05
    # two continuous factors would be mapped; one is not
    assert result.maps == ()


def test_map_over_two_continuous_factors() -> None:
    specs = parse_factors({"yaw": (-20, 20, 3), "pitch": (-10, 10, 3)}, WHERE)
    rng = np.random.default_rng(4)
    runs = []
    for combo in level_combinations(specs):
        rate = 0.8 if combo["yaw"] == 20 and combo["pitch"] == 10 else 0.05
        records = tuple(
            RolloutRecord(x=0.5, y=0.5, failed=bool(rng.random() < rate)) for _ in range(20)
        )
        runs.append(LevelRun(combo, records))
    grid = Grid(Workspace(0, 1, 0, 1), 1)  # the distractor fixed: one cell
    result = analyze_factors(runs, specs, grid, permutations=99, seed=2)
    (fmap,) = result.maps
    assert (fmap.x.name, fmap.y.name) == ("yaw", "pitch")
    cell = fmap.analysis.cell(2, 2)  # row = pitch 10, col = yaw 20
    assert cell.n == 20 and cell.failures >= 10
    assert fmap.analysis.scan_p is not None and fmap.analysis.scan_p <= 0.05
    assert {r.cells[0] for r in fmap.analysis.regions} >= {(2, 2)}


@pytest.mark.parametrize(
    "text", ["plain", "tasse_ü", "a\\b", "tab\there", "new\nline", "\x1b\x7f", "日本", "\U0001f600"]
)
def test_escaped_id_is_pytests_own_escaping(text: str) -> None:
    """Reference: pytest's own id escaping (a private helper, read here only as the oracle)."""
    from _pytest.compat import ascii_escaped

    assert escaped_id(text) == ascii_escaped(text)
