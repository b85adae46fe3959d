"""Simulated forward camera for SITL: the ``vo`` synthetic renderer looking at a textured wall.

The camera sits at the body centre (no lever arm), looking along the body x axis
(``vo.config.R_BODY_CAM_FORWARD``); the wall is the plane ``x = scene_distance_m`` of
:func:`vo.render.wall_scene`. Frames are rendered from the *true* simulated pose; the ground-truth
camera centres are kept (by capture time) so the VO adapter can set the SITL scale λ and the summary
can measure the realized λ. Faults: :meth:`blackout` renders a featureless frame (lens covered /
lights out) between two times, which makes the real VO lose tracking.

Timing (:meth:`SimCamera.poll`): frame ``k`` is captured at ``k / camera_fps`` (plus the optional
Gaussian frame-time jitter of :class:`~deploy.vehicles.realism.RealismConfig`) from the pose at
that instant (:class:`PoseHistory`: the nearest physics substep) and reaches the companion
``camera_latency_s`` later. A poll returns the newest frame that has arrived since the last poll, or None;
frames that arrived and were overtaken before a poll are dropped, as a companion reading the newest
frame does. With the realism camera effects on, a frame averages renders across the exposure
(motion blur) and reads its rows out over the rolling-shutter time in bands rendered at their own
times; the stamp is the middle of the exposure of the middle row.
"""
from __future__ import annotations

import dataclasses
import logging
from typing import Callable, NamedTuple

import numpy as np

from vo.camera import PinholeCamera
from vo.config import R_BODY_CAM_FORWARD
from vo.render import Renderer, wall_scene

from deploy.vehicles.simquad import PoseHistory

_EPS_S = 1e-6
log = logging.getLogger(__name__)


class Frame(NamedTuple):
    """A delivered camera frame: the image, its capture time (s, vehicle clock) and the body->world
    attitude at capture (None for a real camera: the flight loop looks it up from its attitude buffer)."""
    image: np.ndarray
    capture_t_s: float
    R_wb: np.ndarray | None


