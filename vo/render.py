"""Synthetic pinhole camera for textured planar scenes (numpy + OpenCV only).

Each plane is a procedurally generated, corner-rich texture mapped by one homography
(``cv2.warpPerspective``); a mip level is chosen per plane from the pixel footprint so distant
walls do not alias. Scenes with several planes are composited by per-pixel depth. Sensor noise
(Gaussian, seeded per frame), Gaussian blur and exposure gain are applied after the warp, so a
frame is a pure function of (scene, seed, pose, frame index, exposure).

World conventions used by the scene builders: z up; the hover camera looks along +x at a wall
at ``x = distance_m``. Camera poses are ``(R_wc, C_w)``: camera-to-world rotation of the OpenCV
optical frame (x right, y down, z forward) and camera centre in metres.

Example::

    cam = PinholeCamera.default()
    r = Renderer(cam, wall_scene(4.0), seed=1)
    img = r.render(R_wc, C_w, frame_index=0)
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vo.camera import PinholeCamera

SKY_GRAY = 170


@dataclass(frozen=True)
class Plane:
    """A textured plane ``X = origin + a*u_axis + b*v_axis`` (a, b in metres).

    Attributes:
        origin_m: texture (0, 0) corner in world metres.
        u_axis, v_axis: orthonormal in-plane directions (texture columns, rows).
        extent_m: (width, height) in metres, or None for an infinite, tiled plane.
        texel_m: texture resolution in metres per texel.
        texture_seed: seed of the procedural texture.
        texture_px: texture side in texels (tiled planes repeat with this period).
    """

    origin_m: tuple
    u_axis: tuple
    v_axis: tuple
    extent_m: tuple | None = None
    texel_m: float = 0.01
    texture_seed: int = 0
    texture_px: int = 2048

    def __post_init__(self):
        u, v = np.asarray(self.u_axis, float), np.asarray(self.v_axis, float)
        if abs(np.linalg.norm(u) - 1) > 1e-6 or abs(np.linalg.norm(v) - 1) > 1e-6 or abs(u @ v) > 1e-6:
            raise ValueError(f"Plane u_axis={self.u_axis}, v_axis={self.v_axis}: expected orthonormal vectors")
        if self.texel_m <= 0:
            raise ValueError(f"Plane texel_m={self.texel_m}: expected > 0")
        if self.extent_m is not None and min(self.extent_m) <= 0:
            raise ValueError(f"Plane extent_m={self.extent_m}: expected positive (width, height)")


def procedural_texture(size_px: int, seed: int, n_rects: int | None = None) -> np.ndarray:
    """Corner-rich grayscale texture: multi-scale random rectangles + fine speckle (uint8).

    Rectangle sizes are log-uniform from 3 texels to size/8 texels, so corners exist at every
    viewing distance. Deterministic in ``seed``.
    """
    rng = np.random.default_rng(seed)
    n_rects = n_rects or int(size_px * size_px / 700)
    tex = np.full((size_px, size_px), 128, np.uint8)
    sizes = np.exp(rng.uniform(np.log(3), np.log(size_px / 8), size=(n_rects, 2)))
    # larger rectangles first so small detail stays on top
    order = np.argsort(-sizes.prod(axis=1))
    x0 = rng.integers(0, size_px, n_rects)
    y0 = rng.integers(0, size_px, n_rects)
    vals = rng.integers(10, 246, n_rects)
    for i in order:
        x1 = int(x0[i] + sizes[i, 0])
        y1 = int(y0[i] + sizes[i, 1])
        cv2.rectangle(tex, (int(x0[i]), int(y0[i])), (min(x1, size_px - 1), min(y1, size_px - 1)), int(vals[i]), -1)
    speckle = rng.normal(0, 12, tex.shape)
    tex = np.clip(tex + speckle, 0, 255).astype(np.uint8)
    return cv2.GaussianBlur(tex, (0, 0), 0.7)


def _mip_chain(tex: np.ndarray, levels: int = 7) -> list:
    chain = [tex]
    for _ in range(levels):
        if min(chain[-1].shape) < 16:
            break
        chain.append(cv2.pyrDown(chain[-1]))
    return chain


@dataclass(frozen=True)
class Scene:
    """A set of planes; ``max_depth_m`` beyond which pixels show the flat sky."""

    planes: tuple
    max_depth_m: float = 200.0


def wall_scene(distance_m: float, with_object: bool = False, seed: int = 0, object_distance_m: float | None = None) -> Scene:
    """A tiled textured wall at ``x = distance_m`` (camera near the origin looking along +x).

    With ``with_object`` a 1.0 x 0.8 m textured board stands at ``object_distance_m`` (default
    half the wall distance), slightly right of the optical axis (the paper's Fig. 10).
    """
    if not distance_m > 0:
        raise ValueError(f"wall_scene distance_m={distance_m}: expected > 0")
    planes = [Plane((distance_m, 7.31, 5.17), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0), None, 0.01, seed)]
    if with_object:
        d_obj = object_distance_m if object_distance_m is not None else 0.5 * distance_m
        planes.append(Plane((d_obj, 0.1, 0.4), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0), (1.0, 0.8), 0.005, seed + 1, 256))
    return Scene(tuple(planes))


def corridor_scene(half_width_m: float = 6.0, camera_height_m: float = 1.7, wall_height_m: float = 8.0, seed: int = 0) -> Scene:
    """A straight road-like corridor along +x: textured ground at z=-height, walls at y=±half_width.

    For KITTI-style driving tests (dominant forward motion).
    """
    h = camera_height_m
    planes = (
        Plane((0.0, half_width_m, -h), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0), None, 0.02, seed),          # ground
        Plane((0.0, half_width_m, wall_height_m - h), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0), None, 0.02, seed + 1),   # left
        Plane((0.0, -half_width_m, wall_height_m - h), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0), None, 0.02, seed + 2),  # right
    )
    return Scene(planes, max_depth_m=120.0)


class Renderer:
    """Renders ``scene`` through ``camera``. Deterministic given ``seed`` and the frame index.

    Args:
        camera: pinhole intrinsics (distortion is not rendered).
        scene: planes to draw.
        seed: seed of the sensor noise (textures use the planes' ``texture_seed``).
        noise_sigma: Gaussian sensor noise, gray levels (1-sigma).
        blur_sigma_px: Gaussian blur after the warp, pixels (0 = none).
    """

    def __init__(self, camera: PinholeCamera, scene: Scene, seed: int = 0, noise_sigma: float = 2.0, blur_sigma_px: float = 0.0):
        if noise_sigma < 0 or blur_sigma_px < 0:
            raise ValueError(f"Renderer noise_sigma={noise_sigma}, blur_sigma_px={blur_sigma_px}: expected >= 0")
        self.camera, self.scene, self.seed = camera, scene, int(seed)
        self.noise_sigma, self.blur_sigma_px = float(noise_sigma), float(blur_sigma_px)
        self._mips = [_mip_chain(procedural_texture(p.texture_px, p.texture_seed)) for p in scene.planes]
        self._Kinv = np.linalg.inv(camera.K)
        w, h = camera.width_px, camera.height_px
        self._size = (w, h)
        if len(scene.planes) > 1 or scene.planes[0].extent_m is not None:
            u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
            self._rays = np.stack([(u - camera.cx_px) / camera.fx_px, (v - camera.cy_px) / camera.fy_px], 0)
        else:
            self._rays = None
        self._noise = np.empty((h, w), np.float32)

    def _plane_homography(self, p: Plane, level: int, R_wc, C_w) -> np.ndarray:
        s = p.texel_m * (2 ** level)
        R_cw = R_wc.T
        M = np.column_stack([s * np.asarray(p.u_axis), s * np.asarray(p.v_axis), np.asarray(p.origin_m) - C_w])
        return self.camera.K @ R_cw @ M

    def _mip_level(self, p: Plane, R_wc, C_w, n_levels: int) -> int:
        n = np.cross(p.u_axis, p.v_axis)
        ray = R_wc[:, 2]
        den = n @ ray
        dist = abs(n @ (np.asarray(p.origin_m) - C_w))
        if abs(den) < 1e-3:
            depth = self.scene.max_depth_m / 4
        else:
            depth = min(dist / abs(den), self.scene.max_depth_m / 4)
        footprint_m = depth / self.camera.fx_px / max(abs(den), 0.3)
        level = int(np.floor(np.log2(max(footprint_m / p.texel_m, 1e-9)) + 0.3))
        return int(np.clip(level, 0, n_levels - 1))

    def _warp_level(self, i: int, L: int, R_wc, C_w):
        p = self.scene.planes[i]
        H = self._plane_homography(p, L, R_wc, C_w)  # texture (level L) -> image
        border = cv2.BORDER_WRAP if p.extent_m is None else cv2.BORDER_CONSTANT
        img = cv2.warpPerspective(self._mips[i][L], np.linalg.inv(H), self._size,
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=border)
        return img, H

    def _warp_plane(self, i: int, R_wc, C_w):
        L = self._mip_level(self.scene.planes[i], R_wc, C_w, len(self._mips[i]))
        img, H = self._warp_level(i, L, R_wc, C_w)
        return img, H, L

    def _depth(self, p: Plane, R_wc, C_w) -> np.ndarray:
        """Per-pixel depth (camera z, metres; inf behind the camera) and |cos| of the incidence angle."""
        n = np.cross(p.u_axis, p.v_axis)
        nc = R_wc.T @ n  # normal in camera frame
        num = float(n @ (np.asarray(p.origin_m) - C_w))
        den = nc[0] * self._rays[0] + nc[1] * self._rays[1] + nc[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = num / den
        z[~(z > 0)] = np.inf
        cos_inc = np.abs(den) / np.sqrt(self._rays[0] ** 2 + self._rays[1] ** 2 + 1)
        return z, cos_inc

    def render_clean(self, R_wc: np.ndarray, C_w: np.ndarray) -> np.ndarray:
        """Noise-free uint8 image of the scene from pose (R_wc, C_w)."""
        R_wc = np.asarray(R_wc, float)
        C_w = np.asarray(C_w, float)
        if self._rays is None:
            return self._warp_plane(0, R_wc, C_w)[0]
        best = np.full(self._size[::-1], self.scene.max_depth_m, np.float32)
        out = np.full(self._size[::-1], SKY_GRAY, np.uint8)
        fx = self.camera.fx_px
        for i, p in enumerate(self.scene.planes):
            z, cos_inc = self._depth(p, R_wc, C_w)
            m = z < best
            if not m.any():
                continue
            # per-pixel mip level from the pixel footprint on the plane (metres)
            n_levels = len(self._mips[i])
            with np.errstate(divide="ignore", invalid="ignore"):
                foot = z / (fx * np.maximum(cos_inc, 0.05) * p.texel_m)
            lev = np.clip(np.floor(np.log2(np.maximum(foot, 1e-6)) + 0.3), 0, n_levels - 1).astype(np.int8)
            for L in np.unique(lev[m]):
                img, H = self._warp_level(i, int(L), R_wc, C_w)
                mL = m & (lev == L)
                if p.extent_m is not None:
                    mL &= self._inside(H, np.array(p.extent_m) / (p.texel_m * 2 ** int(L)))
                out[mL] = img[mL]
                best[mL] = z[mL]
        return out

    def _inside(self, H: np.ndarray, ext: np.ndarray) -> np.ndarray:
        Hinv = np.linalg.inv(H)
        uu = self._rays[0] * self.camera.fx_px + self.camera.cx_px
        vv = self._rays[1] * self.camera.fy_px + self.camera.cy_px
        w = Hinv[2, 0] * uu + Hinv[2, 1] * vv + Hinv[2, 2]
        a = (Hinv[0, 0] * uu + Hinv[0, 1] * vv + Hinv[0, 2]) / w
        b = (Hinv[1, 0] * uu + Hinv[1, 1] * vv + Hinv[1, 2]) / w
        return (a >= 0) & (a < ext[0]) & (b >= 0) & (b < ext[1])

    def render(self, R_wc: np.ndarray, C_w: np.ndarray, frame_index: int = 0, exposure_gain: float = 1.0) -> np.ndarray:
        """uint8 image with exposure gain, blur and seeded sensor noise.

        Args:
            R_wc: 3x3 camera-to-world rotation (optical frame).
            C_w: camera centre, metres.
            frame_index: selects the noise realization (same index -> same noise).
            exposure_gain: multiplicative brightness (1 = nominal).
        """
        img = self.render_clean(R_wc, C_w)
        if self.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma_px)
        if self.noise_sigma == 0 and exposure_gain == 1.0:
            return img
        f = img.astype(np.float32)
        if exposure_gain != 1.0:
            f *= np.float32(exposure_gain)
        if self.noise_sigma > 0:
            cv2.setRNGSeed((self.seed * 1_000_003 + int(frame_index) * 7919) & 0x7FFFFFFF)
            cv2.randn(self._noise, 0.0, self.noise_sigma)
            f += self._noise
        return np.clip(f, 0, 255).astype(np.uint8)
