"""Adapter: any LeRobot ``PreTrainedPolicy`` checkpoint behind the runner's policy interface.

A checkpoint is a ``save_pretrained`` directory (``config.json`` with the policy ``type``,
``model.safetensors``, and the ``policy_preprocessor.json`` / ``policy_postprocessor.json``
pipelines with their normalisation stats). :func:`load_policy` loads it offline, on CPU by
default, and returns a :class:`LeRobotPolicy` with ``reset()`` and
``select_action(observation) -> np.ndarray``.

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

torch and lerobot are imported lazily; without them :class:`PbsMissingExtraError` names the
pip extra (``lerobot``).
"""

from __future__ import annotations

import importlib.util
import json
import os
import types
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.policies.base import Observation, Policy, SlotErrors

__all__ = [
    "LeRobotPolicy",
    "adapter_base_path",
    "import_policy_class",
    "load_adapter_for_inference",
    "load_checkpoint",
    "load_policy",
    "read_policy_config",
]

_T = TypeVar("_T")

PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"


def _require_lerobot() -> None:
    for module in ("torch", "lerobot"):
        if importlib.util.find_spec(module) is None:
            raise PbsMissingExtraError(module, extra="lerobot")


def _checkpoint_dir(path: str | os.PathLike[str]) -> Path:
    p = Path(path).expanduser()
    if not p.exists():
        raise PbsInputError(f"policy checkpoint {str(p)!r} does not exist")
    if not p.is_dir():
        raise PbsInputError(
            f"policy checkpoint {str(p)!r} is not a directory; expected a LeRobot "
            "save_pretrained folder (config.json, model.safetensors, policy_preprocessor.json)"
        )
    config = p / "config.json"
    if not config.is_file():
        raise PbsInputError(
            f"{str(p)!r} is not a LeRobot checkpoint: it has no config.json "
            "(expected a save_pretrained folder: config.json, model.safetensors, "
            "policy_preprocessor.json, policy_postprocessor.json)"
        )
    try:
        kind = json.loads(config.read_text()).get("type")
    except (OSError, ValueError, AttributeError) as exc:
        raise PbsInputError(f"{config} is not a readable LeRobot config ({exc})") from None
    if not isinstance(kind, str):
        raise PbsInputError(
            f"{config} is not a LeRobot policy config: it has no 'type' (e.g. \"act\")"
        )
    adapter = (p / "adapter_config.json").is_file()
    if not adapter and not (p / "model.safetensors").is_file():
        raise PbsInputError(f"LeRobot checkpoint {str(p)!r} has no model.safetensors")
    missing = [f for f in (PREPROCESSOR_FILE, POSTPROCESSOR_FILE) if not (p / f).is_file()]
    if missing:
        raise PbsInputError(
            f"LeRobot checkpoint {str(p)!r} has no {' / '.join(missing)}: pytest-pbs needs the "
            "policy's pre/post-processors (saved by lerobot >= 0.4 training) to normalise "
            "observations and actions as in training"
        )
    return p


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
    def reset(self, seed: int | None = None) -> None:
        """Clear the action queue (and the wrapped policy's state) before an episode (``seed``
        is not used here: at B = 1 the runner seeds torch's global generator from it)."""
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


class _DeferredPackage(types.ModuleType):
    """A package whose ``__init__`` runs only when a name it defines is first asked for.

    ``lerobot.policies``'s ``__init__`` imports the configuration of every policy type (and
    through GR00T's, its model code); ``lerobot.processor``'s imports every processor step,
    the tokenizer's among them (hence transformers and scikit-learn). Importing one
    submodule needs only the package's ``__path__``. Where the ``__init__`` is nothing but
    ``from .submodule import name`` lines (``exports``), asking for such a name imports that
    submodule alone and returns the very object the ``__init__`` would have bound; any other
    name runs the real ``__init__`` once, so ``from lerobot.policies import ACTConfig`` or
    ``lerobot.processor.TokenizerProcessorStep`` elsewhere still work.
    """

    _pbs_exports: dict[str, str]
    _pbs_loaded: bool

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or self.__dict__.get("_pbs_loaded", False):
            raise AttributeError(name)
        exports: dict[str, str] = self.__dict__.get("_pbs_exports", {})
        if name in exports or importlib.util.find_spec(f"{self.__name__}.{name}") is not None:
            submodule = importlib.import_module(f"{self.__name__}.{exports.get(name, name)}")
            value = getattr(submodule, name) if name in exports else submodule
            setattr(self, name, value)
            return value
        self.load_fully()
        return getattr(self, name)

    def load_fully(self) -> None:
        """Run the package's real ``__init__`` (once)."""
        if self.__dict__.get("_pbs_loaded", False):
            return
        self._pbs_loaded = True
        spec = self.__spec__
        if spec is not None and spec.loader is not None:
            spec.loader.exec_module(self)


