"""Rollout records and the JSON Lines rollout log (schema: ``schemas/rollout-log.schema.json``).

A log is one JSON object per line, each with at least ``{"x": float, "y": float, "failed":
bool}`` and optionally ``seed``, ``cell`` (``[row, col]``), ``k``, ``error``, ``steps`` and any
other fields. An optional first line ``{"header": {"workspace": [...], "grid": N, "seed": S,
...}}`` records how the log was produced, so ``pytest-pbs analyze`` can reproduce the report.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pytest_pbs.core.files import atomic_writer
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError

_KNOWN = {"x", "y", "failed", "seed", "cell", "k", "error", "steps"}


@dataclass(frozen=True)
class RolloutRecord:
    """Outcome of one rollout.

    Attributes
    ----------
    x, y : float
        World-frame distractor position (metres).
    failed : bool
        Whether the rollout failed. Ignored when ``error`` is set.
    seed : int or None
        The rollout's seed.
    cell : tuple of int or None
        ``(row, col)`` of the cell the position was drawn for.
    k : int or None
        Index of the position within its cell.
    error : str or None
        Message of an error outcome (policy or simulator exception, NaN state). Error outcomes
        are counted apart and excluded from every statistic.
    steps : int or None
        Control steps the rollout ran.
    extra : dict
        Further JSON-serialisable fields (kept in the log as they are).
    """

    x: float
    y: float
    failed: bool
    seed: int | None = None
    cell: tuple[int, int] | None = None
    k: int | None = None
    error: str | None = None
    steps: int | None = None
    extra: Mapping[str, Any] = field(default_factory=dict)

    @property
    def is_error(self) -> bool:
        """Whether this is an error outcome."""
        return self.error is not None

    def to_json(self) -> dict[str, object]:
        """The record as one log object."""
        obj: dict[str, object] = {"x": self.x, "y": self.y, "failed": self.failed}
        if self.seed is not None:
            obj["seed"] = self.seed
        if self.cell is not None:
            obj["cell"] = [self.cell[0], self.cell[1]]
        if self.k is not None:
            obj["k"] = self.k
        if self.error is not None:
            obj["error"] = self.error
        if self.steps is not None:
            obj["steps"] = self.steps
        obj.update(self.extra)
        return obj

    @classmethod
    def from_json(cls, obj: object, where: str) -> RolloutRecord:
        """Validate one log object; ``where`` (e.g. ``"log.jsonl:12"``) prefixes every error."""
        if not isinstance(obj, dict):
            raise PbsInputError(f"{where}: expected a JSON object, got {type(obj).__name__}")
        for key in ("x", "y", "failed"):
            if key not in obj:
                raise PbsInputError(f"{where}: missing field {key!r} (need x, y, failed)")
        coords = []
        for key in ("x", "y"):
            value = obj[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise PbsInputError(f"{where}: field {key!r} must be a number, got {value!r}")
            try:
                number = float(value)
            except OverflowError:  # a JSON integer too large for a float
                number = math.inf
            if not math.isfinite(number):
                raise PbsInputError(f"{where}: field {key!r} is {value!r}, not a finite number")
            coords.append(number)
        failed = obj["failed"]
        if isinstance(failed, int) and not isinstance(failed, bool) and failed in (0, 1):
            failed = bool(failed)
        if not isinstance(failed, bool):
            raise PbsInputError(f"{where}: field 'failed' must be true or false, got {failed!r}")
        error = obj.get("error")
        if error is not None and not isinstance(error, str):
            error = str(error)
        cell = obj.get("cell")
        cell_tuple: tuple[int, int] | None = None
        if cell is not None:
            if not (
                isinstance(cell, list) and len(cell) == 2 and all(isinstance(v, int) for v in cell)
            ):
                raise PbsInputError(f"{where}: field 'cell' must be [row, col], got {cell!r}")
            cell_tuple = (int(cell[0]), int(cell[1]))
        extra = {key: value for key, value in obj.items() if key not in _KNOWN}
        return cls(
            x=coords[0],
            y=coords[1],
            failed=failed,
            seed=_optional_int(obj, "seed", where),
            cell=cell_tuple,
            k=_optional_int(obj, "k", where),
            error=error,
            steps=_optional_int(obj, "steps", where),
            extra=extra,
        )


def _optional_int(obj: Mapping[str, object], key: str, where: str) -> int | None:
    value = obj.get(key)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int):
        raise PbsInputError(f"{where}: field {key!r} must be an integer, got {value!r}")
    return value


@dataclass(frozen=True)
class LogHeader:
    """The optional first line of a rollout log.

    Attributes
    ----------
    workspace : Workspace or None
        The workspace the rollouts were drawn from.
    grid : int or None
        The search grid size.
    seed : int or None
        The run seed (also seeds the permutations, so ``analyze`` reproduces the report).
    meta : dict
        Everything else in the header (test id, scene, policy, settings).
    """

    workspace: Workspace | None = None
    grid: int | None = None
    seed: int | None = None
    meta: Mapping[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, object]:
        """The header as the log's first line object."""
        body: dict[str, object] = dict(self.meta)
        if self.workspace is not None:
            body["workspace"] = list(self.workspace.as_tuple())
        if self.grid is not None:
            body["grid"] = self.grid
        if self.seed is not None:
            body["seed"] = self.seed
        return {"header": body}


