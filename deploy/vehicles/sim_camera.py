"""Simulated forward camera for SITL: the ``vo`` synthetic renderer looking at a textured wall.

The camera sits at the body centre (no lever arm), looking along the body x axis
(``vo.config.R_BODY_CAM_FORWARD``); the wall is the plane ``x = scene_distance_m`` of
:func:`vo.render.wall_scene`. Frames are rendered from the *true* simulated pose; the ground-truth
camera centres are kept (by frame time) so the VO adapter can set the SITL scale λ and the summary
can measure the realized λ. Faults: :meth:`blackout` renders a featureless frame (lens covered /
lights out) between two times, which makes the real VO lose tracking.
"""
from __future__ import annotations

import numpy as np

from vo.camera import PinholeCamera
from vo.config import R_BODY_CAM_FORWARD
from vo.render import Renderer, wall_scene


class SimCamera:
    """Renders ``width_px`` x ``height_px`` gray frames of a wall at ``scene_distance_m`` (metres).

    Args:
        scene_distance_m: distance from the start position to the wall, m (2-6 m in the paper).
        width_px, height_px: image size; 320x240 keeps the SITL faster than real time on a CPU.
        hfov_deg: horizontal field of view, degrees.
        seed: sensor-noise seed; texture_seed: wall texture.
    """

    def __init__(self, scene_distance_m: float, *, width_px: int = 320, height_px: int = 240, hfov_deg: float = 65.0,
                 seed: int = 0, texture_seed: int = 0, noise_sigma: float = 2.0):
        if not scene_distance_m > 0.5:
            raise ValueError(f"scene_distance_m = {scene_distance_m!r}: expected > 0.5 m")
        self.scene_distance_m = float(scene_distance_m)
        self.camera = PinholeCamera.default(width_px, height_px, hfov_deg)
        self.renderer = Renderer(self.camera, wall_scene(scene_distance_m, seed=texture_seed), seed=seed,
                                 noise_sigma=noise_sigma)
        self.truth_t: list[float] = []
        self.truth_c: list[np.ndarray] = []
        self._blackouts: list[tuple] = []
        self.frame_index = 0

    def blackout(self, t0_s: float, t1_s: float) -> None:
        """Render featureless frames for ``t0_s <= t < t1_s`` (VO loses tracking)."""
        self._blackouts.append((float(t0_s), float(t1_s)))

    def render(self, t_s: float, R_wb: np.ndarray, pos_w: np.ndarray) -> np.ndarray:
        """One uint8 frame at time ``t_s`` from the body pose (rotation body->world, position m)."""
        R_wc = np.asarray(R_wb) @ R_BODY_CAM_FORWARD
        C = np.asarray(pos_w, float).copy()
        self.truth_t.append(float(t_s))
        self.truth_c.append(C)
        i = self.frame_index
        self.frame_index += 1
        if any(a <= t_s < b for a, b in self._blackouts):
            return np.full((self.camera.height_px, self.camera.width_px), 20, np.uint8)
        return self.renderer.render(R_wc, C, frame_index=i)

    def true_center(self, t_s: float) -> np.ndarray:
        """Ground-truth camera centre (m) of the frame rendered at ``t_s`` (nearest frame)."""
        if not self.truth_t:
            raise LookupError("no frame rendered yet")
        i = int(np.argmin(np.abs(np.asarray(self.truth_t) - t_s)))
        return self.truth_c[i]
