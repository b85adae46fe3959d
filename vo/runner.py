"""Run :class:`vo.odometry.MonocularVO` over a frame sequence and collect per-frame arrays."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from vo.odometry import MonocularVO


@dataclass
class VORun:
    """Per-frame outputs (N frames). Positions/velocities are NaN where not tracking."""

    t_s: np.ndarray
    ok: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    map_id: np.ndarray
    n_tracked: np.ndarray
    process_time_s: np.ndarray
    cpu_time_s: np.ndarray
    events: list = field(default_factory=list)   # (frame index, t_s, event name)
    backfilled: np.ndarray | None = None          # frames whose pose came later (VOEstimate.backfill)

    @property
    def fps(self) -> float:
        """Frames per wall-clock second of ``process`` (affected by other load on the machine)."""
        tot = float(np.sum(self.process_time_s))
        return len(self.t_s) / tot if tot > 0 else float("nan")

    @property
    def fps_cpu(self) -> float:
        """Frames per CPU second of the calling thread (= one core when ``cv2.setNumThreads(1)``)."""
        tot = float(np.sum(self.cpu_time_s))
        return len(self.t_s) / tot if tot > 0 else float("nan")

    def main_map_mask(self) -> np.ndarray:
        """Tracked frames of the map (scale epoch) with the most tracked frames."""
        ids = self.map_id[self.ok]
        if len(ids) == 0:
            return np.zeros(len(self.ok), bool)
        best = np.bincount(ids - ids.min()).argmax() + ids.min()
        return self.ok & (self.map_id == best)


def run_vo(vo: MonocularVO, frames, progress=None, backfill: bool = False) -> VORun:
    """Feed ``frames`` (iterable of (t_s, image, attitude-or-None)) through ``vo``.

    ``process_time_s`` (wall) and ``cpu_time_s`` (thread CPU) time only ``vo.process``.
    ``backfill``: fill in the frames an initialization waited through with the poses it reports
    for them (``VOEstimate.backfill``; velocity stays NaN there; event ``"backfilled"`` on the
    initialization frame with their count) -- an offline trajectory, as evaluation wants it.
    """
    t, ok, pos, vel, q, mid, ntr, pt, ct, ev, filled = [], [], [], [], [], [], [], [], [], [], []
    for i, (t_s, img, att) in enumerate(frames):
        c0, t0 = time.thread_time(), time.perf_counter()
        e = vo.process(img, t_s, att)
        pt.append(time.perf_counter() - t0)
        ct.append(time.thread_time() - c0)
        t.append(t_s)
        ok.append(e.ok)
        pos.append(e.position)
        vel.append(e.velocity)
        q.append(e.quaternion)
        mid.append(e.map_id)
        ntr.append(e.n_tracked)
        ev.extend((i, float(t_s), name) for name in e.events)
        if backfill and e.backfill:
            filled.extend(_fill(e, t, ok, pos, q, mid))
            ev.append((i, float(t_s), "backfilled"))
        if progress is not None:
            progress.update(1)
    return VORun(np.array(t, float), np.array(ok, bool), np.array(pos).reshape(-1, 3), np.array(vel).reshape(-1, 3),
                 np.array(q).reshape(-1, 4), np.array(mid, int), np.array(ntr, int), np.array(pt), np.array(ct), ev,
                 np.isin(np.arange(len(t)), filled))


def _fill(e, t, ok, pos, q, mid) -> list:
    """Write ``e.backfill`` into the earlier, untracked frames with the same stamps; returns their indices."""
    from vo.geometry import rot_to_quat
    index = {float(ti): j for j, ti in enumerate(t)}
    done = []
    for t_s, p, R in e.backfill:
        j = index.get(float(t_s))
        if j is None or ok[j]:
            continue
        ok[j], pos[j], q[j], mid[j] = True, np.asarray(p, float), rot_to_quat(R), e.map_id
        done.append(j)
    return done
