"""Subcommands of ``pytest-pbs``: one module each (``HELP``, ``add_arguments``, ``run``).

Helpers shared by the commands live here; :mod:`pytest_pbs.cli` lists only the submodules.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from pytest_pbs.errors import PbsInputError


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and a.samefile(b)
    except OSError:
        return False


def refuse_output_onto_input(
    inputs: Iterable[tuple[str, str | Path | None]],
    outputs: Iterable[tuple[str, str | Path | None]],
) -> None:
    """Refuse a command whose output file is one of its inputs, or two outputs that coincide.

    Parameters
    ----------
    inputs
        ``(what, path)`` of every file the command reads, e.g. ``("ROLLOUTS.jsonl", "L.jsonl")``;
        ``None`` paths are ignored.
    outputs
        ``(option, path)`` of every file it writes, e.g. ``("--json", "L.jsonl")``.

    Raises
    ------
    PbsInputError
        Before anything is read or written, naming the option and the input it would
        overwrite (symbolic and hard links to the same file count as the same file).
    """
    given_inputs = [(what, Path(path)) for what, path in inputs if path is not None]
    given_outputs = [(option, Path(path)) for option, path in outputs if path is not None]
    for option, output in given_outputs:
        for what, source in given_inputs:
            if _same_file(output, source):
                raise PbsInputError(
                    f"{option} {output}: that is the input {what} {source}; writing it would "
                    "overwrite the input. Choose another output file"
                )
    for index, (option, output) in enumerate(given_outputs):
        for other, second in given_outputs[index + 1 :]:
            if _same_file(output, second):
                raise PbsInputError(
                    f"{option} {output} and {other} {second} name the same file; give each "
                    "output its own file"
                )


def scene_kwargs(pairs: Iterable[str], option: str = "--scene-arg") -> dict[str, object]:
    """``KEY=VALUE`` pairs of a scene option as constructor arguments (ints and floats cast)."""
    kwargs: dict[str, object] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key.strip():
            raise PbsInputError(f"invalid {option} {pair!r}: expected KEY=VALUE")
        value: object = raw
        for cast in (int, float):
            try:
                value = cast(raw)
                break
            except ValueError:
                continue
        kwargs[key.strip()] = value
    return kwargs
