"""What every remote-policy protocol shares: its errors, the transport interface, image helpers.

A *transport* is one connection to one policy server in one protocol (openpi websocket,
vla-eval websocket, OpenVLA-OFT HTTP). :class:`~pytest_pbs.policies.remote.RemotePolicy`
holds one transport per rollout slot and does the rest (observation mapping, action chunks,
replanning, retries) the same way for all of them. Every call that waits on the server is
given the request's :class:`~pytest_pbs.policies.remote.receive.Deadline`.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping
from typing import TYPE_CHECKING, Protocol

import numpy as np

from pytest_pbs.errors import PbsInputError
from pytest_pbs.policies.base import EpisodeOutcome

if TYPE_CHECKING:
    from pytest_pbs.policies.remote.receive import Deadline

__all__ = [
    "ConnectionLost",
    "RemotePolicyError",
    "RemoteProtocolError",
    "RemoteTimeout",
    "Transport",
    "resize_with_pad",
]


class RemotePolicyError(RuntimeError):
    """The policy server failed (its message is included) or answered out of protocol.

    The message always names the server's address.
    """


class RemoteProtocolError(RemotePolicyError):
    """The policy server answered something its protocol does not allow (a chunk that is not
    numbers, a timing or a capability of the wrong type); the message names the server and the
    field."""


class RemoteTimeout(RemotePolicyError):
    """A request to the policy server ran out of its deadline (the whole request's, not one
    read's)."""


class ConnectionLost(Exception):
    """Internal: the connection failed in a way a reconnect may cure (refused, reset, closed)."""


class Transport(Protocol):
    """One connection to one policy server.

    Attributes
    ----------
    address : str
        The address as the user gave it (for messages).
    """

    address: str

    @property
    def connected(self) -> bool:
        """Whether a connection is open (a closed one is reopened before the next request)."""
        ...

    def open(self, deadline: Deadline) -> dict[str, object]:
        """Connect and shake hands within ``deadline``; return the server's metadata (openpi's
        first frame, vla-eval's ``hello`` reply, ``{}`` over HTTP).

        Raises
        ------
        ConnectionLost
            If nothing listens there yet (the caller retries with backoff).
        RemotePolicyError
            If the server answered but refused or broke the handshake.
        """
        ...

    def request(self, observation: Mapping[str, object], deadline: Deadline) -> dict[str, object]:
        """One round trip within ``deadline``: an observation in the server's format ->
        ``{"actions": ...}``.

        Raises
        ------
        ConnectionLost
            If the connection broke (the caller reconnects and retries).
        RemotePolicyError
            If the server answered with an error, out of protocol, or not within the timeout.
        """
        ...

    def start_episode(self, task: str, seed: int | None) -> None:
        """A new episode begins, with the rollout's seed (a no-op where the protocol has no
        such message)."""
        ...

    def end_episode(self, outcome: EpisodeOutcome) -> None:
        """The episode ended (a no-op where the protocol has no such message)."""
        ...

    def close(self) -> None:
        """Close the connection (a later :meth:`open` reconnects)."""
        ...


def resize_with_pad(image: np.ndarray, height: int, width: int) -> np.ndarray:
    """Resize keeping the aspect ratio, then pad with black to ``height x width`` (``uint8``).

    The geometry of ``openpi_client.image_tools.resize_with_pad`` (PIL bilinear, sizes
    truncated, the image centred in the padding); with PIL absent, a numpy bilinear resize.
    """
    img = np.asarray(image)
    if img.ndim != 3:
        raise PbsInputError(f"expected an H x W x C image, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(np.asarray(img, dtype=np.float64) * 255.0, 0, 255).astype(np.uint8)
    h, w = img.shape[:2]
    if (h, w) == (height, width):
        return np.ascontiguousarray(img)
    ratio = max(w / width, h / height)
    new_h, new_w = max(1, int(h / ratio)), max(1, int(w / ratio))
    resized = resize_bilinear(np.ascontiguousarray(img), new_h, new_w)
    out = np.zeros((height, width, img.shape[2]), dtype=np.uint8)
    top_pad = max(0, (height - new_h) // 2)
    left_pad = max(0, (width - new_w) // 2)
    out[top_pad : top_pad + new_h, left_pad : left_pad + new_w] = resized
    return out


def resize_bilinear(img: np.ndarray, new_h: int, new_w: int) -> np.ndarray:
    """Bilinear resize of an ``H x W x C`` ``uint8`` image (PIL where it can, else numpy)."""
    if img.shape[:2] == (new_h, new_w):
        return img
    if img.shape[2] in (3, 4) and importlib.util.find_spec("PIL") is not None:
        from PIL import Image

        pil = Image.fromarray(img)
        return np.asarray(pil.resize((new_w, new_h), resample=Image.Resampling.BILINEAR))
    h, w = img.shape[:2]
    ys = (np.arange(new_h) + 0.5) * (h / new_h) - 0.5
    xs = (np.arange(new_w) + 0.5) * (w / new_w) - 0.5
    y0 = np.clip(np.floor(ys).astype(int), 0, h - 1)
    x0 = np.clip(np.floor(xs).astype(int), 0, w - 1)
    y1 = np.clip(y0 + 1, 0, h - 1)
    x1 = np.clip(x0 + 1, 0, w - 1)
    wy = np.clip(ys - y0, 0.0, 1.0)[:, None, None]
    wx = np.clip(xs - x0, 0.0, 1.0)[None, :, None]
    src = img.astype(np.float32)
    top = src[y0][:, x0] * (1 - wx) + src[y0][:, x1] * wx
    bottom = src[y1][:, x0] * (1 - wx) + src[y1][:, x1] * wx
    return np.clip(np.rint(top * (1 - wy) + bottom * wy), 0, 255).astype(np.uint8)


def scene_image(
    observation: Mapping[str, object], camera: str, required: bool
) -> np.ndarray | None:
    """``observation.images.<camera>`` as an array, ``None`` if absent and not ``required``.

    Raises
    ------
    PbsInputError
        If a required camera is missing (the message lists the cameras there are).
    """
    key = f"observation.images.{camera}"
    if key not in observation:
        if required:
            cams = sorted(k for k in observation if k.startswith("observation.images."))
            raise PbsInputError(
                f"observation has no {key!r} (cameras: {cams}); pick the camera with the "
                "mapping's image_camera="
            )
        return None
    return np.asarray(observation[key])
