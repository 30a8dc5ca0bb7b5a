"""The ``--pbs-compare-fail`` / ``pytest-pbs compare --fail`` grammar: ``FIELD:+AMOUNT[%]``."""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from pytest_pbs.errors import PbsInputError


@dataclass(frozen=True)
class FailExpression:
    """A ``--pbs-compare-fail`` threshold such as ``fr:+0.05`` or ``region_llr:+20%``.

    Attributes
    ----------
    field : str
        ``fr``, ``region_llr`` or ``scan_p``... any numeric top-level report field.
    amount : float
        Allowed increase (absolute, or a fraction when ``relative``).
    relative : bool
        Whether ``amount`` is a fraction of the stored value.
    text : str
        The expression as given.
    """

    field: str
    amount: float
    relative: bool
    text: str

    @classmethod
    def parse(cls, text: str, where: str = "--pbs-compare-fail") -> FailExpression:
        """Parse ``FIELD:+AMOUNT`` or ``FIELD:+PERCENT%``."""
        match = re.fullmatch(r"\s*([a-z_]+)\s*:\s*\+?([0-9]*\.?[0-9]+)\s*(%?)\s*", text)
        if not match:
            raise PbsInputError(
                f"invalid expression {text!r} from {where}: expected FIELD:+AMOUNT or "
                "FIELD:+PERCENT% (e.g. fr:+0.05, region_llr:+20%)"
            )
        field, amount, percent = match.groups()
        if field not in ("fr", "region_llr", "morans_i"):
            raise PbsInputError(
                f"invalid field {field!r} in {text!r} from {where}: use fr, region_llr or morans_i"
            )
        value = float(amount) / 100 if percent else float(amount)
        return cls(field, value, bool(percent), text)

    def fails(self, before: Mapping[str, Any], after: Mapping[str, Any]) -> str | None:
        """A message when ``after[field]`` rose above the allowance over ``before``."""
        old, new = before.get(self.field), after.get(self.field)
        if old is None or new is None or not (math.isfinite(old) and math.isfinite(new)):
            return None
        allowed = old + (abs(old) * self.amount if self.relative else self.amount)
        if new > allowed:
            return (
                f"{self.field} rose from {old:.4g} to {new:.4g} (allowed up to {allowed:.4g} by "
                f"{self.text})"
            )
        return None
