"""Modules kept off a policy's import path: stand-ins, deferred names, the fallback."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from pytest_pbs.policies.lerobot.imports import (
    Deferred,
    OffPathModule,
    defines_at_top_level,
    forget_modules_since,
    lean_imports,
    top_level_names,
)

REPO = Path(__file__).resolve().parents[2]
CHECKPOINT = REPO / "examples" / "checkpoints" / "act_tabletop"
HEAVY = ("datasets", "pandas", "pyarrow", "torch._dynamo", "deepdiff", "lerobot.envs", "av")


@pytest.fixture
def synthetic_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """A package with a module whose import is recorded, and a module importing names of it."""
    name = f"synthetic_lean_{tmp_path.name.replace('-', '_')}"
    package = tmp_path / name
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "heavy.py").write_text(
        "import sys\n"
        "sys.modules[__name__].RAN = getattr(sys.modules[__name__], 'RAN', 0) + 1\n"
        "def double(x):\n    return 2 * x\n"
        "class Thing:\n    size = 3\n"
        "OTHER = 'other'\n"
    )
    (package / "user.py").write_text(f"from {name}.heavy import Thing, double\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    yield name
    for module in [m for m in sys.modules if m.split(".")[0] == name]:
        del sys.modules[module]


def test_listed_names_defer_the_module_until_first_use(synthetic_package: str) -> None:
    import importlib

    heavy = f"{synthetic_package}.heavy"
    with lean_imports({heavy: ("Thing", "double")}) as standing:
        user = importlib.import_module(f"{synthetic_package}.user")
        assert standing == [heavy]
        assert isinstance(sys.modules[heavy], OffPathModule)
        assert isinstance(user.double, Deferred) and isinstance(user.Thing, Deferred)
    assert heavy not in sys.modules  # the unused stand-in left with the block
    assert user.double(21) == 42  # first use: the real module, once
    real = sys.modules[heavy]
    assert real.RAN == 1 and not isinstance(real, OffPathModule)
    assert user.Thing.size == 3
    assert isinstance(real.Thing(), user.Thing)  # type: ignore[arg-type]
    assert issubclass(real.Thing, user.Thing)  # type: ignore[arg-type]

    class Sub(user.Thing):  # type: ignore[misc,name-defined]
        pass

    assert issubclass(Sub, real.Thing) and Sub.size == 3


def test_any_other_name_imports_the_real_module_at_once(synthetic_package: str) -> None:
    import importlib

    heavy = f"{synthetic_package}.heavy"
    with lean_imports({heavy: ("double",)}):
        user = importlib.import_module(f"{synthetic_package}.user")  # also takes Thing
        assert not isinstance(user.Thing, Deferred) and user.Thing.size == 3
        assert not isinstance(sys.modules[heavy], OffPathModule)
        assert sys.modules[heavy].RAN == 1
        assert user.double(2) == 4


def test_no_stand_in_for_an_imported_module_or_a_name_it_does_not_define(
    synthetic_package: str,
) -> None:
    import importlib

    heavy = f"{synthetic_package}.heavy"
    with lean_imports({heavy: ("double", "renamed_in_another_version")}) as standing:
        assert standing == []
    importlib.import_module(heavy)
    with lean_imports({heavy: ("double",)}) as standing:
        assert standing == []
    with lean_imports({f"{synthetic_package}.missing": ("x",)}) as standing:
        assert standing == []
    assert top_level_names(Path(sys.modules[heavy].__file__ or "")) >= {
        "double",
        "Thing",
        "OTHER",
        "sys",
    }


def test_forget_modules_since_drops_only_new_modules_under_the_prefixes(
    synthetic_package: str,
) -> None:
    import importlib

    before = set(sys.modules)
    importlib.import_module(f"{synthetic_package}.user")
    forget_modules_since(before, ("not_this_one",))
    assert f"{synthetic_package}.user" in sys.modules
    forget_modules_since(before, (synthetic_package,))
    assert not [m for m in sys.modules if m.split(".")[0] == synthetic_package]
    assert "pytest" in sys.modules


# ---------------------------------------------------------------------- the bundled policy
needs_checkpoint = pytest.mark.skipif(
    not (CHECKPOINT / "config.json").is_file(), reason="bundled checkpoint not trained yet"
)

_SCRIPT = """
import json, sys
import numpy as np
import pytest_pbs.policies.lerobot.imports as lean
from pytest_pbs.policies.lerobot import loading
mode = sys.argv[1]
if mode == "normal":
    lean.OFF_PATH.clear()