def _reject_constant(token: str) -> float:
    raise ValueError(f"{token} is not a finite number")


def read_rollout_log(path: str | Path) -> tuple[LogHeader | None, list[RolloutRecord]]:
    """Read a JSON Lines rollout log.

    Raises
    ------
    PbsInputError
        For a missing or unreadable file, a malformed line, a non-finite number or an empty
        log; the message names the file and line.
    """
    file = Path(path)
    try:
        text = file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PbsInputError(f"{file}: rollout log not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PbsInputError(f"{file}: cannot read rollout log ({exc})") from None
    header: LogHeader | None = None
    records: list[RolloutRecord] = []
    decoder = json.JSONDecoder(parse_constant=_reject_constant)  # one decoder for all lines
    name = str(file)
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{name}:{number}"
        try:
            obj = decoder.decode(line)
        except ValueError as exc:
            raise PbsInputError(f"{where}: malformed JSON ({exc})") from None
        if isinstance(obj, dict) and "header" in obj and "x" not in obj:
            if records or header is not None:
                raise PbsInputError(f"{where}: a header line may only be the first line")
            header = _parse_header(obj["header"], where)
            continue
        records.append(RolloutRecord.from_json(obj, where))
    if not records:
        raise PbsInputError(f"{file}: the rollout log holds no rollouts")
    return header, records


def _parse_header(body: object, where: str) -> LogHeader:
    if not isinstance(body, dict):
        raise PbsInputError(f"{where}: 'header' must be a JSON object")
    workspace = None
    if body.get("workspace") is not None:
        workspace = Workspace.from_sequence(body["workspace"], where=f"{where} header")
    grid = body.get("grid")
    if grid is not None and (isinstance(grid, bool) or not isinstance(grid, int) or grid < 1):
        raise PbsInputError(f"{where}: header grid must be an integer >= 1, got {grid!r}")
    seed = body.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise PbsInputError(f"{where}: header seed must be an integer, got {seed!r}")
    meta = {k: v for k, v in body.items() if k not in ("workspace", "grid", "seed")}
    return LogHeader(workspace=workspace, grid=grid, seed=seed, meta=meta)


def deduplicated(records: Sequence[RolloutRecord], source: str) -> tuple[list[RolloutRecord], int]:
    """``records`` with every repeat of one rollout dropped, and how many were dropped.

    Two records are the same rollout when their arm (``extra["arm"]``), stage, cell, ``k``
    and seed are all equal (records without a cell, ``k`` or seed are never merged). A log
    concatenated twice, or the same rollout pasted in again, would otherwise count as new
    rollouts and inflate every statistic.

    Raises
    ------
    PbsInputError
        When two records of one rollout disagree (position, outcome or error): the log mixes
        runs and cannot be analysed as one; the message names both.
    """
    seen: dict[tuple[object, ...], tuple[int, RolloutRecord]] = {}
    kept: list[RolloutRecord] = []
    for number, record in enumerate(records, start=1):
        if record.cell is None or record.k is None or record.seed is None:
            kept.append(record)
            continue
        key = (
            record.extra.get("arm"),
            record.extra.get("stage"),
            record.cell,
            record.k,
            record.seed,
        )
        if key not in seen:
            seen[key] = (number, record)
            kept.append(record)
            continue
        first, earlier = seen[key]
        outcome = (earlier.x, earlier.y, earlier.failed, earlier.error)
        if outcome != (record.x, record.y, record.failed, record.error):
            raise PbsInputError(
                f"{source}: rollouts {first} and {number} are the same rollout (cell "
                f"r{record.cell[0]}c{record.cell[1]}, k {record.k}, seed {record.seed}) with "
                "different outcomes or positions: the log mixes runs; analyse each run's log "
                "on its own"
            )
    return kept, len(records) - len(kept)


def write_rollout_log(
    path: str | Path, records: Iterable[RolloutRecord], header: LogHeader | None = None
) -> None:
    """Write records (and an optional header line) as JSON Lines, atomically.

    Raises
    ------
    ValueError
        If a record holds a NaN or infinite number (nothing is written then).
    OSError
        If the file cannot be written (no temporary file is left behind).
    """
    with atomic_writer(path, "w") as stream:
        if header is not None:
            stream.write(json.dumps(header.to_json(), allow_nan=False) + "\n")
        for record in records:
            stream.write(json.dumps(record.to_json(), allow_nan=False) + "\n")