def _init_exports(origin: str | None) -> dict[str, str]:
    """``name -> submodule`` for an ``__init__`` made only of ``from .sub import name`` lines
    (besides its docstring and ``__all__``); empty where it does anything else."""
    import ast

    if origin is None:
        return {}
    try:
        tree = ast.parse(Path(origin).read_text())
    except (OSError, SyntaxError, ValueError):
        return {}
    exports: dict[str, str] = {}
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module:
            if "." in node.module or any(alias.name == "*" for alias in node.names):
                return {}
            for alias in node.names:
                exports[alias.asname or alias.name] = node.module
        elif isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
            continue  # the docstring
        elif isinstance(node, ast.Assign) and all(
            isinstance(target, ast.Name) and target.id == "__all__" for target in node.targets
        ):
            continue
        else:
            return {}
    return exports


def _defer_package(name: str, per_name: bool) -> None:
    """Put ``name`` (a subpackage of lerobot) in ``sys.modules`` as a :class:`_DeferredPackage`
    of its own spec, unless it is imported already; ``per_name``: resolve the names its
    ``__init__`` imports one submodule at a time."""
    import sys

    if name in sys.modules:
        return
    import lerobot

    spec = importlib.util.find_spec(name)
    if spec is None or spec.submodule_search_locations is None:
        return
    package = _DeferredPackage(spec.name)
    package.__spec__ = spec
    package.__path__ = list(spec.submodule_search_locations)
    package.__file__ = spec.origin
    package.__package__ = spec.name
    package.__loader__ = spec.loader
    package._pbs_exports = _init_exports(spec.origin) if per_name else {}
    sys.modules[spec.name] = package
    setattr(lerobot, name.rsplit(".", 1)[-1], package)


def _defer_policies_package() -> None:
    _defer_package("lerobot.policies", per_name=False)
    _defer_package("lerobot.processor", per_name=True)


def _own_modules_possible(kind: str) -> bool:
    return kind.isidentifier() and kind != "groot"


def _own_modules(kind: str) -> Any:
    """The policy class of type ``kind``, importing only that type's modules (or None).

    lerobot's factory imports every policy type's configuration (GR00T's model code
    included) to dispatch on the type; a checkpoint needs its own type's
    ``configuration_<type>`` (registers the config), ``modeling_<type>`` and, where it
    exists, ``processor_<type>`` (registers its processor steps). None where the layout
    differs or the type needs the factory's special cases (GR00T).
    """
    if not _own_modules_possible(kind):
        return None
    _defer_policies_package()
    base = f"lerobot.policies.{kind}"
    try:
        if importlib.util.find_spec(f"{base}.modeling_{kind}") is None:
            return None
        importlib.import_module(f"{base}.configuration_{kind}")
        modeling = importlib.import_module(f"{base}.modeling_{kind}")
        if importlib.util.find_spec(f"{base}.processor_{kind}") is not None:
            importlib.import_module(f"{base}.processor_{kind}")
    except ImportError:
        return None
    from lerobot.policies.pretrained import PreTrainedPolicy

    for value in vars(modeling).values():
        if (
            isinstance(value, type)
            and issubclass(value, PreTrainedPolicy)
            and getattr(value, "name", None) == kind
        ):
            return value
    return None


def _load_processors(path: str, device: str) -> tuple[Any, Any]:
    """The checkpoint's saved pre/post-processor pipelines (as ``make_pre_post_processors``
    loads them for a pretrained path)."""
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import (
        batch_to_transition,
        policy_action_to_transition,
        transition_to_batch,
        transition_to_policy_action,
    )

    def load() -> tuple[Any, Any]:
        preprocessor = PolicyProcessorPipeline.from_pretrained(
            pretrained_model_name_or_path=path,
            config_filename=PREPROCESSOR_FILE,
            overrides={"device_processor": {"device": device}},
            to_transition=batch_to_transition,
            to_output=transition_to_batch,
        )
        postprocessor = PolicyProcessorPipeline.from_pretrained(
            pretrained_model_name_or_path=path,
            config_filename=POSTPROCESSOR_FILE,
            overrides={},
            to_transition=policy_action_to_transition,
            to_output=transition_to_policy_action,
        )
        return preprocessor, postprocessor

    try:
        return load()
    except ImportError:
        # A step registered by a processor module nothing imported yet (lerobot reports an
        # unknown registry name as ImportError): register them all, as lerobot's factory
        # would have, and load again.
        import lerobot.processor

        full = getattr(lerobot.processor, "load_fully", None)
        if not callable(full):
            raise
        full()
        return load()


