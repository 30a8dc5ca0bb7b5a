"""Before/after numbers of a mitigation round (docs/method.md §5, step 4)."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import TypedDict

from pytest_pbs.core.documents import ReportJson


class RoundNumbers(TypedDict):
    """One run's numbers in ``mitigation.json`` (``before`` / ``after``)."""

    fr: float | None
    region_llr: float | None
    morans_i: float | None
    fr_in_region: float | None
    fr_out_region: float | None
    n_rollouts: int | None
    scan_p: float | None
    regions: list[list[list[int]]]


def split_failure_rate(
    report: ReportJson, region: Iterable[tuple[int, int]]
) -> tuple[float | None, float | None]:
    """Failure rate inside and outside a set of cells (error outcomes excluded)."""
    cells = {(int(r), int(c)) for r, c in region}
    n_in = f_in = n_out = f_out = 0
    for cell in report["cells"]:
        if (int(cell["row"]), int(cell["col"])) in cells:
            n_in += int(cell["n"])
            f_in += int(cell["failures"])
        else:
            n_out += int(cell["n"])
            f_out += int(cell["failures"])
    return (f_in / n_in if n_in else None, f_out / n_out if n_out else None)


def round_numbers(report: ReportJson, region: Iterable[tuple[int, int]]) -> RoundNumbers:
    """``fr``, ``region_llr``, ``morans_i``, ``fr_in_region``, ``fr_out_region``, ``n_rollouts``,
    ``scan_p`` of one run, the in/out split taken over the mitigated region's cells."""
    inside, outside = split_failure_rate(report, region)
    return {
        "fr": report.get("fr"),
        "region_llr": report.get("region_llr"),
        "morans_i": report.get("morans_i"),
        "fr_in_region": inside,
        "fr_out_region": outside,
        "n_rollouts": report.get("n_rollouts"),
        "scan_p": report.get("scan_p"),
        "regions": [[list(c) for c in r["cells"]] for r in report.get("regions", [])],
    }


def _change(before: float | None, after: float | None) -> float | None:
    if before is None or after is None or before == 0:
        return None
    return (after - before) / before


def mitigation_summary(
    before: ReportJson,
    after: ReportJson,
    *,
    n_demos: int,
    adapter: str,
    extra: Mapping[str, object] | None = None,
) -> dict[str, object]:
    """The ``mitigation.json`` of one round: before, after, region, n_demos, adapter, changes.

    The region is the union of the *before* run's regions (the cells the demonstrations were
    collected in); both runs are split over those same cells.
    """
    region = sorted(
        {(int(r), int(c)) for reg in before.get("regions", []) for r, c in reg["cells"]}
    )
    b = round_numbers(before, region)
    a = round_numbers(after, region)
    summary: dict[str, object] = {
        "before": b,
        "after": a,
        "region": [list(c) for c in region],
        "n_demos": int(n_demos),
        "adapter": adapter,
        "change": {
            "fr": _change(b["fr"], a["fr"]),
            "fr_in_region": _change(b["fr_in_region"], a["fr_in_region"]),
            "region_llr": _change(b["region_llr"], a["region_llr"]),
            "fr_out_region_abs": None
            if b["fr_out_region"] is None or a["fr_out_region"] is None
            else a["fr_out_region"] - b["fr_out_region"],
        },
    }
    if extra:
        summary.update(extra)
    return summary
