"""What ``pytest-pbs serve`` serves: openpi's policy interface (``infer``) over a plain policy
or a LeRobot checkpoint, and the observation conversion between openpi's keys and the scenes'.

Observations in openpi's LIBERO format (``observation/image``, ``observation/wrist_image``,
mirrored, 224 px) reach a policy trained on a scene's own camera keys under those keys
(un-mirrored and resized), or fail with a message naming the keys expected and arrived.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from pytest_pbs.core.lifetime import long_lived_allocations
from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import Observation, Policy
from pytest_pbs.policies.remote.openpi import SEED_KEY
from pytest_pbs.policies.remote.transport import resize_bilinear

if TYPE_CHECKING:  # pragma: no cover
    from pytest_pbs.policies.lerobot.adapter import LeRobotPolicy

__all__ = [
    "InferPolicy",
    "LeRobotChunkInfer",
    "LocalPolicyInfer",
    "fit_observation",
    "from_openpi_observation",
    "load_served_policy",
]

#: openpi's LIBERO image keys, after :func:`from_openpi_observation`, in camera order.
_LIBERO_IMAGES = ("observation.images.image", "observation.images.wrist_image")


@runtime_checkable
class InferPolicy(Protocol):
    """openpi's policy interface: one observation in, a dict with ``"actions"`` out."""

    def infer(self, obs: dict[str, object]) -> dict[str, object]:
        """Answer one observation (server format) with ``{"actions": H x action_dim, ...}``."""
        ...


def from_openpi_observation(obs: Mapping[str, Any]) -> Observation:
    """openpi-style keys -> the scenes' LeRobot-style keys.

    ``observation/state`` -> ``observation.state``; ``observation/<name>`` holding an
    ``H x W x 3`` array -> ``observation.images.<name>``; ``prompt`` -> ``task``; other keys
    are kept as they are.
    """
    out: Observation = {}
    for key, value in obs.items():
        if key == "prompt":
            out["task"] = value
        elif key.startswith("observation/"):
            name = key.split("/", 1)[1]
            if isinstance(value, np.ndarray) and value.ndim == 3 and name != "state":
                out[f"observation.images.{name}"] = value
            else:
                out[f"observation.{name}"] = value
        else:
            out[key] = value
    return out


def _shape_of(value: object) -> tuple[int, ...]:
    return tuple(np.asarray(value).shape)


def fit_observation(obs: Observation, input_shapes: Mapping[str, Sequence[int]]) -> Observation:
    """Give a policy the keys it was trained on (``input_shapes``: images as ``C, H, W``).

    Keys the policy reads that arrived as they are stay as they are. Camera keys it reads that
    did not arrive are filled, in order, from openpi's LIBERO images (``observation/image``,
    then ``observation/wrist_image``), un-mirrored (openpi's LIBERO client sends the upright
    image mirrored) and resized to the policy's ``H x W``.

    Raises
    ------
    PbsInputError
        If a key the policy reads is still missing, or a shape differs; the message lists the
        keys and shapes the policy expects and those that arrived.
    """
    out = dict(obs)
    visual = [k for k, s in input_shapes.items() if len(s) == 3]
    missing_cams = [k for k in visual if k not in out]
    sources = [k for k in _LIBERO_IMAGES if k in out and k not in input_shapes]
    for key, source in zip(missing_cams, sources, strict=False):
        image = np.asarray(out.pop(source))[:, ::-1]
        _, height, width = (int(n) for n in input_shapes[key])
        out[key] = resize_bilinear(np.ascontiguousarray(image), height, width)
    problems = []
    for key, shape in input_shapes.items():
        if key not in out:
            problems.append(f"{key} missing")
            continue
        got = _shape_of(out[key])
        if key in visual and len(got) == 3:
            got = (got[2], got[0], got[1])
        if got != tuple(int(n) for n in shape):
            problems.append(f"{key} is {got}, expected {tuple(shape)}")
    if problems:
        expected = {k: tuple(int(n) for n in s) for k, s in input_shapes.items()}
        arrived = {k: _shape_of(v) for k, v in sorted(obs.items()) if k != "task"}
        raise PbsInputError(
            "the served policy cannot read this observation: "
            + "; ".join(problems)
            + f". It expects {expected} (images as C, H, W); arrived (after openpi -> scene "
            f"key renaming): {arrived} (images as H, W, C)"
        )
    return out


class LocalPolicyInfer:
    """Wrap a plain :class:`Policy` as an openpi-style ``infer``.

    Parameters
    ----------
    policy
        The policy.
    chunk_size
        Actions per answer: ``select_action`` is called this many times on the observation
        (for an ACT-like policy with ``reset_each_request``, that is its own action chunk).
    reset_each_request
        Call ``policy.reset()`` before every answer (stateless serving, as openpi's servers
        are); otherwise only once per connection.
    convert
        Server observation -> what ``policy.select_action`` reads; default
        :func:`from_openpi_observation`, then :func:`fit_observation` when the policy
        declares ``input_shapes``.
    """

    def __init__(
        self,
        policy: Policy,
        chunk_size: int = 1,
        reset_each_request: bool = False,
        convert: Callable[[Mapping[str, object]], Observation] | None = None,
    ) -> None:
        if chunk_size < 1:
            raise PbsInputError(f"chunk_size must be >= 1, got {chunk_size}")
        self.policy = policy
        self.chunk_size = int(chunk_size)
        self.reset_each_request = bool(reset_each_request)
        self.convert = convert or _default_convert(policy)
        own = getattr(policy, "metadata", None)
        self.metadata: dict[str, object] = dict(own) if isinstance(own, Mapping) else {}

    def reset(self) -> None:
        """A new connection (episode stream) starts."""
        self.policy.reset()

    def infer(self, obs: dict[str, object]) -> dict[str, object]:
        """``{"actions": chunk_size x action_dim}`` from the wrapped policy."""
        observation = self.convert(obs)
        if self.reset_each_request:
            self.policy.reset()
        actions = [
            np.asarray(self.policy.select_action(observation), dtype=np.float64).reshape(-1)
            for _ in range(self.chunk_size)
        ]
        return {"actions": np.stack(actions)}