class SimCamera:
    """Renders ``width_px`` x ``height_px`` gray frames of a wall at ``scene_distance_m`` (metres).

    Args:
        scene_distance_m: distance from the start position to the wall, m (2-6 m in the paper).
        width_px, height_px: image size; 320x240 keeps the SITL faster than real time on a CPU.
        hfov_deg: horizontal field of view, degrees.
        seed: sensor-noise (and frame-jitter) seed; texture_seed: wall texture.
        camera_fps: frame rate, frames/s (captures at ``k / camera_fps``).
        camera_latency_s: capture-to-companion latency, s.
        realism: a :class:`~deploy.vehicles.realism.RealismConfig` (its camera effects: exposure blur,
            rolling shutter, frame-time jitter) or None (all off).
    """

    def __init__(self, scene_distance_m: float, *, width_px: int = 320, height_px: int = 240, hfov_deg: float = 65.0,
                 seed: int = 0, texture_seed: int = 0, noise_sigma: float = 2.0, camera_fps: float = 30.0,
                 camera_latency_s: float = 0.050, realism=None):
        if not scene_distance_m > 0.5:
            raise ValueError(f"scene_distance_m = {scene_distance_m!r}: expected > 0.5 m")
        if not (isinstance(camera_fps, (int, float)) and 1.0 <= camera_fps <= 1000.0):
            raise ValueError(f"camera_fps = {camera_fps!r}: expected 1..1000 frames/s")
        if not (isinstance(camera_latency_s, (int, float)) and 0.0 <= camera_latency_s <= 0.5):
            raise ValueError(f"camera_latency_s = {camera_latency_s!r}: expected 0..0.5 s")
        self.scene_distance_m = float(scene_distance_m)
        self.camera_fps = float(camera_fps)
        self.camera_latency_s = float(camera_latency_s)
        self.realism = realism
        self.camera = PinholeCamera.default(width_px, height_px, hfov_deg)
        if realism is not None and realism.rolling_shutter and realism.rolling_shutter_readout_s > 0:
            # the camera's calibration as an operator would give it: its readout time (the VO compensates)
            self.camera = dataclasses.replace(self.camera, readout_s=float(realism.rolling_shutter_readout_s))
        self.noise_sigma = float(noise_sigma)
        self.renderer = Renderer(self.camera, wall_scene(scene_distance_m, seed=texture_seed), seed=seed,
                                 noise_sigma=noise_sigma)
        self.truth_t: list[float] = []
        self.truth_c: list[np.ndarray] = []
        self._blackouts: list[tuple] = []
        self.frame_index = 0
        self._seed = int(seed)
        self._jitter_rng = np.random.default_rng([int(seed), 7])
        self._next_k = 0
        self._next_capture = self._capture_time(0)
        if realism is not None:
            late = ((realism.rolling_shutter_readout_s if realism.rolling_shutter else 0.0)
                    + (realism.exposure_s if realism.motion_blur else 0.0)) / 2
            if self.camera_latency_s < late:
                log.warning("camera_latency_s = %g s is shorter than half the readout + exposure (%g s): the last "
                            "rows of a frame would be read after it arrived; they see the newest pose instead",
                            self.camera_latency_s, late)

    # ------------------------------------------------------------------ timing
    def _capture_time(self, k: int) -> float:
        t = k / self.camera_fps
        j = self.realism.frame_jitter_sigma_s if (self.realism is not None and self.realism.frame_jitter) else 0.0
        if j > 0 and k > 0:
            t += float(np.clip(self._jitter_rng.normal(0.0, j), -0.4 / self.camera_fps, 0.4 / self.camera_fps))
        return t

    def poll(self, t_now_s: float, pose_at: Callable[[float], tuple]) -> Frame | None:
        """The newest frame that reached the companion by ``t_now_s`` and was not delivered yet, or None.

        ``pose_at(t) -> (R_wb, pos_m)``: the true body pose at time ``t`` (the vehicle's pose history).
        """
        k, t_cap = None, None
        while self._next_capture + self.camera_latency_s <= t_now_s + _EPS_S:
            k, t_cap = self._next_k, self._next_capture
            self._next_k += 1
            self._next_capture = self._capture_time(self._next_k)
        if k is None:
            return None
        R_wb, pos = pose_at(t_cap)
        return Frame(self._render_at(t_cap, R_wb, pos, pose_at), t_cap, np.array(R_wb, float))

    # ------------------------------------------------------------------ rendering
    def blackout(self, t0_s: float, t1_s: float) -> None:
        """Render featureless frames for ``t0_s <= t < t1_s`` (VO loses tracking)."""
        self._blackouts.append((float(t0_s), float(t1_s)))

    def _render_at(self, t_s: float, R_wb, pos_w, pose_at) -> np.ndarray:
        re = self.realism
        blur = re is not None and re.motion_blur and re.exposure_s > 0 and re.blur_samples > 1
        shutter = re is not None and re.rolling_shutter and re.rolling_shutter_readout_s > 0
        if not (blur or shutter):
            return self.render(t_s, R_wb, pos_w)
        self._record_truth(t_s, pos_w)
        i = self.frame_index
        self.frame_index += 1
        h, w = self.camera.height_px, self.camera.width_px
        if any(a <= t_s < b for a, b in self._blackouts):
            return np.full((h, w), 20, np.uint8)
        bands = re.rolling_shutter_bands if shutter else 1
        readout = re.rolling_shutter_readout_s if shutter else 0.0
        n_blur = re.blur_samples if blur else 1
        exposure = re.exposure_s if blur else 0.0
        edges = np.linspace(0, h, bands + 1).round().astype(int)
        acc = np.zeros((h, w), np.float32)
        for b in range(bands):
            r0, r1 = edges[b], edges[b + 1]
            t_row = t_s + readout * ((r0 + r1) / (2.0 * h) - 0.5)          # the band's mid-row readout time
            for j in range(n_blur):
                t_j = t_row + exposure * ((j + 0.5) / n_blur - 0.5)
                Rb, Cb = pose_at(t_j)
                acc[r0:r1] += self._render_rows(np.asarray(Rb) @ R_BODY_CAM_FORWARD, np.asarray(Cb, float), r0, r1)
        acc *= np.float32(1.0 / n_blur)
        if self.noise_sigma > 0:            # seeded per frame, as vo.render's sensor noise
            import cv2
            cv2.setRNGSeed((self._seed * 1_000_003 + i * 7919) & 0x7FFFFFFF)
            noise = np.empty_like(acc)
            cv2.randn(noise, 0.0, self.noise_sigma)
            acc += noise
        acc += np.float32(0.5)
        return np.clip(acc, 0, 255).astype(np.uint8)

    def _render_rows(self, R_wc, C_w, r0: int, r1: int) -> np.ndarray:
        """Rows ``r0:r1`` of the noise-free render from (R_wc, C_w). The wall scene is one infinite plane:
        warp only those rows (the same homography and mip level as ``vo.render.Renderer.render_clean``,
        offset by ``r0``), else render the whole image and cut."""
        r = self.renderer
        if r._rays is not None or len(r.scene.planes) != 1:
            return r.render_clean(R_wc, C_w)[r0:r1]
        import cv2
        p = r.scene.planes[0]
        L = r._mip_level(p, R_wc, C_w, len(r._mips[0]))
        H = r._plane_homography(p, L, R_wc, C_w)
        M = np.linalg.inv(H) @ np.array([[1.0, 0.0, 0.0], [0.0, 1.0, float(r0)], [0.0, 0.0, 1.0]])
        return cv2.warpPerspective(r._mips[0][L], M, (self.camera.width_px, r1 - r0),
                                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_WRAP)

    def row_capture_times(self, capture_t_s: float) -> np.ndarray:
        """Readout time of every image row (s) of a frame stamped ``capture_t_s`` (rolling shutter bands)."""
        h = self.camera.height_px
        re = self.realism
        if re is None or not re.rolling_shutter or re.rolling_shutter_readout_s <= 0:
            return np.full(h, float(capture_t_s))
        edges = np.linspace(0, h, re.rolling_shutter_bands + 1).round().astype(int)
        out = np.empty(h)
        for b in range(re.rolling_shutter_bands):
            r0, r1 = edges[b], edges[b + 1]
            out[r0:r1] = capture_t_s + re.rolling_shutter_readout_s * ((r0 + r1) / (2.0 * h) - 0.5)
        return out

    def _record_truth(self, t_s: float, pos_w) -> None:
        self.truth_t.append(float(t_s))
        self.truth_c.append(np.asarray(pos_w, float).copy())

    def render(self, t_s: float, R_wb: np.ndarray, pos_w: np.ndarray) -> np.ndarray:
        """One uint8 frame at time ``t_s`` from the body pose (rotation body->world, position m), no effects."""
        R_wc = np.asarray(R_wb) @ R_BODY_CAM_FORWARD
        C = np.asarray(pos_w, float).copy()
        self._record_truth(t_s, C)
        i = self.frame_index
        self.frame_index += 1
        if any(a <= t_s < b for a, b in self._blackouts):
            return np.full((self.camera.height_px, self.camera.width_px), 20, np.uint8)
        return self.renderer.render(R_wc, C, frame_index=i)

    def true_center(self, t_s: float) -> np.ndarray:
        """Ground-truth camera centre (m) of the frame captured at ``t_s`` (nearest frame)."""
        if not self.truth_t:
            raise LookupError("no frame rendered yet")
        if self.truth_t[-1] == t_s:                 # the newest frame (the flight loop's held sample)
            return self.truth_c[-1]
        i = int(np.argmin(np.abs(np.asarray(self.truth_t) - t_s)))
        return self.truth_c[i]


class StatePoseSource:
    """Frame source for a :class:`SimCamera` fed by vehicle states (``--camera sim`` on a MAVLink vehicle):
    keeps a :class:`PoseHistory` of the states' true poses (one per tick) and polls the camera.
    ``callable(VehicleState) -> Frame | None``."""

    def __init__(self, camera: SimCamera):
        self.camera = camera
        self.history = PoseHistory()

    def __call__(self, st) -> Frame | None:
        if st.true_R_wb is None or st.true_pos_m is None:
            return None
        self.history.record(st.t_s, st.true_R_wb, st.true_pos_m)
        return self.camera.poll(st.t_s, self.history.at)
