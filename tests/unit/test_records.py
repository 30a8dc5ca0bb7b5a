"""Rollout records and the JSON Lines log: round trip, header, every bad-input path."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pytest_pbs.core.records import LogHeader, RolloutRecord, read_rollout_log, write_rollout_log
from pytest_pbs.core.workspace import Workspace
from pytest_pbs.errors import PbsInputError


def test_round_trip_with_header_and_extras(tmp_path: Path, assert_schema_valid) -> None:
    records = [
        RolloutRecord(x=-0.1, y=0.05, failed=True, seed=4, cell=(3, 2), k=0, steps=120),
        RolloutRecord(x=0.2, y=-0.15, failed=False, error="policy raised RuntimeError"),
        RolloutRecord(x=0.0, y=0.0, failed=False, extra={"reward": 0.5, "tag": "a"}),
    ]
    header = LogHeader(
        Workspace(-0.3, 0.3, -0.2, 0.2), grid=7, seed=11, meta={"test": "t::x", "select": "top:7"}
    )
    path = tmp_path / "sub" / "log.jsonl"
    write_rollout_log(path, records, header)
    read_header, read_records = read_rollout_log(path)
    assert read_header == header
    assert read_records == records
    assert read_records[1].is_error and not read_records[0].is_error
    first_line = json.loads(path.read_text().splitlines()[0])
    assert first_line == {
        "header": {
            "test": "t::x",
            "select": "top:7",
            "workspace": [-0.3, 0.3, -0.2, 0.2],
            "grid": 7,
            "seed": 11,
        }
    }
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["log.jsonl"]  # no temporary left
    assert_schema_valid(path)


def test_minimal_log_without_header(tmp_path: Path) -> None:
    path = tmp_path / "log.jsonl"
    path.write_text('{"x": 1, "y": 2, "failed": 1}\n\n{"x": 0.5, "y": 2.5, "failed": false}\n')
    header, records = read_rollout_log(path)
    assert header is None
    assert records == [RolloutRecord(1.0, 2.0, True), RolloutRecord(0.5, 2.5, False)]
    assert isinstance(records[0].x, float)


def test_non_string_error_is_kept_as_text(tmp_path: Path) -> None:
    path = tmp_path / "log.jsonl"
    path.write_text('{"x": 0, "y": 0, "failed": false, "error": 42}\n')
    assert read_rollout_log(path)[1][0].error == "42"


BAD_LINES = [
    ("{not json", "malformed JSON"),
    ('{"x": NaN, "y": 0, "failed": true}', "NaN"),
    ('{"x": 0, "y": Infinity, "failed": true}', "Infinity"),
    ('{"x": 0, "y": -Infinity, "failed": true}', "Infinity"),
    ('{"x": 1e400, "y": 0, "failed": true}', "finite"),
    ('{"x": 1' + "0" * 400 + ', "y": 0, "failed": true}', "finite"),
    ('{"y": 0, "failed": true}', "missing field 'x'"),
    ('{"x": 0, "failed": true}', "missing field 'y'"),
    ('{"x": 0, "y": 0}', "missing field 'failed'"),
    ('{"x": "0.1", "y": 0, "failed": true}', "'x' must be a number"),
    ('{"x": true, "y": 0, "failed": true}', "'x' must be a number"),
    ('{"x": 0, "y": null, "failed": true}', "'y' must be a number"),
    ('{"x": 0, "y": 0, "failed": "yes"}', "'failed' must be true or false"),
    ('{"x": 0, "y": 0, "failed": 2}', "'failed' must be true or false"),
    ('{"x": 0, "y": 0, "failed": true, "cell": [1]}', "'cell' must be [row, col]"),
    ('{"x": 0, "y": 0, "failed": true, "cell": [1.5, 2]}', "'cell' must be [row, col]"),
    ('{"x": 0, "y": 0, "failed": true, "seed": 1.5}', "'seed' must be an integer"),
    ('{"x": 0, "y": 0, "failed": true, "k": "3"}', "'k' must be an integer"),
    ('{"x": 0, "y": 0, "failed": true, "steps": true}', "'steps' must be an integer"),
    ("[0, 0, true]", "expected a JSON object"),
    ('"text"', "expected a JSON object"),
    ('{"header": {"grid": 7}}', "header line may only be the first line"),
    ("\udcff", "malformed JSON"),
]


@pytest.mark.parametrize(("line", "message"), BAD_LINES)
def test_bad_line_names_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "rollouts.jsonl"
    good = '{"x": 0.1, "y": 0.1, "failed": false}'
    # Line 3 is the bad one (a blank line 2 still counts).
    path.write_bytes(f"{good}\n\n{line}\n{good}\n".encode("utf-8", "surrogateescape"))
    with pytest.raises(PbsInputError) as info:
        read_rollout_log(path)
    text = str(info.value)
    assert f"{path}:" in text
    if "udcff" in repr(line):
        assert "cannot read" in text  # not UTF-8: the whole file is unreadable
    else:
        assert text.startswith(f"{path}:3: ")
        assert message in text


BAD_HEADERS = [
    ('{"header": [1, 2]}', "'header' must be a JSON object"),
    ('{"header": {"grid": 0}}', "header grid must be an integer >= 1"),
    ('{"header": {"grid": "7"}}', "header grid must be an integer >= 1"),
    ('{"header": {"seed": 1.5}}', "header seed must be an integer"),
    ('{"header": {"workspace": [0.3, -0.3, -0.2, 0.2]}}', "inverted"),
    ('{"header": {"workspace": [0, 1, 2]}}', "expected 4 numbers"),
]


@pytest.mark.parametrize(("line", "message"), BAD_HEADERS)
def test_bad_header_names_file_and_line(tmp_path: Path, line: str, message: str) -> None:
    path = tmp_path / "rollouts.jsonl"
    path.write_text(f'{line}\n{{"x": 0, "y": 0, "failed": false}}\n')
    with pytest.raises(PbsInputError, match=message) as info:
        read_rollout_log(path)
    assert f"{path}:1" in str(info.value)


@pytest.mark.parametrize("content", ["", "\n\n  \n", '{"header": {"grid": 7}}\n'])
def test_empty_log_is_an_error(tmp_path: Path, content: str) -> None:
    path = tmp_path / "empty.jsonl"
    path.write_text(content)
    with pytest.raises(PbsInputError, match="holds no rollouts") as info:
        read_rollout_log(path)
    assert str(path) in str(info.value)


def test_missing_file_and_directory_are_errors(tmp_path: Path) -> None:
    with pytest.raises(PbsInputError, match="not found") as info:
        read_rollout_log(tmp_path / "nope.jsonl")
    assert "nope.jsonl" in str(info.value)
    with pytest.raises(PbsInputError, match="cannot read"):
        read_rollout_log(tmp_path)


def test_writer_refuses_non_finite_values(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        write_rollout_log(tmp_path / "log.jsonl", [RolloutRecord(float("nan"), 0.0, False)])
