"""The one place where ``deploy`` talks to the ``vo`` package.

:class:`VOAdapter` wraps :class:`vo.odometry.MonocularVO`: it feeds frames with the autopilot's
attitude (so the VO output frame is world-aligned: z up), turns each ``VOEstimate`` into a
:class:`VOSample` for the runtime and the safety monitor, and — in software-in-the-loop only — sets
the world/VO scale ``λ`` right after each initialization from the ground-truth baseline of the two
initialization frames (``MonocularVO.set_scale_lambda``). The VO itself never reads ground truth.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

log = logging.getLogger(__name__)


@dataclass
class VOSample:
    """One frame's VO output in VO units (world-aligned axes, origin = first camera centre of the map).

    ``ok`` is False while initializing or lost (``pos``/``vel`` are NaN then). ``map_id`` changes at
    every (re-)initialization: a new map has a new, unrelated scale.
    """
    t_s: float
    ok: bool
    pos: np.ndarray
    vel: np.ndarray
    state: str
    map_id: int
    n_tracked: int
    n_map_points: int
    events: list = field(default_factory=list)


#: the flight VO's settings over ``VOConfig``'s defaults (a dict config given to :class:`VOAdapter` overrides them):
#: hovering at the edge of stability the oscillation is millimetres at metres, far below a pixel since the
#: keyframe, where integer-pixel KLT anchors read the motion 10-25 % large and the detector's gain with it (the
#: velocity twin 6-15 % apart, far walls' λ̂ low; docs/sitl/velocity_mode.md); dithered anchors read it at unit
#: gain. Not the dataset default: on real sequences of large motion it costs accuracy (``VOConfig`` docstring).
#: ``ba_loss`` stays the Huber loss every SITL result (twin tables, held-out flights, shipped artifacts) was measured
#: with; the dataset VO's soft-L1 BA (Huber's trust-region steps were rejected on KITTI) is not measured in the SITL yet.
FLIGHT_VO = {"corner_subpixel": "dither", "ba_loss": "huber"}


class VOAdapter:
    """Monocular VO for the flight loop.

    Args:
        camera: ``vo.camera.PinholeCamera`` of the frames.
        config: ``vo.config.VOConfig`` or a dict of its fields (None = defaults).
        sim_scale: SITL only: the world/VO scale λ (m per VO unit) to impose after initialization.
        truth_center: SITL only: ``t_s -> true camera centre (m)`` of a rendered frame.
    """

    def __init__(self, camera, config=None, *, sim_scale: float | None = None,
                 truth_center: Callable[[float], np.ndarray] | None = None):
        from vo.config import VOConfig
        from vo.odometry import MonocularVO
        if isinstance(config, dict):
            config = VOConfig.from_dict({**FLIGHT_VO, **config})
        if sim_scale is not None and (truth_center is None or not sim_scale > 0):
            raise ValueError(f"sim_scale = {sim_scale!r}: needs a positive scale and ground truth (SITL only)")
        self.vo = MonocularVO(camera, config or VOConfig.from_dict(FLIGHT_VO))
        self.camera = camera
        self.sim_scale = sim_scale
        self.truth_center = truth_center
        self.scale_set: dict = {}

    def process(self, image: np.ndarray, t_s: float, attitude=None, body_rate=None) -> VOSample:
        """Feed one frame (uint8 image, time s, body->world rotation or quaternion, body angular velocity
        rad/s for a rolling-shutter camera); return the sample."""
        est = self.vo.process(image, t_s, attitude=attitude, body_rate=body_rate)
        if "initialized" in est.events and self.sim_scale is not None:
            self._impose_scale(est)
            est = self.vo._estimate(t_s, list(est.events), est.reprojection_rms_px)
        return VOSample(t_s=float(t_s), ok=bool(est.ok), pos=np.asarray(est.position, float),
                        vel=np.asarray(est.velocity, float), state=str(est.state.value), map_id=int(est.map_id),
                        n_tracked=int(est.n_tracked), n_map_points=int(est.n_map_points), events=list(est.events))

    def _impose_scale(self, est) -> None:
        kfs = self.vo.kfs
        c0 = self.truth_center(kfs[0].t_s)
        c1 = self.truth_center(kfs[1].t_s)
        b = float(np.linalg.norm(c1 - c0))
        lam_before = b / float(est.init_baseline_units)
        self.vo.set_scale_lambda(b, self.sim_scale)
        self.scale_set = {"map_id": int(est.map_id), "true_baseline_m": b, "lambda_at_init": lam_before,
                          "lambda_requested": float(self.sim_scale), "t_s": float(est.t_s)}
        log.info("SITL: map %d initial λ %.4g m/VO -> rescaled to λ = %.4g (true baseline %.4f m)", est.map_id,
                 lam_before, self.sim_scale, b)
