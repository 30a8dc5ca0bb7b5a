"""Held-out truth maps: irregular shapes and other sizes, contrasts and base rates (test doubles).

Written before the subset scan and the margin selection were evaluated on them, and never used
to choose their settings. Each is a 14 x 14 array of true failure probabilities over the
workspace (row 0 = smallest y), like ``benchmarks/maps.py``; shapes sit off the 7 x 7 grid's
cell lines. These are NOT outcomes of any policy.

Irregular shapes (base 0.15), for the window scan against the subset scan:

- ``l_mirror``: an L along the top and the right side, bars 2.2 fine units wide, p 0.6;
- ``diagonal_band``: a thin band ``|y - (13.4 - x)| / sqrt(2) <= 1.1``, ``x`` in [1.5, 12.5], p 0.6;
- ``ring_offset``: an annulus, radii 1.7 to 3.3 around (5.2, 8.6), p 0.65.

Other sizes, contrasts and base rates, for the localisation over delta:

- ``graded_bump``: a Gaussian bump, peak 0.75 at (9.3, 5.1), sd 2.2, on base 0.1 (the region
  shrinks as delta grows);
- ``low_base_blob``: base 0.03, a disc r 2.6 at (4.4, 4.9), p 0.45;
- ``high_base_band``: base 0.45, a horizontal band ``6.2 <= y <= 9.1``, p 0.9;
- ``two_contrasts``: base 0.15, discs r 2.0 at (3.5, 10.2), p 0.55, and r 2.4 at (10.4, 4.1),
  p 0.85.

Graded maps, whose delta-region changes with delta (added after a first look at the maps above,
whose regions are the same at every delta; still before any evaluation on these three):

- ``two_bumps``: base 0.12, Gaussian bumps of peak 0.5 at (4.2, 9.6), sd 1.8, and peak 0.8 at
  (10.1, 4.3), sd 2.0 (at large delta only the stronger one remains);
- ``ramp``: the rate rises linearly with x from 0.05 to 0.85 (a half-plane that shrinks);
- ``terraces``: base 0.1 with nested plateaus 0.35 (disc r 4.2), 0.55 (r 2.8) and 0.8 (r 1.4)
  around (7.6, 6.4).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

SIZE = 14
FloatMap = npt.NDArray[np.float64]
#: The risk margins of the localisation table.
DELTAS = (0.1, 0.15, 0.2, 0.3)


def _centres() -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    rows, cols = np.mgrid[0:SIZE, 0:SIZE]
    return cols + 0.5, rows + 0.5


def l_mirror() -> FloatMap:
    """An L along the top and the right side."""
    x, y = _centres()
    top = (x >= 4.1) & (x <= 12.2) & (y >= 10.0) & (y <= 12.2)
    right = (x >= 10.0) & (x <= 12.2) & (y >= 3.3) & (y <= 12.2)
    return np.where(top | right, 0.6, 0.15)


def diagonal_band() -> FloatMap:
    """A thin anti-diagonal band."""
    x, y = _centres()
    band = (np.abs(y - (13.4 - x)) / np.sqrt(2) <= 1.1) & (x >= 1.5) & (x <= 12.5)
    return np.where(band, 0.6, 0.15)


def ring_offset() -> FloatMap:
    """An annulus off the centre."""
    x, y = _centres()
    r = np.hypot(x - 5.2, y - 8.6)
    return np.where((r >= 1.7) & (r <= 3.3), 0.65, 0.15)


def graded_bump() -> FloatMap:
    """A Gaussian bump on a low base."""
    x, y = _centres()
    return 0.1 + 0.65 * np.exp(-((x - 9.3) ** 2 + (y - 5.1) ** 2) / (2 * 2.2**2))


def low_base_blob() -> FloatMap:
    """A disc on a near-zero base."""
    x, y = _centres()
    return np.where(np.hypot(x - 4.4, y - 4.9) <= 2.6, 0.45, 0.03)


def high_base_band() -> FloatMap:
    """A horizontal band on a high base."""
    _, y = _centres()
    return np.where((y >= 6.2) & (y <= 9.1), 0.9, 0.45)


def two_contrasts() -> FloatMap:
    """Two discs of different contrast."""
    x, y = _centres()
    weak = np.hypot(x - 3.5, y - 10.2) <= 2.0
    strong = np.hypot(x - 10.4, y - 4.1) <= 2.4
    return np.where(strong, 0.85, np.where(weak, 0.55, 0.15))


def two_bumps() -> FloatMap:
    """Two Gaussian bumps of different peaks."""
    x, y = _centres()
    weak = 0.38 * np.exp(-((x - 4.2) ** 2 + (y - 9.6) ** 2) / (2 * 1.8**2))
    strong = 0.68 * np.exp(-((x - 10.1) ** 2 + (y - 4.3) ** 2) / (2 * 2.0**2))
    return 0.12 + weak + strong


def ramp() -> FloatMap:
    """A linear rise along x."""
    x, _ = _centres()
    return 0.05 + 0.8 * x / 14.0


def terraces() -> FloatMap:
    """Nested plateaus."""
    x, y = _centres()
    r = np.hypot(x - 7.6, y - 6.4)
    return np.select([r <= 1.4, r <= 2.8, r <= 4.2], [0.8, 0.55, 0.35], 0.1)


#: Irregular shapes (item of the subset scan).
IRREGULAR_MAPS: dict[str, Callable[[], FloatMap]] = {
    "l_mirror": l_mirror,
    "diagonal_band": diagonal_band,
    "ring_offset": ring_offset,
}
#: Every held-out map.
HELDOUT_MAPS: dict[str, Callable[[], FloatMap]] = {
    **IRREGULAR_MAPS,
    "graded_bump": graded_bump,
    "low_base_blob": low_base_blob,
    "high_base_band": high_base_band,
    "two_contrasts": two_contrasts,
}
#: Graded held-out maps.
GRADED_MAPS: dict[str, Callable[[], FloatMap]] = {
    "two_bumps": two_bumps,
    "ramp": ramp,
    "terraces": terraces,
}


if __name__ == "__main__":
    for name, make in {**HELDOUT_MAPS, **GRADED_MAPS}.items():
        truth = make()
        sizes = [int((truth >= truth.mean() + d - 1e-12).sum()) for d in DELTAS]
        print(f"{name}: mean {truth.mean():.3f}, region cells at delta {DELTAS}: {sizes}")
        for row in truth[::-1]:
            print("   " + "".join("#" if v >= truth.mean() + 0.1 else "." for v in row))
