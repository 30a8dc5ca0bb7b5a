"""The closed mitigation loop: uncover -> manifest -> collect -> LoRA fine-tune -> re-evaluate.

:func:`run_loop` is what ``pytest-pbs mitigate`` runs. Every stage is real: the PBS runs are
the user's own pbs test under pytest (a subprocess, ``-n`` workers), the demonstrations come
from the scene's scripted expert at the manifest's positions, the fine-tune is LoRA through
peft on the policy's own loss (mixed with replayed original demonstrations when given), and
the re-evaluation uses fresh seeds. Rounds after the first put their LoRA on the previous
round's merged weights.

The test names its policy through a command-line option (``--pbs-policy`` by default, as the
bundled example's ``conftest.py`` defines it): the loop passes the checkpoint under test,
then each round's adapter, through that option.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ParamSpec, TypeVar

from pytest_pbs.core.documents import ReportJson
from pytest_pbs.core.files import atomic_write_text
from pytest_pbs.errors import PbsInputError

if TYPE_CHECKING:
    from pytest_pbs.mitigation.collect import CollectSummary
    from pytest_pbs.mitigation.finetune import FinetuneSummary

_P = ParamSpec("_P")
_T = TypeVar("_T")

__all__ = ["LOOP_TARGET_MODULES", "LoopSettings", "run_loop"]

#: LoRA targets of the loop: a transformer policy's feed-forward and attention outputs and, for
#: ACT, its ResNet's convolutions and image projection. A blind spot is usually visual (the
#: distractor taken for the target), and adapters on the transformer alone cut the bundled
#: policy's in-region failure rate by only a quarter (docs/mitigation.md).
LOOP_TARGET_MODULES = (
    "linear1",
    "linear2",
    "out_proj",
    "encoder_img_feat_input_proj",
    "conv1",
    "conv2",
)


@dataclass(frozen=True)
class LoopSettings:
    """What :func:`run_loop` runs.

    Attributes
    ----------
    test : str
        The pbs test (a path or node id pytest accepts).
    policy : Path
        The checkpoint under test.
    out : Path
        Output folder: ``mitigation.json``, ``mitigation.html`` and ``mitigation/`` (each
        round's runs, demonstrations, adapter).
    grid, k, seed, workers, demos : int
        The PBS runs' ``--pbs-grid``, ``--pbs-k``, first ``--pbs-seed``, ``-n`` workers and
        ``--pbs-demos`` (positions in the manifest).
    scene : str or None
        The scene that collects the demonstrations (a name or ``module:Class``); default the
        manifest's.
    scene_kwargs : dict
        Its constructor's arguments (use the policy's camera settings, e.g. ``image_size``).
    original : tuple of Path
        Datasets of the policy's original demonstrations, replayed in the fine-tune (``mix``).
    policy_option : str
        The test's command-line option that names the policy.
    pytest_args : tuple of str
        More arguments for every PBS run.
    rounds : int
        Mitigation rounds.
    later_rounds_select : str or None
        The cell selection that picks the target of rounds 2, 3, ... from the previous round's
        re-evaluation (``--pbs-select`` rules; ``"kneedle"`` is the paper's rounds protocol: the
        cells of highest LLR, even when the scan finds nothing significant there, as after a
        successful round it usually does). ``None``: that run's own regions, so the loop stops
        as soon as no significant blind spot is left.
    reuse : bool
        Keep the finished stages of an earlier run into ``out`` and run only the rest (a PBS
        run interrupted before its report is finished with ``--pbs-resume``).
    finetune : dict
        :class:`~pytest_pbs.mitigation.finetune.FinetuneSettings` fields (rank, steps, lr...).
    """

    test: str
    policy: Path
    out: Path
    grid: int = 7
    k: int = 20
    seed: int = 0
    workers: int = 2
    demos: int = 240
    scene: str | None = None
    scene_kwargs: Mapping[str, object] = field(default_factory=dict)
    original: tuple[Path, ...] = ()
    policy_option: str = "--pbs-policy"
    pytest_args: tuple[str, ...] = ()
    rounds: int = 1
    later_rounds_select: str | None = None
    reuse: bool = False
    finetune: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.later_rounds_select is not None:  # a typo is refused now, not after round 1
            from pytest_pbs.core.stats.selection import SelectionRule

            SelectionRule.parse(self.later_rounds_select, "--later-rounds-select")


Log = Callable[[str], None]


def _report_in(folder: Path) -> ReportJson | None:
    from pytest_pbs.report.json_report import read_report

    found = sorted(folder.glob("*.report.json"))
    return read_report(found[0]) if found else None


def _stem_in(folder: Path) -> str:
    """The stem of the report :func:`_report_in` read from ``folder``."""
    return sorted(folder.glob("*.report.json"))[0].name[: -len(".report.json")]


def pbs_run(settings: LoopSettings, out: Path, policy: Path, seed: int, log: Log) -> ReportJson:
    """One PBS run of the test into ``out`` (exit 0 or 1 both fine); its report."""
    if settings.reuse and (done := _report_in(out)) is not None:
        log(f"mitigate: reusing {out}")
        return done
    command = [
        sys.executable,
        "-m",
        "pytest",
        settings.test,
        f"--pbs-grid={settings.grid}",
        f"--pbs-k={settings.k}",
        f"--pbs-seed={seed}",
        f"--pbs-report={out}",
        f"--pbs-demos={settings.demos}",
        f"{settings.policy_option}={policy}",
        *(["--pbs-resume"] if settings.reuse and out.is_dir() else []),
        "-n",
        str(settings.workers),
        "-q",
        "-p",
        "no:cacheprovider",
        *settings.pytest_args,
    ]
    log("mitigate: $ " + " ".join(command))
    code = subprocess.call(command)
    report = _report_in(out)
    if code not in (0, 1) or report is None:
        raise PbsInputError(
            f"mitigate: the PBS run of {settings.test} failed (pytest exit code {code}, "
            f"{'a' if report else 'no'} report in {out}); run the command above to see why"
        )
    return report


def _collect(settings: LoopSettings, manifest: Path, out: Path) -> CollectSummary:
    from pytest_pbs.mitigation.collect import collect_from_manifest
    from pytest_pbs.report.manifest import read_manifest

    name = settings.scene or read_manifest(manifest).get("scene")
    if not name:
        raise PbsInputError(f"{manifest} names no scene: give --scene NAME|module:Class")
    from pytest_pbs.sim import load_scene

    scene = load_scene(str(name), **dict(settings.scene_kwargs))
    try:
        return collect_from_manifest(manifest, out, scene=scene)
    finally:
        scene.close()


def _finetune(
    settings: LoopSettings, policy: Path, demos: Path, adapter: Path, number: int
) -> FinetuneSummary:
    from pytest_pbs.mitigation.finetune import FinetuneSettings, FinetuneSummary, finetune

    if settings.reuse and (adapter / "finetune_summary.json").is_file():
        return FinetuneSummary(**json.loads((adapter / "finetune_summary.json").read_text()))
    options = {"target_modules": LOOP_TARGET_MODULES, **dict(settings.finetune)}
    options.setdefault("alpha", 2 * int(options.get("rank", 16)))
    tuned = FinetuneSettings(**{"rank": 16, **options, "seed": number})
    return finetune(policy, [demos], adapter, tuned, original=list(settings.original))


class _Timer:
    def __init__(self, log: Log) -> None:
        self.log = log
        self.seconds: dict[str, float] = {}

    def __call__(
        self, name: str, func: Callable[_P, _T], *args: _P.args, **kwargs: _P.kwargs
    ) -> _T:
        start = time.perf_counter()
        value = func(*args, **kwargs)
        self.seconds[name] = round(time.perf_counter() - start, 1)
        self.log(f"mitigate: {name} took {self.seconds[name]:.1f} s")
        return value


def _target(
    settings: LoopSettings, number: int, before: ReportJson, before_dir: Path
) -> tuple[ReportJson, Path]:
    """Round ``number``'s target: the report whose regions it mitigates, and their manifest.

    Round 1, or any round without ``later_rounds_select``, mitigates the regions of the PBS
    run before it. A later round with a rule re-analyses that run's rollout log under the rule
    (``pytest-pbs analyze``: same seed, same permutations) into ``target/``, and builds the
    manifest from that report (``pytest-pbs report``, positions checked in the scene).
    """
    stem = _stem_in(before_dir)
    rule = settings.later_rounds_select
    if number == 1 or rule is None:
        return before, before_dir / f"{stem}.manifest.json"
    target = settings.out / "mitigation" / f"round{number}" / "target"
    report_path = target / f"{stem}.report.json"
    manifest = target / f"{stem}.manifest.json"
    if not (settings.reuse and report_path.is_file() and manifest.is_file()):
        target.mkdir(parents=True, exist_ok=True)
        log = str(before_dir / f"{stem}.rollouts.jsonl")
        scene = settings.scene or str(before.get("scene") or "none")
        for command in (
            ["analyze", log, "--select", rule, "--quiet", "--json", str(report_path)],
            [
                "report",
                str(report_path),
                "--scene",
                scene,
                "--demos",
                str(settings.demos),
                "--manifest",
                str(manifest),
            ],
        ):
            if (code := subprocess.call([sys.executable, "-m", "pytest_pbs.cli", *command])) != 0:
                raise PbsInputError(
                    f"mitigate: round {number}'s target under --later-rounds-select {rule!r} "
                    f"failed (pytest-pbs {' '.join(command)} exited {code})"
                )
    report = _report_in(target)
    assert report is not None  # written just above
    return report, manifest


def _round(
    settings: LoopSettings,
    number: int,
    policy: Path,
    before: ReportJson,
    manifest: Path,
    timer: _Timer,
) -> tuple[dict[str, object], ReportJson, Path]:
    """One round on its target (``before``'s regions, their ``manifest``): its summary, the
    after run's report and folder."""
    from pytest_pbs.mitigation.summary import mitigation_summary
    from pytest_pbs.report.mitigation_html import write_mitigation_html

    directory = settings.out / "mitigation" / f"round{number}"
    collected = timer(
        f"collect demos round {number}", _collect, settings, manifest, directory / "demos"
    )
    adapter = directory / "adapter"
    tuned = timer(
        f"finetune round {number}",
        _finetune,
        settings,
        policy,
        directory / "demos",
        adapter,
        number,
    )
    seeds = {"before": settings.seed + 1000 * (number - 1), "after": settings.seed + 1000 * number}
    after = timer(
        f"re-evaluate round {number}",
        pbs_run,
        settings,
        directory / "after",
        adapter,
        seeds["after"],
        timer.log,
    )
    summary = mitigation_summary(
        before,
        after,
        n_demos=collected.collected + collected.already,
        adapter=str(adapter),
        extra={
            "round": number,
            "seeds": seeds,
            "unsuccessful_positions": collected.unsuccessful,
            "finetune": {
                "steps": tuned.settings["steps"],
                "final_loss": tuned.final_loss,
                "trainable_parameters": tuned.trainable_parameters,
            },
        },
    )
    write_mitigation_html(summary, before, after, directory / "mitigation.html")
    return summary, after, directory / "after"


def _next_base(settings: LoopSettings, number: int) -> Path:
    """Round ``number``'s base + adapter merged: the next round's policy."""
    from pytest_pbs.mitigation.finetune import save_merged

    directory = settings.out / "mitigation" / f"round{number}"
    merged = directory / "merged"
    if settings.reuse and (merged / "config.json").is_file():
        return merged
    return save_merged(directory / "adapter", merged)


def run_loop(settings: LoopSettings, log: Log = print) -> dict[str, object]:
    """Run the loop; the ``mitigation.json`` document it wrote (``out/mitigation.json``)."""
    if settings.rounds < 1:
        raise PbsInputError(f"invalid rounds {settings.rounds}: must be >= 1")
    timer = _Timer(log)
    policy = settings.policy
    before_dir = settings.out / "mitigation" / "round1" / "before"
    before = timer("uncover round 1", pbs_run, settings, before_dir, policy, settings.seed, log)
    rounds: list[dict[str, object]] = []
    for number in range(1, settings.rounds + 1):
        before, manifest = _target(settings, number, before, before_dir)
        if not before.get("regions"):
            log("mitigate: no blind spot found: nothing to mitigate")
            rounds.append({"round": number, "note": "no blind spot found", "before": before})
            break
        summary, before, before_dir = _round(settings, number, policy, before, manifest, timer)
        rounds.append(summary)
        if number < settings.rounds:
            policy = _next_base(settings, number)
    return _write_result(settings, rounds, timer.seconds, log)


def _write_result(
    settings: LoopSettings, rounds: Sequence[dict[str, object]], seconds: dict[str, float], log: Log
) -> dict[str, object]:
    result = dict(rounds[0])
    result["rounds"] = list(rounds) if len(rounds) > 1 else None
    result["stage_seconds"] = seconds
    out = settings.out
    atomic_write_text(out / "mitigation.json", json.dumps(result, indent=1, default=str) + "\n")
    page = out / "mitigation" / "round1" / "mitigation.html"
    if page.is_file():
        atomic_write_text(out / "mitigation.html", page.read_text())
    log(
        json.dumps({k: result.get(k) for k in ("before", "after", "change")}, indent=1, default=str)
    )
    log(f"mitigate: wrote {out / 'mitigation.json'} and {out / 'mitigation.html'}")
    return result
