"""Terrains added to the robot's spec: flat ground, rough ground (a seeded heightfield), a slope.

The ground geoms collide with the robot's collision geoms (they have ``conaffinity`` 1, the
robot's geoms ``contype`` 1 and ``conaffinity`` 0, so the robot does not collide with itself).
``height`` gives the ground height under a point, for footholds and the reference height.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np


@dataclasses.dataclass(frozen=True)
class TerrainConfig:
    """Attributes:
      kind: 'flat', 'rough' or 'slope'.
      friction: sliding friction coefficient of the ground.
      roughness: peak-to-peak height of the rough heightfield [m].
      rough_cell: heightfield cell size [m].
      slope: inclination of the slope about the y axis (uphill along +x) [rad].
      seed: seed of the rough heightfield.
    """

    kind: str = "flat"
    friction: float = 0.8
    roughness: float = 0.04
    rough_cell: float = 0.1
    slope: float = 0.1
    seed: int = 0

    def __post_init__(self):
        if self.kind not in ("flat", "rough", "slope"):
            raise ValueError(f"terrain kind must be 'flat', 'rough' or 'slope', got {self.kind!r}")


class Terrain:
    """A terrain: adds its geoms to a spec and answers ground-height queries."""

    HALF_SIZE = 20.0          # m, extent of the ground in x and y

    def __init__(self, config: TerrainConfig):
        self.config = config
        self._heights = None
        if config.kind == "rough":
            cells = int(2 * self.HALF_SIZE / config.rough_cell) + 1
            rng = np.random.default_rng(config.seed)
            noise = rng.uniform(0.0, 1.0, size=(cells, cells))
            # Smooth bumps: average over neighbours so steps are gentle, then normalise to [0, 1].
            kernel = np.ones((3, 3)) / 9.0
            padded = np.pad(noise, 1, mode="edge")
            smooth = sum(padded[i:i + cells, j:j + cells] * kernel[i, j]
                         for i in range(3) for j in range(3))
            smooth = (smooth - smooth.min()) / max(smooth.max() - smooth.min(), 1e-9)
            center = slice(cells // 2 - 5, cells // 2 + 6)
            smooth[center, center] = smooth[center, center].mean()   # a flat start patch
            self._heights = smooth

    def add_to(self, spec: mujoco.MjSpec) -> None:
        """Adds the ground (and a light) to the world of ``spec``."""
        c = self.config
        light = spec.worldbody.add_light()
        light.pos = [0, 0, 4]
        light.dir = [0, 0, -1]
        geom = spec.worldbody.add_geom()
        geom.name = "ground"
        geom.contype, geom.conaffinity = 0, 1
        geom.friction = [c.friction, 0.005, 0.0001]
        texture = spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D,
                                   builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER, width=256,
                                   height=256, rgb1=[0.45, 0.5, 0.55], rgb2=[0.6, 0.65, 0.7])
        material = spec.add_material(name="grid", texrepeat=[20, 20])
        material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = texture.name
        geom.material = material.name
        if c.kind == "rough":
            field = spec.add_hfield()
            field.name = "rough"
            rows, cols = self._heights.shape
            field.nrow, field.ncol = rows, cols
            field.size = [self.HALF_SIZE, self.HALF_SIZE, c.roughness, 0.1]
            field.userdata = self._heights.reshape(-1).tolist()
            geom.type = mujoco.mjtGeom.mjGEOM_HFIELD
            geom.hfieldname = "rough"
        else:
            geom.type = mujoco.mjtGeom.mjGEOM_PLANE
            geom.size = [self.HALF_SIZE, self.HALF_SIZE, 0.05]
            if c.kind == "slope":
                half = -0.5 * c.slope                     # uphill along +x
                geom.quat = [np.cos(half), 0.0, np.sin(half), 0.0]

    def height(self, x, y, xp=np):
        """Ground height [m] at (x, y); ``xp`` is ``numpy`` (floats in, a float out) or
        ``jax.numpy`` (traced arrays, for the MJX loop)."""
        c = self.config
        if c.kind == "slope":
            value = np.tan(c.slope) * x
        elif c.kind == "rough":
            h = self._heights if xp is np else xp.asarray(self._heights, xp.float32)
            rows, cols = h.shape
            u = (x + self.HALF_SIZE) / (2 * self.HALF_SIZE) * (cols - 1)
            v = (y + self.HALF_SIZE) / (2 * self.HALF_SIZE) * (rows - 1)
            u, v = xp.clip(u, 0, cols - 1.001), xp.clip(v, 0, rows - 1.001)
            i, j = xp.floor(v).astype(np.int32), xp.floor(u).astype(np.int32)
            a, b = v - i, u - j
            value = ((1 - a) * (1 - b) * h[i, j] + (1 - a) * b * h[i, j + 1]
                     + a * (1 - b) * h[i + 1, j] + a * b * h[i + 1, j + 1]) * c.roughness
        else:
            value = 0.0 * x
        return float(value) if xp is np else xp.asarray(value, xp.float32)
