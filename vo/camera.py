"""Pinhole camera model (pixels, metres-free: the camera only maps rays to pixels)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics.

    Attributes:
        fx_px, fy_px: focal lengths in pixels.
        cx_px, cy_px: principal point in pixels.
        width_px, height_px: image size in pixels.
        dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3...]); empty = none.
        readout_s: rolling-shutter readout time, first row to last, s (0 = global shutter); frames are
            stamped at the middle row (:mod:`vo.rolling_shutter`).
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int = 640
    height_px: int = 480
    dist: tuple = field(default_factory=tuple)
    readout_s: float = 0.0

    def __post_init__(self):
        for key in ("fx_px", "fy_px"):
            v = getattr(self, key)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"camera {key}={v!r}: expected a positive finite focal length in pixels")
        for key in ("cx_px", "cy_px"):
            v = getattr(self, key)
            if not np.isfinite(v):
                raise ValueError(f"camera {key}={v!r}: expected a finite principal point in pixels")
        for key in ("width_px", "height_px"):
            v = getattr(self, key)
            if int(v) != v or v <= 0:
                raise ValueError(f"camera {key}={v!r}: expected a positive integer")
        if not (np.isfinite(self.readout_s) and 0.0 <= self.readout_s <= 0.2):
            raise ValueError(f"camera readout_s={self.readout_s!r}: expected a rolling-shutter readout of 0..0.2 s")
        if len(self.dist) not in (0, 4, 5, 8, 12, 14):
            raise ValueError(f"camera dist has {len(self.dist)} coefficients: expected 0, 4, 5, 8, 12 or 14")

    @classmethod
    def default(cls, width_px: int = 640, height_px: int = 480, hfov_deg: float = 65.0) -> "PinholeCamera":
        """A centred camera with the given horizontal field of view."""
        f = 0.5 * width_px / np.tan(np.radians(hfov_deg) / 2)
        return cls(f, f, (width_px - 1) / 2, (height_px - 1) / 2, width_px, height_px)

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx_px, 0, self.cx_px], [0, self.fy_px, self.cy_px], [0, 0, 1.0]])

    @property
    def dist_array(self) -> np.ndarray | None:
        return np.asarray(self.dist, float) if len(self.dist) else None

    def project(self, pts_cam: np.ndarray) -> np.ndarray:
        """Project Nx3 points in the camera frame (z forward) to Nx2 pixels (no distortion)."""
        z = pts_cam[:, 2:3]
        return np.hstack([self.fx_px * pts_cam[:, 0:1] / z + self.cx_px, self.fy_px * pts_cam[:, 1:2] / z + self.cy_px])

    def normalize(self, px: np.ndarray) -> np.ndarray:
        """Nx2 undistorted pixels -> Nx2 normalized image coordinates."""
        return np.stack([(px[:, 0] - self.cx_px) / self.fx_px, (px[:, 1] - self.cy_px) / self.fy_px], axis=1)

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same camera at another resolution (e.g. 0.5 for 320x240 from 640x480)."""
        return PinholeCamera(self.fx_px * factor, self.fy_px * factor, (self.cx_px + 0.5) * factor - 0.5,
                             (self.cy_px + 0.5) * factor - 0.5, int(round(self.width_px * factor)),
                             int(round(self.height_px * factor)), self.dist, self.readout_s)