def _checkpoint_type(path: str) -> str:
    try:
        kind = json.loads((Path(path) / "config.json").read_text()).get("type")
    except (OSError, ValueError, AttributeError):
        return ""
    return kind if isinstance(kind, str) else ""


def load_checkpoint(directory: str | os.PathLike[str], device: str = "cpu") -> tuple[Any, Any, Any]:
    """A LeRobot ``save_pretrained`` folder as ``(policy, preprocessor, postprocessor)``.

    The policy is float32 and in eval mode; everything is loaded offline. Only the
    checkpoint's own policy type is imported where lerobot's layout allows it (lerobot's
    factory, which imports every type, otherwise), and with it the modules lerobot imports
    only for names a loaded policy does not use stay off the path
    (:mod:`pytest_pbs.policies.lean_imports`); should that load fail, it is undone and run
    again with every import made the normal way.

    Raises
    ------
    PbsInputError
        If the folder's config cannot be parsed.
    """
    _require_lerobot()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    path = str(directory)
    kind = _checkpoint_type(path)
    if _own_modules_possible(kind):
        loaded = _lean_attempt(
            lambda: (
                None
                if (policy_class := _own_modules(kind)) is None
                else _load_checkpoint(path, device, policy_class)
            )
        )
        if loaded is not None:
            return loaded
    return _load_checkpoint(path, device, _own_modules(kind))


def _lean_attempt(action: Callable[[], _T | None]) -> _T | None:
    """``action()`` with the off-path modules standing in (:func:`lean_imports`); None where it
    gave None, or where it raised with stand-ins in place: then what it imported of lerobot is
    forgotten, so that the caller's normal-import retry starts clean."""
    import sys

    from pytest_pbs.policies.lean_imports import forget_modules_since, lean_imports

    before = set(sys.modules)
    standing: list[str] = []
    try:
        with lean_imports() as standing:
            return action()
    except Exception:
        if not standing:
            raise
        # A module kept off the path was needed after all.
        forget_modules_since(before, ("lerobot",))
        return None


def import_policy_class(kind: str) -> Any:
    """The LeRobot policy class of type ``kind`` (e.g. ``"act"``), imported as
    :func:`load_checkpoint` imports it: that type's own modules, with the modules lerobot needs
    only for other purposes kept off the path, else lerobot's factory.

    For training code on a machine whose other lerobot dependencies differ (a GPU box with
    another transformers, no PyAV): importing ``lerobot.policies.act.modeling_act`` directly
    runs ``lerobot.policies``'s ``__init__``, which imports every policy type.

    Parameters
    ----------
    kind
        The policy type, as in a checkpoint's ``config.json``.
    """
    _require_lerobot()
    if _own_modules_possible(kind):
        policy_class = _lean_attempt(lambda: _own_modules(kind)) or _own_modules(kind)
        if policy_class is not None:
            return policy_class
    from lerobot.policies.factory import get_policy_class

    return get_policy_class(kind)


def read_policy_config(path: str | os.PathLike[str]) -> Any:
    """A checkpoint folder's ``config.json`` as its LeRobot config (``ACTConfig``, ...).

    The same object as ``PreTrainedConfig.from_pretrained(path)`` (tested), decoded by the
    same draccus decoders; that method goes through ``draccus.parse`` to apply command-line
    overrides, which builds a full argument parser first, every field's help text read from
    the source with ``inspect``: 0.2 s of each worker's start. Where draccus cannot decode the
    file directly (another lerobot or draccus), ``from_pretrained`` reads it.

    Raises
    ------
    Exception
        Whatever ``from_pretrained`` raises for a folder it cannot read.
    """
    from lerobot.configs.policies import PreTrainedConfig

    try:
        from draccus.options import config_type
        from draccus.parsers.decoding import decode

        raw = json.loads((Path(path) / "config.json").read_text(encoding="utf-8"))
        with config_type("json"):
            config = decode(PreTrainedConfig, raw)
        if isinstance(config, PreTrainedConfig):
            return config
    except Exception:  # from_pretrained below reads it, or says what is wrong
        pass
    return PreTrainedConfig.from_pretrained(str(path))


def _load_checkpoint(path: str, device: str, policy_class: Any) -> tuple[Any, Any, Any]:
    import torch

    try:
        config = read_policy_config(path)
    except Exception as exc:
        raise PbsInputError(
            f"{path!r} is not a loadable LeRobot checkpoint: config.json could not be "
            f"parsed ({type(exc).__name__}: {exc})"
        ) from None
    config.device = device
    if hasattr(config, "pretrained_backbone_weights"):
        config.pretrained_backbone_weights = None  # weights come from the checkpoint, offline
    if policy_class is None:
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        policy = get_policy_class(config.type).from_pretrained(path, config=config)
        preprocessor, postprocessor = make_pre_post_processors(
            config,
            pretrained_path=path,
            preprocessor_overrides={"device_processor": {"device": device}},
        )
    else:
        policy = policy_class.from_pretrained(path, config=config)
        preprocessor, postprocessor = _load_processors(path, device)
    policy.to(device)
    policy.to(torch.float32)
    policy.eval()
    return policy, preprocessor, postprocessor


