# SPDX-License-Identifier: MIT
"""Studio lights, surface colours and the camera's response.

Colours are linear BGR reflectances/radiances (OpenCV's channel order, so no swap before an
image is written). Two fixed lights of different colour, a warm key from the front left and a
cool fill from the front right, plus a bluish ambient: a surface's pixels then vary in
brightness *and* in chromaticity with its orientation, which is what the paper's
brightness-parameterised colour model (r̂(i) = R2·i² + R1·i) is for. The camera applies an
exposure and a gamma-like response and saturates at 255, as an 8-bit sensor does.

The room is lit by the lights as point sources (inverse-square fall-off, computed once per
camera); the performer by the same lights as directional sources seen from the middle of the
capture volume, so that per-frame shading stays cheap. There are no cast shadows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _bgr(r: float, g: float, b: float) -> tuple[float, float, float]:
    return (b, g, r)


@dataclass(frozen=True)
class Light:
    """A point light: position (m, world) and colour (linear BGR, scaled by its power in `Lighting`)."""

    position_m: tuple[float, float, float]
    bgr: tuple[float, float, float]


@dataclass(frozen=True)
class Lighting:
    """The studio's fixed lights and the camera response."""

    key: Light = Light((-2.2, 3.2, 3.0), _bgr(1.00, 0.80, 0.58))
    fill: Light = Light((3.0, 2.4, 2.3), _bgr(0.38, 0.46, 0.66))
    ambient_bgr: tuple[float, float, float] = _bgr(0.08, 0.09, 0.11)
    # Intensities in units of the sensor's full scale (linear 1.0 = 255 before the response
    # curve) times m², for the inverse-square fall-off.
    key_power: float = 20.0
    fill_power: float = 9.0
    exposure: float = 1.0
    gamma: float = 2.2
    volume_centre_m: tuple[float, float, float] = (0.0, 0.0, 1.0)

    def __post_init__(self) -> None:
        if not (self.key_power > 0 and self.fill_power >= 0 and self.exposure > 0 and self.gamma > 0):
            raise ValueError("lighting powers, exposure and gamma must be positive")

    def directional(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(2×3 unit directions towards the lights, 2×3 BGR irradiance at the volume centre, 3 ambient)."""
        c = np.asarray(self.volume_centre_m)
        dirs, cols = [], []
        for light, power in ((self.key, self.key_power), (self.fill, self.fill_power)):
            v = np.asarray(light.position_m) - c
            d2 = float(v @ v)
            dirs.append(v / np.sqrt(d2))
            cols.append(np.asarray(light.bgr) * power / d2)
        return np.array(dirs), np.array(cols), np.asarray(self.ambient_bgr)

    def response_lut(self, size: int = 4096) -> np.ndarray:
        """uint8 LUT: index = linear radiance × (size − 1) (clipped), value = 8-bit pixel."""
        x = np.linspace(0.0, 1.0, size)
        return np.clip(np.round(255.0 * (x * self.exposure).clip(0, 1) ** (1.0 / self.gamma)), 0, 255).astype(np.uint8)

    def to_pixels(self, linear_bgr: np.ndarray, lut: np.ndarray | None = None) -> np.ndarray:
        """Linear radiance (any shape ending in 3) -> uint8 pixels through the response curve."""
        lut = self.response_lut() if lut is None else lut
        idx = np.clip(linear_bgr * (len(lut) - 1), 0, len(lut) - 1).astype(np.int32)
        return lut[idx]


@dataclass(frozen=True)
class Wardrobe:
    """Linear BGR albedo of each clothing class (see `hal.sim.performer.CLOTH_NAMES`).

    Chosen as the paper asks, far apart from skin and from each other: a blue long-sleeved shirt,
    plum trousers, green socks. (Dark grey trousers were tried first: under the warm key light
    their shaded folds fell on the skin curve of eq. 1, and hidden hands latched onto them.)
    """

    skin: tuple[float, float, float] = _bgr(0.62, 0.40, 0.29)
    shirt: tuple[float, float, float] = _bgr(0.07, 0.16, 0.55)
    trousers: tuple[float, float, float] = _bgr(0.20, 0.07, 0.22)
    socks: tuple[float, float, float] = _bgr(0.10, 0.52, 0.14)
    cap: tuple[float, float, float] | None = None      # a head of its own colour (sim:// cap=on)

    def table(self) -> np.ndarray:
        """4×3 albedo in CLOTH_NAMES order."""
        return np.array([self.skin, self.shirt, self.trousers, self.socks])

    def part_albedo(self, part_cloth: tuple[int, ...]) -> np.ndarray:
        """Per body part (`part_cloth`: each part's cloth index, part 0 the head), its albedo:
        the cloth's, and the cap's for the head when the performer wears one (a close swim cap
        over the whole head, as the Pose2Sim demo's performer's, face and all: a head class of its
        own then makes the head)."""
        out = self.table()[list(part_cloth)].copy()
        if self.cap is not None:
            out[0] = self.cap
        return out


CAP = _bgr(0.04, 0.42, 0.60)       # a cyan swim cap