def _default_convert(policy: object) -> Callable[[Mapping[str, object]], Observation]:
    shapes = getattr(policy, "input_shapes", None)
    if not isinstance(shapes, Mapping):
        return from_openpi_observation
    frozen = {str(k): tuple(int(n) for n in v) for k, v in shapes.items()}
    return lambda obs: fit_observation(from_openpi_observation(obs), frozen)


class LeRobotChunkInfer:
    """A LeRobot checkpoint as an openpi-style policy that batches: each answer is the
    policy's own action chunk (``n_action_steps`` actions), stateless, as openpi serves.

    Parameters
    ----------
    policy
        A :class:`~pytest_pbs.policies.lerobot.LeRobotPolicy`.
    chunk_size
        Actions per answer; default the checkpoint's ``n_action_steps``.
    """

    #: Observations may carry ``__pbs_seed__`` (the server advertises ``capabilities.seed``).
    takes_seed = True

    def __init__(self, policy: LeRobotPolicy, chunk_size: int | None = None) -> None:
        self.policy = policy
        config = policy.policy.config
        steps = int(getattr(config, "n_action_steps", 1) or 1)
        self.chunk_size = int(chunk_size or steps)
        self.input_shapes: dict[str, tuple[int, ...]] = dict(policy.input_shapes)
        self._stateless = policy.max_slots is None
        if not self._stateless and self.chunk_size != 1:
            raise PbsInputError(
                f"policy {policy.path!r} keeps its own episode state (temporal ensembling or an "
                "observation history) and answers one action at a time; serve it with "
                "chunk_size=1"
            )
        self.metadata: dict[str, object] = {
            "policy_type": str(getattr(config, "type", "")),
            "action_dim": int(policy.action_dim),
            "action_horizon": self.chunk_size,
        }

    def infer_batch(self, observations: list[dict[str, object]]) -> list[dict[str, object]]:
        """One forward pass for all ``observations`` (server format); an observation's
        ``__pbs_seed__`` (``[seed, chunk index]``) fixes what its chunk samples."""
        streams = [_stream(o) for o in observations]
        converted = [
            fit_observation(from_openpi_observation(o), self.input_shapes) for o in observations
        ]
        if not self._stateless:
            return [self._one_step(o, stream) for o, stream in zip(converted, streams, strict=True)]
        chunks = self.policy.predict_chunks(converted, streams, steps=self.chunk_size)
        return [{"actions": np.asarray(chunk, dtype=np.float32)} for chunk in chunks]

    def _one_step(
        self, observation: Observation, stream: tuple[int, int] | None
    ) -> dict[str, object]:
        self.policy.reset(None if stream is None else stream[0])
        action = np.asarray(self.policy.select_action(observation), dtype=np.float32)
        return {"actions": action[None]}

    def infer(self, obs: dict[str, object]) -> dict[str, object]:
        """One observation (a batch of one)."""
        return self.infer_batch([obs])[0]


def _stream(obs: dict[str, object]) -> tuple[int, int] | None:
    """An observation's ``__pbs_seed__`` (taken out of it), checked.

    Raises
    ------
    PbsInputError
        If it is not two integers.
    """
    value = obs.pop(SEED_KEY, None)
    if value is None:
        return None
    if (
        not isinstance(value, (list, tuple))
        or len(value) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)
    ):
        raise PbsInputError(f"{SEED_KEY} must be [seed, chunk index] (two integers), got {value!r}")
    return int(value[0]), int(value[1])


def load_served_policy(
    spec: str,
    device: str = "cpu",
    chunk_size: int | None = None,
    num_threads: int | None = None,
) -> InferPolicy | Policy:
    """What ``pytest-pbs serve`` serves: a LeRobot checkpoint folder (``PATH``) or the return
    value of ``MODULE:CALLABLE`` (an openpi-style or plain policy).

    Raises
    ------
    PbsInputError
        If ``spec`` is neither an existing folder nor an importable ``MODULE:CALLABLE``.
    """
    if os.path.isdir(spec) or spec.startswith("lerobot:"):
        from pytest_pbs.policies.lerobot import load_policy
        from pytest_pbs.policies.lerobot.adapter import LeRobotPolicy

        with long_lived_allocations():  # kept until the server stops
            loaded = load_policy(spec, device=device, num_threads=num_threads)
        assert isinstance(loaded, LeRobotPolicy)  # what load_policy builds from a checkpoint
        return LeRobotChunkInfer(loaded, chunk_size)
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        hint = " (no such folder)" if not Path(spec).exists() else ""
        raise PbsInputError(
            f"policy {spec!r}{hint}: expected a LeRobot checkpoint folder or MODULE:CALLABLE"
        )
    try:
        factory = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        raise PbsInputError(f"policy {spec!r}: cannot import it ({exc})") from None
    with long_lived_allocations():
        policy = factory()
    if (
        chunk_size is not None
        and isinstance(policy, Policy)
        and not isinstance(policy, InferPolicy)
    ):
        return LocalPolicyInfer(policy, chunk_size=chunk_size)
    return policy
