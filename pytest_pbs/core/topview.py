"""``TopView``: the picture of the table a report draws under the rollout positions.

The worker that ran a pbs test's cells renders it from the very scene the test used (its task,
camera and arguments) and ships it to the controller in the cell payload; reports never rebuild a
scene from its name. Pure data: an RGB array and the world extent it covers, with a compact
JSON-safe encoding for the payload (zlib-compressed bytes, base64 text).
"""

from __future__ import annotations

import base64
import contextlib
import zlib
from dataclasses import dataclass
from typing import Any, TypedDict

import numpy as np

from pytest_pbs.errors import PbsInputError

__all__ = ["TopView", "TopViewJson"]


class TopViewJson(TypedDict):
    """Encoded form of a :class:`TopView` (what travels in a cell payload)."""

    shape: list[int]
    extent: list[float]
    zlib_b64: str


@dataclass(frozen=True, eq=False)
class TopView:
    """An RGB image of the table seen from above and the world rectangle it shows.

    Attributes
    ----------
    image : numpy.ndarray
        ``(H, W, 3)`` uint8, row 0 at the top of the picture (largest y).
    extent : tuple of float
        ``(xmin, xmax, ymin, ymax)`` in metres, world frame.
    """

    image: np.ndarray
    extent: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        image = np.asarray(self.image)
        if image.ndim != 3 or image.shape[2] != 3:
            raise PbsInputError(f"top view must be an (H, W, 3) image, got shape {image.shape}")
        x0, x1, y0, y1 = (float(v) for v in self.extent)
        if not (np.isfinite([x0, x1, y0, y1]).all() and x0 < x1 and y0 < y1):
            raise PbsInputError(f"top view extent must be finite with min < max, got {self.extent}")
        object.__setattr__(self, "image", image.astype(np.uint8, copy=False))
        object.__setattr__(self, "extent", (x0, x1, y0, y1))

    @classmethod
    def from_scene(cls, scene: Any, size: int = 512, *, fresh: bool = False) -> TopView:
        """Render ``scene``'s top view (``top_view(size)`` and ``top_view_extent()``).

        With ``fresh`` the scene is first reset with the distractor removed
        (``reset(None, 0)``), so the picture shows the task's start, not whatever state the
        last rollout left (its distractor, the cube in the bowl); a scene whose reset raises
        is drawn as it is. Without it, a scene that was never reset renders black (its state
        was never forwarded): it is then reset the same way and rendered again.
        """
        if fresh:
            with contextlib.suppress(Exception):  # drawn as it is: a picture, not a rollout
                scene.reset(None, 0)
        image = np.asarray(scene.top_view(size))
        if image.size == 0 or int(image.max()) == 0:
            scene.reset(None, 0)
            image = np.asarray(scene.top_view(size))
        x0, x1, y0, y1 = (float(v) for v in scene.top_view_extent())
        return cls(image, (x0, x1, y0, y1))

    def to_json(self) -> TopViewJson:
        """The compact JSON-safe encoding (see :meth:`from_json`)."""
        raw = zlib.compress(np.ascontiguousarray(self.image).tobytes(), level=6)
        return {
            "shape": [int(v) for v in self.image.shape],
            "extent": list(self.extent),
            "zlib_b64": base64.b64encode(raw).decode("ascii"),
        }

    @classmethod
    def from_json(cls, obj: TopViewJson | dict[str, Any]) -> TopView:
        """Decode :meth:`to_json`'s output.

        Raises
        ------
        PbsInputError
            If the encoding is malformed.
        """
        try:
            shape = tuple(int(v) for v in obj["shape"])
            data = zlib.decompress(base64.b64decode(obj["zlib_b64"]))
            image = np.frombuffer(data, dtype=np.uint8).reshape(shape)
            x0, x1, y0, y1 = (float(v) for v in obj["extent"])
        except (KeyError, TypeError, ValueError, zlib.error) as exc:
            raise PbsInputError(f"malformed top view in a cell payload ({exc})") from None
        return cls(image, (x0, x1, y0, y1))
