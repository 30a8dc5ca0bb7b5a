"""A domain shift for the tabletop scene: what a real robot brings that the simulator lacks.

A :class:`DomainShift` moves the front camera off its nominal pose, changes the light, puts a
texture on the table and adds noise to the commanded grasp target. The tabletop scene takes one
as ``domain_shift=`` (a preset name of :data:`SHIFTS` or an instance); with none (the default)
nothing here runs and the scene is exactly the MJCF's.

It stands in for a real robot when no robot is at hand: the shifted scene's own exhaustive map
is the "real" truth against which trial sheets and corrected estimates are tested. It is a
stand-in, not a model of any particular robot.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from pytest_pbs.errors import PbsInputError
from pytest_pbs.sim.base import orbit_camera

__all__ = [
    "SHIFTS",
    "ActionNoise",
    "DomainShift",
    "apply_to_model",
    "build_model",
    "compile_model",
    "resolve_shift",
]

#: Stream word mixed into the episode seed for the control noise (leaves the reset draws alone).
_NOISE_STREAM = 0x5EA1


@dataclass(frozen=True)
class DomainShift:
    """What differs between the simulated scene and its "real" stand-in.

    Attributes
    ----------
    name : str
        Shown in reports (``"robot"``).
    camera_offset : tuple of float
        Metres added to the front camera's position (world frame), after its factors.
    camera_yaw, camera_pitch : float
        Degrees the front camera is orbited by, after the scene's ``camera_*`` factors.
    light : float
        Factor on the light's intensity, after the scene's ``light`` factor.
    light_tint : tuple of float
        Per-channel factor on the directional light's diffuse colour.
    table_texture : tuple of two RGB triples, or None
        Colours of a checker texture on the table top (``None``: the plain table).
    texture_repeat : int
        Checker squares along each side of the table.
    action_noise : float
        Standard deviation (metres) of Gaussian noise on the commanded grasp target, drawn per
        control step from the episode seed (so a rollout is still reproducible).
    """

    name: str
    camera_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_yaw: float = 0.0
    camera_pitch: float = 0.0
    light: float = 1.0
    light_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    table_texture: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    texture_repeat: int = 6
    action_noise: float = 0.0


#: Presets, measured on the bundled policy (``docs/measurements.md``): ``"robot"`` moves the
#: front camera by about 8 mm and 1 degree and adds 2 mm of control noise; ``"robot-texture"``
#: moves it twice as far and puts a faint checker on the table; ``"robot-strong"`` adds a
#: slightly dimmer, warmer light and a plainer checker. The policy reads colour: texture and
#: light move its failures more than the camera does.
SHIFTS: dict[str, DomainShift] = {
    "robot": DomainShift(
        name="robot",
        camera_offset=(0.005, -0.005, 0.003),
        camera_yaw=1.0,
        action_noise=0.002,
    ),
    "robot-texture": DomainShift(
        name="robot-texture",
        camera_offset=(0.01, -0.01, 0.005),
        camera_yaw=2.0,
        table_texture=((0.55, 0.45, 0.35), (0.57, 0.47, 0.37)),
        action_noise=0.002,
    ),
    "robot-strong": DomainShift(
        name="robot-strong",
        camera_offset=(0.01, -0.01, 0.005),
        camera_yaw=2.0,
        light=0.95,
        light_tint=(1.0, 0.98, 0.95),
        table_texture=((0.55, 0.45, 0.35), (0.6, 0.5, 0.4)),
        action_noise=0.002,
    ),
}


def resolve_shift(value: str | DomainShift | None) -> DomainShift | None:
    """The shift named or given (``None`` and ``"none"``: no shift)."""
    if value is None or isinstance(value, DomainShift):
        return value
    name = str(value)
    if name.lower() == "none":
        return None
    if name not in SHIFTS:
        raise PbsInputError(
            f"unknown domain_shift {name!r} for scene 'tabletop'; valid: none, {', '.join(SHIFTS)}"
        )
    return SHIFTS[name]


def build_model(
    path: Path, domain_shift: str | DomainShift | None
) -> tuple[mujoco.MjModel, ActionNoise]:
    """The scene's compiled model with the shift applied, and the control noise of the shift.

    Without a shift the model is the MJCF's, compiled as it is, and the noise is none.
    """
    noise = ActionNoise(domain_shift)
    model = compile_model(path, noise.shift)
    apply_to_model(model, noise.shift)
    return model, noise


def compile_model(path: Path, shift: DomainShift | None) -> mujoco.MjModel:
    """The scene's model; with a table texture, the MJCF gets the texture before compiling."""
    if shift is None or shift.table_texture is None:
        return mujoco.MjModel.from_xml_path(str(path))
    spec = mujoco.MjSpec.from_file(str(path))
    first, second = shift.table_texture
    spec.add_texture(
        name="shift_table",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        width=64,
        height=64,
        rgb1=list(first),
        rgb2=list(second),
    )
    material = spec.material("table")
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "shift_table"
    material.texrepeat = [shift.texture_repeat, shift.texture_repeat]
    material.rgba = [1.0, 1.0, 1.0, 1.0]
    return spec.compile()


def apply_to_model(model: mujoco.MjModel, shift: DomainShift | None) -> None:
    """Move the front camera and change the light, in place (before the scene's own factors).

    The camera is orbited by the shift's yaw and pitch about the table point it looks at, then
    offset; the light's intensity is scaled and its colour tinted. Nothing happens without a
    shift.
    """
    if shift is None:
        return
    orbit_camera(model, "front", shift.camera_yaw, shift.camera_pitch, 1.0, scene="tabletop")
    camera = model.camera("front").id
    model.cam_pos[camera] = model.cam_pos[camera] + np.asarray(shift.camera_offset)
    model.light_diffuse[:] = model.light_diffuse * shift.light * np.asarray(shift.light_tint)
    model.vis.headlight.diffuse[:] = np.asarray(model.vis.headlight.diffuse) * shift.light
    model.vis.headlight.ambient[:] = np.asarray(model.vis.headlight.ambient) * shift.light


class ActionNoise:
    """The commanded grasp target of each control step, with the shift's noise, if any.

    Parameters
    ----------
    shift
        A preset name, a :class:`DomainShift` or ``None`` (no noise; see :func:`resolve_shift`).
    """

    def __init__(self, shift: str | DomainShift | None) -> None:
        self.shift = resolve_shift(shift)
        self.scale = 0.0 if self.shift is None else float(self.shift.action_noise)
        self._rng = np.random.default_rng(0)

    def start_episode(self, seed: int) -> int:
        """Start the noise stream of the episode with ``seed``; returns ``int(seed)``."""
        seed = int(seed)
        if self.scale > 0:
            self._rng = np.random.default_rng([seed, _NOISE_STREAM])
        return seed

    def apply(self, target: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
        """``target`` plus this step's noise, clipped to ``[low, high]`` (no noise at scale 0)."""
        if self.scale > 0:
            target = target + self._rng.normal(0.0, self.scale, 3)
        return np.clip(target, low, high)
