"""Shared helpers of the VO tests (a module of its own: two conftest.py files in one run collide)."""

from vo.camera import PinholeCamera
from vo.config import VOConfig
from vo.odometry import MonocularVO
from vo.render import Renderer, wall_scene
from vo.runner import run_vo
from vo.sequences import hover_trajectory
from vo.synthetic import render_frames


def run_hover(distance_m, duration_s=6.0, amplitude_m=0.1, frequency_hz=1.0, seed=3, width=640, height=480,
              attitude=True, config=None, with_object=False, backfill=False):
    cam = PinholeCamera.default(width, height)
    traj = hover_trajectory(duration_s, 30.0, amplitude_m, frequency_hz, 0.05, 1.5, seed)
    renderer = Renderer(cam, wall_scene(distance_m, with_object, seed=seed), seed=seed, noise_sigma=2.0, blur_sigma_px=0.5)
    vo = MonocularVO(cam, config or VOConfig())
    frames = ((t, img, R if attitude else None) for t, img, R in render_frames(renderer, traj, exposure_amp=0.05))
    return vo, run_vo(vo, frames, backfill=backfill), traj
