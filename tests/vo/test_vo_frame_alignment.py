"""The map's frame against the attitudes' frame (issue 14): the reference keyframe's attitude noise
is measured once and removed from the map (:class:`vo.attitude.FrameAlignment`)."""
from __future__ import annotations

import cv2
import numpy as np

from vo.attitude import FrameAlignment
from vo.config import R_BODY_CAM_FORWARD, VOConfig
from vo.geometry import rodrigues, rotvec
from vo.odometry import MonocularVO

import test_vo_real_tracking as H


def test_correction_is_the_mean_offset_within_its_noise():
    rng = np.random.default_rng(3)
    E0 = rodrigues(np.radians([1.5, -2.0, 0.7]))
    al = FrameAlignment(frames=20)
    for _ in range(20):
        R = rodrigues(rng.normal(0, 0.5, 3))
        assert al.correction() is None
        al.observe(R, R @ E0 @ rodrigues(rng.normal(0, np.radians(0.6), 3)))
    G = al.correction()
    # noise of the mean: 0.6 deg / sqrt(20) = 0.13 deg per axis
    assert np.degrees(np.linalg.norm(rotvec(G @ E0))) < 0.5
    al.applied()
    assert al.correction() is None


def _offsets(seed, n=50, after=8):
    """Per run (alignment off, on): |mean of Log(R^T R_a)| over the ``after`` tracked frames that follow
    the frame on which the aligned run turned its map -- the rotation of the whole map against the
    attitudes, on the same frames and attitude draws."""
    images, t, cam, _, gR = H._load("tum_fr3_teddy", n)
    cv2.setNumThreads(1)
    out, when = [], None
    for align_frames in (10, 0):
        vo = MonocularVO(cam, VOConfig(attitude_align_frames=align_frames))
        rng = np.random.default_rng(seed)
        E = {}
        for i, (img, ti) in enumerate(zip(images, t)):
            att = rodrigues(rng.normal(0.0, np.radians(1.0) / np.sqrt(3), 3)) @ gR[i] @ R_BODY_CAM_FORWARD.T
            e = vo.process(img, ti, attitude=att)
            if e.ok:
                E[i] = rotvec(vo._pose[0].T @ vo._relative_rotation(vo._ref["R_att"], att))
            if align_frames and when is None and vo._align.done:
                when = i
        assert when is not None, "the map was never aligned"
        sel = [E[i] for i in range(when + 1, n) if i in E][:after]
        assert len(sel) == after
        out.append(float(np.degrees(np.linalg.norm(np.mean(sel, axis=0)))))
    return out


def test_map_frame_is_turned_onto_the_attitudes_on_a_real_sequence():
    """1 deg RMS attitude noise: without the alignment the map stays rotated by about the reference
    frame's attitude error (1.4-2.3 deg here), which the per-frame fusion does not remove; with it the
    rotation left on the next frames is at most half of that (the 10-frame mean's error, the
    8-frame mean's own noise and the tracker's drift since)."""
    on, off = zip(*(_offsets(s) for s in range(4)))
    assert np.median(off) > 2 * np.median(on), (on, off)
