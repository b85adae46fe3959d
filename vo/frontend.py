"""Feature front end: exposure normalization, corner detection, pyramidal KLT tracking."""
from __future__ import annotations

import cv2
import numpy as np

_LK_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.02)


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 grayscale from a gray or BGR(A) image; raises ValueError for anything else."""
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    if img.ndim != 2:
        raise ValueError(f"image has shape {img.shape}: expected HxW gray or HxWx3 BGR")
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def normalize_exposure(gray: np.ndarray, target_mean: float = 128.0) -> np.ndarray:
    """Scale brightness so the image mean is ``target_mean`` (undoes global exposure gain for KLT)."""
    m = float(gray.mean())
    if m < 1.0:
        return gray
    return cv2.convertScaleAbs(gray, alpha=target_mean / m)


def build_pyramid(gray: np.ndarray, window_px: int, levels: int):
    """Image handed to KLT. OpenCV 5's Python binding of ``calcOpticalFlowPyrLK`` does not accept
    precomputed pyramids, so this returns the image itself (the hook stays for other builds)."""
    return gray


SUBPIXEL_MODES = ("dither", "none")
_R2 = np.array([0.7548776662466927, 0.5698402909980532])   # the plastic-number (R2) low-discrepancy sequence


def detect_corners(gray: np.ndarray, max_count: int, quality: float, min_distance_px: float,
                   existing_px: np.ndarray | None = None, border_px: int = 8,
                   subpixel: str = "none") -> np.ndarray:
    """Shi-Tomasi corners (Nx2 float32 px) away from the image border and from ``existing_px``.

    ``subpixel`` decides where the returned points sit against the pixel grid, which KLT needs to read
    small motion at unit gain. ``goodFeaturesToTrack`` returns integer pixels, and KLT's bilinear
    interpolation has a sub-pixel bias that is periodic in a track's offset from the grid (zero at 0 and
    1/2 px, slope about ω/sin ω − 1 at 0 for image content of ω rad/px). Tracks anchored at integer pixels
    all share that phase, so a motion well below a pixel since the anchor's keyframe reads 10–25 % large
    at the SITL's walls, and the gain wanders with the drift since the keyframe (0.9–1.2). Anchors whose
    phases are spread uniformly average the bias out (docs/sitl/velocity_mode.md, "KLT phase" section).
    "dither": each corner moved by a fixed low-discrepancy (R2) offset in [-1/2, 1/2)² px: uniform
    phases whatever the scene, the patch still holds the corner (the KLT window is ~21 px);
    "none": the integer pixels (the behaviour before 2026-12-15). ``cornerSubPix`` does not do it here:
    on the SITL's speckled texture it leaves 20–50 % of the corners on the grid and moves 30–60 % by
    more than 1.5 px.
    """
    if subpixel not in SUBPIXEL_MODES:
        raise ValueError(f"subpixel = {subpixel!r}: expected one of {SUBPIXEL_MODES}")
    if max_count <= 0:
        return np.zeros((0, 2), np.float32)
    h, w = gray.shape
    mask = np.zeros((h, w), np.uint8)
    mask[border_px:h - border_px, border_px:w - border_px] = 255
    if existing_px is not None:
        r = int(min_distance_px)
        for x, y in np.asarray(existing_px, int):
            cv2.circle(mask, (int(x), int(y)), r, 0, -1)
    pts = cv2.goodFeaturesToTrack(gray, int(max_count), quality, min_distance_px, mask=mask, blockSize=5)
    if pts is None:
        return np.zeros((0, 2), np.float32)
    pts = pts.reshape(-1, 2).astype(np.float32)
    if subpixel == "dither":
        k = np.arange(1, len(pts) + 1)[:, None]
        pts = (pts + (k * _R2) % 1.0 - 0.5).astype(np.float32)
    return pts


def track_klt(pyr_prev, pyr_next, pts_prev: np.ndarray, guess: np.ndarray | None, window_px: int,
              levels: int, shape: tuple, fb_max_px: float = 0.0):
    """Track Nx2 points from ``pyr_prev`` to ``pyr_next``.

    Args:
        guess: Nx2 initial positions in the next image (or None = previous positions).
        fb_max_px: forward-backward check threshold in pixels (<= 0 disables it).
    Returns:
        (pts_next Nx2 float32, ok N bool): ok is False for failed, off-image or inconsistent tracks.
    """
    n = len(pts_prev)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    p0 = np.ascontiguousarray(pts_prev, np.float32).reshape(-1, 1, 2)
    flags = 0
    p1 = None
    if guess is not None:
        p1 = np.ascontiguousarray(guess, np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, _ = cv2.calcOpticalFlowPyrLK(pyr_prev, pyr_next, p0, p1, winSize=(window_px, window_px),
                                         maxLevel=levels, criteria=_LK_CRITERIA, flags=flags)
    p1 = p1.reshape(-1, 2)
    ok = st.ravel().astype(bool)
    h, w = shape
    ok &= (p1[:, 0] >= 2) & (p1[:, 0] < w - 3) & (p1[:, 1] >= 2) & (p1[:, 1] < h - 3)
    if fb_max_px > 0 and ok.any():
        pb, stb, _ = cv2.calcOpticalFlowPyrLK(pyr_next, pyr_prev, p1.reshape(-1, 1, 2).copy(), p0.copy(),
                                              winSize=(window_px, window_px), maxLevel=levels,
                                              criteria=_LK_CRITERIA, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        ok &= stb.ravel().astype(bool) & (np.linalg.norm(pb.reshape(-1, 2) - pts_prev, axis=1) < fb_max_px)
    return p1.astype(np.float32), ok