def adapter_base_path(path: str | os.PathLike[str]) -> Path:
    """The base checkpoint an adapter folder was trained on (relative paths resolved against
    the adapter folder, then the working directory)."""
    directory = Path(path)
    try:
        config = json.loads((directory / "adapter_config.json").read_text())
    except (OSError, ValueError) as exc:
        raise PbsInputError(f"{directory}: unreadable adapter_config.json ({exc})") from None
    base = config.get("base_model_name_or_path")
    if not base:
        raise PbsInputError(f"{directory}/adapter_config.json names no base_model_name_or_path")
    candidate = Path(base)
    if not candidate.is_absolute() and (directory / candidate).is_dir():
        candidate = directory / candidate
    if not candidate.is_dir():
        raise PbsInputError(
            f"{directory}: the adapter's base checkpoint {base!r} is not a folder here; copy it "
            "or edit base_model_name_or_path"
        )
    return candidate


def load_adapter_for_inference(
    path: str | os.PathLike[str], device: str = "cpu"
) -> tuple[Any, Any, Any]:
    """Base policy + LoRA adapter (merged, eval mode) and the processors.

    Follows lerobot's own loading of a PEFT policy (``PeftConfig`` -> base checkpoint ->
    ``PeftModel.from_pretrained``), then merges the adapter into the weights so rollouts run at
    the base policy's speed. The processors are the base checkpoint's (the adapter folder holds
    copies of them).
    """
    _require_lerobot()
    if importlib.util.find_spec("peft") is None:
        raise PbsMissingExtraError("peft", extra="lerobot")
    from peft import PeftModel

    directory = Path(path)
    policy, preprocessor, postprocessor = load_checkpoint(adapter_base_path(directory), device)
    merged = PeftModel.from_pretrained(policy, str(directory)).merge_and_unload()
    merged.eval()
    return merged, preprocessor, postprocessor


def load_policy(
    path_or_spec: str | os.PathLike[str],
    device: str = "cpu",
    scene: Any = None,
    num_threads: int | None = None,
    allow_pickle: bool | None = None,
) -> Policy:
    """Load a policy for rollouts from a LeRobot checkpoint directory.

    Parameters
    ----------
    path_or_spec
        A local ``save_pretrained`` directory of any LeRobot policy (``lerobot:PATH`` is
        accepted too), or a LoRA adapter folder written by ``pytest-pbs finetune`` (its base
        checkpoint is found through ``adapter_config.json``). Loaded offline; nothing is fetched
        from the hub.
    device
        Torch device (``"cpu"`` default; ``"cuda"`` where one exists).
    scene
        If given, the policy's observation keys/shapes and action length are checked against
        one observation of this scene.
    num_threads
        If given, ``torch.set_num_threads`` (1 is best with one pytest-xdist worker per core).
    allow_pickle
        Load pickle-based weights (``.bin``, ``.pt``, ``.pth``, ``.ckpt``) too; default no
        (``--pbs-allow-pickle`` sets it for a pytest run): unpickling can run code.

    Returns
    -------
    LeRobotPolicy
        Ready to use: ``reset()`` then ``select_action(observation)``.

    Raises
    ------
    PbsInputError
        If the path is not a LeRobot checkpoint, its weights are pickle files only and pickle
        is not allowed, or its inputs do not match the scene's observations (both sides are
        named).
    PbsMissingExtraError
        If torch or lerobot is not installed (extra ``lerobot``).
    """
    spec = os.fspath(path_or_spec)
    if spec.startswith("lerobot:"):
        spec = spec[len("lerobot:") :]
    from pytest_pbs.policies.weights import check_weight_files

    check_weight_files(Path(spec).expanduser(), allow_pickle)
    directory = _checkpoint_dir(spec)
    if num_threads is not None:
        _require_lerobot()
        import torch

        torch.set_num_threads(int(num_threads))
    if (directory / "adapter_config.json").is_file():
        # A LoRA adapter from `pytest-pbs finetune`: base checkpoint + adapter, merged.
        policy, preprocessor, postprocessor = load_adapter_for_inference(directory, device)
    else:
        policy, preprocessor, postprocessor = load_checkpoint(directory, device)
    adapter = LeRobotPolicy(policy, preprocessor, postprocessor, path=directory, device=device)
    if scene is not None:
        adapter.check_scene(scene)
    return adapter