calls = []
if mode == "fails":
    real = loading._load_checkpoint
    def failing_once(*args):
        calls.append(any(isinstance(m, lean.OffPathModule) for m in list(sys.modules.values())))
        if len(calls) == 1:
            raise RuntimeError("a wrong guess")
        return real(*args)
    loading._load_checkpoint = failing_once
from pytest_pbs.sim import load_scene
scene = load_scene("tabletop", image_size=64)
policy = loading.load_policy(sys.argv[2], scene=scene, num_threads=1)
observation = scene.reset((-0.22, 0.22), 1)
actions = np.array([policy.select_action(observation) for _ in range(3)])
loaded = [m for m in sys.argv[3].split(",") if m in sys.modules]
left = [n for n, m in list(sys.modules.items()) if isinstance(m, lean.OffPathModule)]
from lerobot.configs.train import TrainPipelineConfig
import lerobot.policies.pretrained as pretrained
same = getattr(pretrained.TrainPipelineConfig, "resolve", lambda: pretrained.TrainPipelineConfig)()
print(json.dumps({"actions": actions.tobytes().hex(), "loaded": loaded, "calls": calls,
                  "train_config": same is TrainPipelineConfig, "left": left}))
"""


def _load_in_subprocess(mode: str) -> dict[str, object]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    out = subprocess.run(
        [sys.executable, "-c", _SCRIPT, mode, str(CHECKPOINT), ",".join(HEAVY)],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    ).stdout
    result: dict[str, object] = json.loads(out.splitlines()[-1])
    return result


@pytest.mark.sim
@pytest.mark.slow
@needs_checkpoint
def test_bundled_policy_loads_lean_and_acts_as_with_every_import() -> None:
    pytest.importorskip("lerobot")
    lean = _load_in_subprocess("lean")
    normal = _load_in_subprocess("normal")
    assert lean["loaded"] == []  # datasets, pandas, torch._dynamo, ... never imported
    assert lean["left"] == []  # no stand-in outlives the load
    assert set(normal["loaded"]) >= {"datasets", "pandas", "torch._dynamo"}  # type: ignore[arg-type]
    assert lean["actions"] == normal["actions"]
    assert lean["train_config"] is True and normal["train_config"] is True


@pytest.mark.sim
@pytest.mark.slow
@needs_checkpoint
def test_a_failed_lean_load_is_undone_and_loaded_the_normal_way() -> None:
    pytest.importorskip("lerobot")
    failed_once = _load_in_subprocess("fails")
    normal = _load_in_subprocess("normal")
    assert failed_once["calls"] == [True, False]  # second try: no stand-in left anywhere
    assert failed_once["actions"] == normal["actions"]
    assert "datasets" in failed_once["loaded"]  # type: ignore[operator]


_TRAINING_SCRIPT = """
import json, sys
from pytest_pbs.policies.lerobot import import_policy_class
from pytest_pbs.policies.lerobot.imports import OffPathModule
policy_class = import_policy_class("act")
from lerobot.policies.act.modeling_act import ACTPolicy
loaded = [m for m in sys.argv[1].split(",") if m in sys.modules]
left = [n for n, m in list(sys.modules.items()) if isinstance(m, OffPathModule)]
print(json.dumps({"same": policy_class is ACTPolicy, "loaded": loaded, "left": left,
                  "groot": "lerobot.policies.groot" in sys.modules}))
"""


@pytest.mark.slow
def test_training_code_imports_act_alone() -> None:
    """``import_policy_class`` (the trainers' import) gives lerobot's own ``ACTPolicy`` with
    no other policy type (GR00T: transformers) and none of the off-path modules imported."""
    pytest.importorskip("lerobot")
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1"}
    out = subprocess.run(
        [sys.executable, "-c", _TRAINING_SCRIPT, ",".join(HEAVY)],
        capture_output=True,
        text=True,
        env=env,
        check=True,
    ).stdout
    result = json.loads(out.splitlines()[-1])
    assert result == {"same": True, "loaded": [], "left": [], "groot": False}


def test_defines_at_top_level_scans_and_parses_only_what_the_scan_misses(tmp_path: Path) -> None:
    module = tmp_path / "synthetic_module.py"
    module.write_text(
        "import json as codec\n"
        "LIMIT: int = 3\n"
        "async def fetch():\n    pass\n"
        "class Holder:\n    def inner(self):\n        pass\n"
    )
    assert defines_at_top_level(module, ("fetch", "Holder", "LIMIT"))  # found by the scan
    assert defines_at_top_level(module, ("codec", "Holder"))  # the import: the parse's answer
    assert not defines_at_top_level(module, ("inner",))  # a method, not a module name
    assert not defines_at_top_level(module, ("Holder", "absent"))
    assert not defines_at_top_level(tmp_path / "missing.py", ("anything",))
