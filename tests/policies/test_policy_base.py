"""The seed through the policy wrappers: passed where a reset takes one, old-style resets kept."""

from __future__ import annotations

from typing import Any

import numpy as np

from pytest_pbs.core.interfaces import accepts_seed
from pytest_pbs.policies.base import PolicyPerSlot, SerialSlots


class synthetic_seeded_policy:
    """Samples its action from a generator seeded at reset."""

    def __init__(self) -> None:
        self.seeds: list[int | None] = []
        self._rng = np.random.default_rng(0)

    def reset(self, seed: int | None = None) -> None:
        self.seeds.append(seed)
        self._rng = np.random.default_rng(seed)

    def select_action(self, observation: dict[str, Any]) -> np.ndarray:
        return self._rng.normal(size=2)


class synthetic_old_style_policy:
    """A policy written before resets took a seed."""

    def __init__(self) -> None:
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def select_action(self, observation: dict[str, Any]) -> np.ndarray:
        return np.zeros(2)


def test_accepts_seed_reads_the_signature() -> None:
    assert accepts_seed(synthetic_seeded_policy().reset)
    assert not accepts_seed(synthetic_old_style_policy().reset)
    assert accepts_seed(lambda **kwargs: None)


def test_wrappers_pass_the_seed_where_the_policy_takes_it() -> None:
    serial = SerialSlots(synthetic_seeded_policy())
    serial.reset_slot(0, seed=5)
    first = serial.select_actions({0: {}})[0]
    serial.reset_slot(0, seed=5)
    assert np.array_equal(serial.select_actions({0: {}})[0], first)
    per_slot = PolicyPerSlot(synthetic_seeded_policy)
    per_slot.reset_slot(0, seed=5)
    per_slot.reset_slot(1, seed=6)
    actions = per_slot.select_actions({0: {}, 1: {}})
    assert np.array_equal(actions[0], first) and not np.array_equal(actions[1], first)
    assert [p.seeds for p in per_slot.policies.values()] == [[5], [6]]


def test_old_style_resets_are_called_without_the_seed() -> None:
    old = synthetic_old_style_policy()
    SerialSlots(old).reset_slot(0, seed=3)
    per_slot = PolicyPerSlot(synthetic_old_style_policy)
    per_slot.reset_slot(0, seed=4)
    per_slot.reset_slot(0)
    assert old.resets == 1
    assert per_slot.policies[0].resets == 2  # type: ignore[attr-defined]
