"""Loading a LeRobot checkpoint offline: its own policy type's modules only, its processors,
a LoRA adapter merged into its base, and :func:`load_policy`, which returns the adapter.

torch and lerobot are imported lazily; without them :class:`PbsMissingExtraError` names the
pip extra (``lerobot``).
"""

from __future__ import annotations

import importlib
import importlib.util
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from pytest_pbs.errors import PbsInputError, PbsMissingExtraError
from pytest_pbs.policies.base import Policy
from pytest_pbs.policies.lerobot.adapter import LeRobotPolicy
from pytest_pbs.policies.lerobot.checkpoint import (
    POSTPROCESSOR_FILE,
    PREPROCESSOR_FILE,
    checkpoint_dir,
    checkpoint_type,
    review_pipeline_files,
)
from pytest_pbs.policies.lerobot.imports import (
    defer_policies_package,
    forget_modules_since,
    lean_imports,
)
from pytest_pbs.policies.weights import check_weight_files

if TYPE_CHECKING:
    from pytest_pbs.core.interfaces import Scene

__all__ = [
    "adapter_base_path",
    "import_policy_class",
    "load_adapter_for_inference",
    "load_checkpoint",
    "load_policy",
    "read_policy_config",
]

_T = TypeVar("_T")


def _require_lerobot() -> None:
    for module in ("torch", "lerobot"):
        if importlib.util.find_spec(module) is None:
            raise PbsMissingExtraError(module, extra="lerobot")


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
    defer_policies_package()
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


def load_checkpoint(directory: str | os.PathLike[str], device: str = "cpu") -> tuple[Any, Any, Any]:
    """A LeRobot ``save_pretrained`` folder as ``(policy, preprocessor, postprocessor)``.

    The policy is float32 and in eval mode; everything is loaded offline. Only the
    checkpoint's own policy type is imported where lerobot's layout allows it (lerobot's
    factory, which imports every type, otherwise), and with it the modules lerobot imports
    only for names a loaded policy does not use stay off the path
    (:mod:`.imports`); should that load fail, it is undone and run
    again with every import made the normal way.

    Raises
    ------
    PbsInputError
        If the folder's config cannot be parsed, or a processor pipeline names anything but
        registered steps (:func:`~.checkpoint.review_pipeline_file`: checked before lerobot
        reads it).
    """
    _require_lerobot()
    review_pipeline_files(directory)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    path = str(directory)
    kind = checkpoint_type(path)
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
    scene: Scene | None = None,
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
    check_weight_files(Path(spec).expanduser(), allow_pickle)
    directory = checkpoint_dir(spec)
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
