"""Monocular visual odometry with one consistent (unknown) scale, a synthetic camera, and
evaluation / noise-calibration tools for the diffscale study.

numpy + OpenCV + scipy only (no JAX, no MuJoCo). Data flow::

    render.py (synthetic camera) -> frontend.py (corners, KLT) -> initializer.py (two-view,
    homography vs essential) -> odometry.py (map + PnP tracking + keyframes) -> refine.py
    (windowed bundle adjustment) -> velocity.py (causal velocity) -> metrics.py / evaluate.py
    / benchmark.py / noise_fit.py

The VO never reads ground truth. ``MonocularVO.rescale_map(factor)`` exists for the
software-in-the-loop simulator only (it lets the simulator pick the world-to-VO scale λ).
"""
from vo.camera import PinholeCamera
from vo.config import VOConfig
from vo.odometry import MonocularVO, VOEstimate, TrackingState

__all__ = ["PinholeCamera", "VOConfig", "MonocularVO", "VOEstimate", "TrackingState"]
