"""Adapter: any LeRobot ``PreTrainedPolicy`` behind the runner's policy interfaces.

Observations come from a scene as numpy arrays with LeRobot keys (``observation.state``,
``observation.images.<camera>`` as ``H x W x 3`` ``uint8``, ``task``); the adapter turns them
into the batch the policy's pre-processor expects (images as ``float32`` ``C x H x W`` in
``[0, 1]``) and returns the post-processed action as ``float64``.

:class:`LeRobotPolicy` is a :class:`~pytest_pbs.policies.base.BatchedPolicy` (and, through
the same code, a plain policy): each slot keeps its own action queue, observation history and
seed; ``select_actions`` stacks the observations of every slot whose queue ran dry into one
batch, runs one forward pass and the pre/post-processors once per chunk, and keeps each slot's
chunk in that slot's queue. What a forward pass samples comes from per-slot generators seeded
by the rollout's seed (:mod:`.sampling`), so a slot's actions depend on its own seed and
observations only: batched or not, whatever its batch mates. Policies that keep their own
episode state inside lerobot (temporal ensembling, another type's observation history) run
through lerobot's ``select_action``, one episode at a time (``max_slots`` 1), with torch's
global generator seeded per episode.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import Observation, SlotErrors
from pytest_pbs.policies.lerobot.sampling import Frame, SeededPerSlot, chunk_generator, sampler_for

if TYPE_CHECKING:
    import torch

    from pytest_pbs.core.interfaces import Scene

__all__ = ["LeRobotPolicy"]


class LeRobotPolicy:
    """A LeRobot policy with its processors, as a :class:`~pytest_pbs.policies.Policy`.

    Parameters
    ----------
    policy
        A ``lerobot.policies.pretrained.PreTrainedPolicy`` (in eval mode).
    preprocessor, postprocessor
        The policy's processor pipelines (``make_pre_post_processors``).
    path
        Where the checkpoint came from (for messages).
    device
        Torch device the policy runs on.

    Attributes
    ----------
    input_shapes : dict of str to tuple of int
        Observation keys the policy reads and their shapes (images ``(C, H, W)``).
    action_dim : int
        Length of the action vector.
    inference_calls : int
        How many times the network ran (forward passes, single or batched), since
        construction.
    max_slots : int or None
        ``None`` when episodes can share a batched forward pass, 1 otherwise.
    sync_period : int
        The chunk length ``n_action_steps``: the runner starts episodes on ticks that are
        multiples of it, so that the slots' queues run dry on the same ticks.
    exact_batches : bool
        ``False`` (default): the slots that need a chunk share one forward pass, whose
        results differ from single passes in the last bits (the CPU kernels split a batch
        differently from one observation). ``True``: each slot's observation is preprocessed
        and its chunk predicted in a pass of its own inside :meth:`select_actions`, so a
        slot's actions are bit-identical to an unbatched run's, whichever slots share the
        call. Contact-rich simulators (LIBERO) turn a last-bit difference into a different
        rollout; set this where runs must reproduce exactly.
    """

    def __init__(
        self,
        policy: Any,
        preprocessor: Any,
        postprocessor: Any,
        path: str | os.PathLike[str] = "<policy>",
        device: str = "cpu",
    ) -> None:
        import torch

        self._torch = torch
        self.policy = policy
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        self.path = str(path)
        self.device = device
        config = policy.config
        self.input_shapes: dict[str, tuple[int, ...]] = {
            key: tuple(int(s) for s in feature.shape)
            for key, feature in config.input_features.items()
        }
        self._visual = {
            key for key, feature in config.input_features.items() if _is_visual(feature)
        }
        action = config.output_features.get("action")
        self.action_dim = int(action.shape[0]) if action is not None else -1
        self._sampler = sampler_for(policy, device)
        steps = getattr(config, "n_action_steps", 1)
        chunked = isinstance(steps, int) and steps > 1 and self._sampler is not None
        self._n_action_steps = int(steps) if chunked else 1
        self.inference_calls = 0
        self.max_slots: int | None = None if self._sampler is not None else 1
        # Slots started on the same tick run out of actions together and share a forward pass.
        self.sync_period = self._n_action_steps
        self._slots: dict[int, _SlotState] = {}
        self.exact_batches = False

    def __repr__(self) -> str:
        kind = getattr(self.policy.config, "type", type(self.policy).__name__)
        return f"LeRobotPolicy({kind!r} from {self.path!r} on {self.device})"

    # ------------------------------------------------------------------ checks
    def check_observation(self, observation: Observation, where: str = "the scene") -> None:
        """Raise :class:`PbsInputError` unless ``observation`` has every key and shape needed.

        Parameters
        ----------
        observation
            One observation (numpy arrays; images ``H x W x 3``).
        where
            Name of the observation's source, used in the message.
        """
        problems: list[str] = []
        for key, shape in self.input_shapes.items():
            if key not in observation:
                problems.append(f"{key} {shape}: missing")
                continue
            got = tuple(np.asarray(observation[key]).shape)
            if key in self._visual:
                got = (got[2], got[0], got[1]) if len(got) == 3 else got
            if got != shape:
                problems.append(f"{key}: policy expects {shape}, {where} gives {got}")
        if problems:
            provided = {
                k: tuple(np.asarray(v).shape) for k, v in sorted(observation.items()) if k != "task"
            }
            raise PbsInputError(
                f"policy {self.path!r} does not fit {where}: "
                + "; ".join(problems)
                + f". The policy reads {self.input_shapes} (images as C, H, W); "
                + f"{where} provides {provided} (images as H, W, C)"
            )

    def check_scene(self, scene: Scene, seed: int = 0) -> None:
        """Check the policy against one observation of ``scene`` (distractor removed).

        Also checks the action length against ``scene.action_dim``.

        Raises
        ------
        PbsInputError
            Naming the policy's and the scene's keys and shapes when they differ.
        """
        name = f"scene {getattr(scene, 'name', type(scene).__name__)!r}"
        observation = scene.reset(None, seed)
        self.check_observation(observation, where=name)
        scene_dim = getattr(scene, "action_dim", None)
        if scene_dim is not None and self.action_dim not in (-1, int(scene_dim)):
            raise PbsInputError(
                f"policy {self.path!r} outputs {self.action_dim}-d actions, {name} expects "
                f"{int(scene_dim)}-d actions"
            )

    # ------------------------------------------------------------------ policy interface
    def reset(self, seed: int | None = None) -> None:
        """Start an episode: clear the action queue (and the wrapped policy's state).

        Parameters
        ----------
        seed
            The rollout's seed: what the policy samples in this episode follows from it alone
            (:mod:`.sampling`); a policy run unbatched through lerobot's own ``select_action``
            (temporal ensembling, another type's observation history) has torch's global
            generator seeded with it. ``None``: drawn from torch's global generator.
        """
        self.reset_slot(_PLAIN, seed)

    def _batch(self, observation: Observation) -> dict[str, Any]:
        torch = self._torch
        batch: dict[str, Any] = {}
        for key in self.input_shapes:
            if key not in observation:
                self.check_observation(observation)
            value = np.asarray(observation[key])
            if key in self._visual:
                tensor = torch.from_numpy(np.ascontiguousarray(value))
                if value.ndim == 3 and value.shape[-1] in (1, 3, 4):
                    tensor = tensor.permute(2, 0, 1)
                tensor = tensor.to(torch.float32)
                if value.dtype == np.uint8:
                    tensor = tensor / 255.0
                batch[key] = tensor
            else:
                batch[key] = torch.from_numpy(np.asarray(value, dtype=np.float32).copy())
        if "task" in observation:
            batch["task"] = str(observation["task"])
        return batch

    def select_action(self, observation: Observation) -> np.ndarray:
        """The next action for ``observation`` as a 1-D ``float64`` array.

        The same action :meth:`select_actions` gives a slot with the same seed and
        observations (one code path).

        Raises
        ------
        PbsInputError
            If the observation lacks a key the policy reads or a shape differs.
        """
        try:
            return self.select_actions({_PLAIN: observation})[_PLAIN]
        except SlotErrors as exc:
            raise exc.errors[_PLAIN] from None

    # ------------------------------------------------------------------ batched interface
    def reads_next_observation(self, slot: int) -> bool:
        """Whether the next :meth:`select_actions` call reads ``slot``'s observation.

        Only when that slot's action queue is empty (a new chunk is needed), or when the
        policy keeps an observation history (every step's observation is kept); otherwise its
        next action comes from the queue and the observation is not looked at, so the
        rollout runner lets the scene skip rendering it.
        """
        state = self._slots.get(slot)
        history = 1 if self._sampler is None else self._sampler.history
        return state is None or not state.queue or history > 1

    def reset_slot(self, slot: int, seed: int | None = None) -> None:
        """Start a new episode in ``slot``, seeded ``seed`` (see :meth:`reset`)."""
        torch = self._torch
        if seed is None:
            seed = int(torch.randint(0, 2**62, (1,)))
        if self._sampler is None:
            self.policy.reset()
            torch.manual_seed(int(seed))
        self._slots[slot] = _SlotState(seed=int(seed))

    def select_actions(self, observations: Mapping[int, Observation]) -> dict[int, np.ndarray]:
        """One action per slot; one batched forward pass for the slots whose queue is empty.

        Raises
        ------
        SlotErrors
            Naming the slots whose observation does not fit the policy (the others get
            their actions), or every slot that needed the forward pass if it failed.
        """
        for slot in observations:
            if slot not in self._slots:
                self.reset_slot(slot)
        if self._sampler is None:
            return self._select_unbatched(observations)
        errors: dict[int, BaseException] = {}
        self._observe(observations, errors)
        needed = [s for s in observations if s not in errors and not self._slots[s].queue]
        if needed:
            try:
                chunks = self._forward(needed)
            except Exception as exc:
                errors.update(dict.fromkeys(needed, exc))
            else:
                for slot, chunk in zip(needed, chunks, strict=True):
                    self._slots[slot].queue.extend(chunk)
                    self._slots[slot].chunks += 1
        actions = {
            slot: self._slots[slot].queue.popleft() for slot in observations if slot not in errors
        }
        if errors:
            raise SlotErrors(errors, actions)
        return actions

    def _observe(
        self, observations: Mapping[int, Observation], errors: dict[int, BaseException]
    ) -> None:
        """Preprocess (as one batch) the observations a forward pass will read, and add each
        to its slot's history."""
        assert self._sampler is not None
        history = self._sampler.history
        frames: dict[int, dict[str, Any]] = {}
        for slot, observation in observations.items():
            if history == 1 and self._slots[slot].queue:
                continue
            try:
                where = "the scene" if slot == _PLAIN else f"the scene of slot {slot}"
                self.check_observation(observation, where=where)
                frames[slot] = self._batch(observation)
            except Exception as exc:
                errors[slot] = exc
        if not frames:
            return
        try:
            rows = self._prepared_rows(list(frames.values()))
        except Exception as exc:
            errors.update(dict.fromkeys(frames, exc))
            return
        for slot, row in zip(frames, rows, strict=True):
            kept = self._slots[slot].history
            if kept is None or kept.maxlen != history:
                kept = self._slots[slot].history = deque(maxlen=history)
            while len(kept) < history - 1:  # the first observation stands in for the past
                kept.append(row)
            kept.append(row)

    def _prepared_rows(self, frames: list[dict[str, Any]]) -> list[Frame]:
        """``frames`` preprocessed as one batch (one batch each with :attr:`exact_batches`),
        split into the sampler's per-slot rows."""
        assert self._sampler is not None
        if self.exact_batches and len(frames) > 1:
            return [row for frame in frames for row in self._prepared_rows([frame])]
        prepared = self.preprocessor(_stack(self._torch, frames))
        return self._sampler.frames(prepared, len(frames))

    def _forward(self, slots: list[int]) -> np.ndarray:
        """One forward pass for ``slots`` (their histories, their chunks' generators); the
        post-processed chunks, ``(len(slots), n_action_steps, action_dim)`` as ``float64``
        (one pass per slot with :attr:`exact_batches`)."""
        if self.exact_batches and len(slots) > 1:
            return np.concatenate([self._forward([slot]) for slot in slots])
        states = [self._slots[s] for s in slots]
        histories = [state.history for state in states if state.history is not None]
        generators = [chunk_generator(state.seed, state.chunks) for state in states]
        return self._chunks(histories, generators, self._n_action_steps)

    def _chunks(
        self, histories: list[deque[Frame]], generators: list[torch.Generator], steps: int
    ) -> np.ndarray:
        assert self._sampler is not None
        torch = self._torch
        with torch.inference_mode():
            chunk = self._sampler.predict(histories, generators)
            per_slot = isinstance(self._sampler, SeededPerSlot)
            self.inference_calls += len(histories) if per_slot else 1
            actions = self.postprocessor(chunk[:, :steps])
        array = np.asarray(actions.to("cpu", torch.float64).numpy())
        return array.reshape(len(histories), -1, array.shape[-1])

    def predict_chunks(
        self,
        observations: list[Observation],
        streams: list[tuple[int, int] | None] | None = None,
        steps: int | None = None,
    ) -> np.ndarray:
        """The action chunks of fresh episodes at ``observations``, in one forward pass
        (what ``pytest-pbs serve`` answers: no state kept between calls).

        Parameters
        ----------
        observations
            One observation per chunk.
        streams
            ``(seed, chunk index)`` of each chunk: its draws are those chunk ``index`` of an
            episode seeded ``seed`` makes in :meth:`select_actions`. ``None`` (for all or for
            one): a seed drawn from torch's global generator, index 0.
        steps
            Actions per chunk (default ``n_action_steps``; at most what the policy predicts).

        Raises
        ------
        PbsInputError
            If an observation does not fit the policy.
        """
        if self._sampler is None:
            raise PbsInputError(
                f"policy {self.path!r} keeps its own episode state (temporal ensembling or an "
                "observation history): it answers one episode at a time, not stateless chunks"
            )
        for i, observation in enumerate(observations):
            self.check_observation(observation, where=f"observation {i}")
        torch = self._torch
        given = streams if streams is not None else [None] * len(observations)
        picked = [s if s is not None else (int(torch.randint(0, 2**62, (1,))), 0) for s in given]
        prepared = self.preprocessor(_stack(torch, [self._batch(o) for o in observations]))
        rows = self._sampler.frames(prepared, len(observations))
        history = self._sampler.history
        histories = [deque([row] * history, maxlen=history) for row in rows]
        generators = [chunk_generator(seed, index) for seed, index in picked]
        return self._chunks(histories, generators, steps or self._n_action_steps)

    def _select_unbatched(self, observations: Mapping[int, Observation]) -> dict[int, np.ndarray]:
        """lerobot's own ``select_action`` (policies that keep their own episode state: one
        episode at a time)."""
        torch = self._torch
        actions: dict[int, np.ndarray] = {}
        errors: dict[int, BaseException] = {}
        for slot, observation in observations.items():
            try:
                batch = self.preprocessor(self._batch(observation))
                with torch.inference_mode():
                    action = self.postprocessor(self.policy.select_action(batch))
                    self.inference_calls += 1
                actions[slot] = np.asarray(action.to("cpu", torch.float64).numpy()).reshape(-1)
            except Exception as exc:
                errors[slot] = exc
        if errors:
            raise SlotErrors(errors, actions)
        return actions


#: The slot :meth:`LeRobotPolicy.select_action` runs its episode in (apart from the runner's).
_PLAIN = -1


@dataclass
class _SlotState:
    """One slot's episode: its seed, chunks asked for so far, action queue and history."""

    seed: int
    chunks: int = 0
    queue: deque[np.ndarray] = field(default_factory=deque)
    history: deque[Frame] | None = None


def _stack(torch: Any, frames: list[dict[str, Any]]) -> dict[str, Any]:
    """Single-observation frames as one batch (tasks as a list)."""
    batch: dict[str, Any] = {}
    for key in frames[0]:
        values = [frame[key] for frame in frames]
        batch[key] = values if key == "task" else torch.stack(values)
    return batch


def _is_visual(feature: object) -> bool:
    kind = getattr(feature, "type", None)
    return getattr(kind, "name", str(kind)).upper() == "VISUAL"
