"""Adapter: any LeRobot ``PreTrainedPolicy`` behind the runner's policy interfaces.

Observations come from a scene as numpy arrays with LeRobot keys (``observation.state``,
``observation.images.<camera>`` as ``H x W x 3`` ``uint8``, ``task``); the adapter turns them
into the batch the policy's pre-processor expects (images as ``float32`` ``C x H x W`` in
``[0, 1]``) and returns the post-processed action as ``float64``.

For chunking policies (``n_action_steps > 1``, no temporal ensembling) the adapter keeps the
action queue itself and runs the pre/post-processors once per chunk rather than every step;
the actions are the same ones ``policy.select_action`` would return.

It is also a :class:`~pytest_pbs.policies.base.BatchedPolicy`: ``select_actions`` stacks the
observations of every slot whose action queue ran dry into one batch, runs one forward pass
(``predict_action_chunk``) and keeps each slot's chunk in that slot's own queue. Policies
that keep state across calls (temporal ensembling, observation history ``n_obs_steps > 1``)
cannot share one forward pass between episodes: for them ``max_slots`` is 1.
"""

from __future__ import annotations

import os
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import Observation, SlotErrors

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
        steps = getattr(config, "n_action_steps", 1)
        ensembling = getattr(config, "temporal_ensemble_coeff", None) is not None
        self._chunked = (
            isinstance(steps, int)
            and steps > 1
            and not ensembling
            and hasattr(policy, "predict_action_chunk")
        )
        self._n_action_steps = int(steps) if self._chunked else 1
        self._queue: deque[np.ndarray] = deque()
        self.inference_calls = 0
        history = getattr(config, "n_obs_steps", 1)
        self._batchable = (
            hasattr(policy, "predict_action_chunk")
            and not ensembling
            and (history is None or int(history) <= 1)
        )
        self.max_slots: int | None = None if self._batchable else 1
        # Slots started on the same tick run out of actions together and share a forward pass.
        self.sync_period = self._n_action_steps if self._batchable else 1
        self._slot_queues: dict[int, deque[np.ndarray]] = {}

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

    def check_scene(self, scene: Any, seed: int = 0) -> None:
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
    def reset(self) -> None:
        """Clear the action queue (and the wrapped policy's state) before an episode."""
        self._queue.clear()
        self.policy.reset()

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

        Raises
        ------
        PbsInputError
            If the observation lacks a key the policy reads or a shape differs.
        """
        if self._queue:
            return self._queue.popleft()
        torch = self._torch
        batch = self.preprocessor(self._batch(observation))
        with torch.inference_mode():
            if self._chunked:
                chunk = self.policy.predict_action_chunk(batch)[:, : self._n_action_steps]
            else:
                chunk = self.policy.select_action(batch)[:, None]
            self.inference_calls += 1
            actions = self.postprocessor(chunk)
        array = np.asarray(actions.to("cpu", torch.float64).numpy()).reshape(-1, actions.shape[-1])
        self._queue.extend(array[1:])
        return array[0]

    # ------------------------------------------------------------------ batched interface
    def reads_next_observation(self, slot: int) -> bool:
        """Whether the next :meth:`select_actions` call reads ``slot``'s observation.

        Only when that slot's action queue is empty (a new chunk is needed); otherwise its
        next action comes from the queue and the observation is not looked at, so the
        rollout runner lets the scene skip rendering it.
        """
        if not self._batchable:
            return not self._queue
        return not self._slot_queues.get(slot)

    def reset_slot(self, slot: int) -> None:
        """Start a new episode in ``slot``: empty that slot's action queue."""
        if not self._batchable:
            self.reset()
        self._slot_queues[slot] = deque()

    def select_actions(self, observations: Mapping[int, Observation]) -> dict[int, np.ndarray]:
        """One action per slot; one batched forward pass for the slots whose queue is empty.

        Raises
        ------
        SlotErrors
            Naming the slots whose observation does not fit the policy (the others get
            their actions), or every slot that needed the forward pass if it failed.
        """
        if not self._batchable:
            actions: dict[int, np.ndarray] = {}
            errors: dict[int, BaseException] = {}
            for slot, observation in observations.items():
                try:
                    actions[slot] = self.select_action(observation)
                except Exception as exc:
                    errors[slot] = exc
            if errors:
                raise SlotErrors(errors, actions)
            return actions
        errors = {}
        needed: dict[int, dict[str, Any]] = {}
        for slot, observation in observations.items():
            if self._slot_queues.get(slot):
                continue
            try:
                self.check_observation(observation, where=f"the scene of slot {slot}")
                needed[slot] = self._batch(observation)
            except Exception as exc:
                errors[slot] = exc
        if needed:
            try:
                chunks = self._forward(list(needed.values()))
            except Exception as exc:
                errors.update(dict.fromkeys(needed, exc))
            else:
                for slot, chunk in zip(needed, chunks, strict=True):
                    self._slot_queues[slot] = deque(chunk)
        actions = {
            slot: self._slot_queues[slot].popleft() for slot in observations if slot not in errors
        }
        if errors:
            raise SlotErrors(errors, actions)
        return actions

    def _forward(self, frames: list[dict[str, Any]]) -> np.ndarray:
        """Stack single-observation frames into a batch; the post-processed chunks,
        ``(len(frames), n_action_steps, action_dim)`` as ``float64``."""
        torch = self._torch
        batch: dict[str, Any] = {}
        for key in frames[0]:
            values = [frame[key] for frame in frames]
            batch[key] = values if key == "task" else torch.stack(values)
        batch = self.preprocessor(batch)
        with torch.inference_mode():
            chunk = self.policy.predict_action_chunk(batch)[:, : self._n_action_steps]
            self.inference_calls += 1
            actions = self.postprocessor(chunk)
        array = np.asarray(actions.to("cpu", torch.float64).numpy())
        return array.reshape(len(frames), -1, array.shape[-1])


def _is_visual(feature: Any) -> bool:
    kind = getattr(feature, "type", None)
    return getattr(kind, "name", str(kind)).upper() == "VISUAL"
