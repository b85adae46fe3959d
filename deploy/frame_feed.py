"""Camera frames into the VO at the camera's own rate, for a control loop that runs faster.

The control loop ticks at the artifact's ``rate_hz``; the camera delivers frames at its frame rate,
each some latency after it was captured. :class:`FrameFeed` polls the frame source once a tick and
runs the VO only on a new frame, stamped with its *capture* time and given the attitude at that time
(:class:`AttitudeBuffer`: the autopilot attitude recorded every tick, looked up at the capture stamp,
unless the source knows the attitude itself, as the SITL camera does) and the body angular velocity
there (:meth:`AttitudeBuffer.rate_at`, a gyro from the recorded attitudes, for the VO's rolling-shutter
compensation when the camera has a readout time). Between frames the last
sample is *held* — the study's ``vo_rate_hz`` sample-and-hold, with the camera latency as its
``delay_steps = round(latency_s * rate_hz)``. A held sample older than ``stale_s`` (the camera
stopped) is not valid any more, so the VO-lost failsafe runs.

A frame source is ``callable(VehicleState) -> None | (image, capture_t_s, R_wb or None)``; one that
returns a bare image (a frame per tick, no latency) is stamped with the tick's time.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from vo.rolling_shutter import body_rate_from_attitudes


class AttitudeBuffer:
    """The last ``span_s`` seconds of ``(t_s, R_wb)``; :meth:`at` gives the nearest recorded attitude."""

    def __init__(self, span_s: float = 2.0):
        self.span_s = float(span_s)
        self._buf: deque = deque()

    def record(self, t_s: float, R_wb) -> None:
        if R_wb is None:
            return
        self._buf.append((float(t_s), np.asarray(R_wb, float)))
        while len(self._buf) > 2 and self._buf[0][0] < t_s - self.span_s:
            self._buf.popleft()

    def at(self, t_s: float):
        """The recorded attitude nearest in time to ``t_s``, or None when nothing was recorded."""
        if not self._buf:
            return None
        return min(self._buf, key=lambda e: abs(e[0] - t_s))[1]

    def rate_at(self, t_s: float, half_span_s: float = 0.012):
        """Body angular velocity (rad/s) at ``t_s``: the rotation between the recorded attitudes nearest to
        ``t_s - half_span_s`` and ``t_s + half_span_s`` (central; one-sided at the newest record), or None."""
        if len(self._buf) < 2:
            return None
        a = min(self._buf, key=lambda e: abs(e[0] - (t_s - half_span_s)))
        b = min(self._buf, key=lambda e: abs(e[0] - (t_s + half_span_s)))
        if not b[0] > a[0]:
            return None
        return body_rate_from_attitudes(a[1], a[0], b[1], b[0])


class FrameFeed:
    """Frame source + VO adapter at the camera rate; :meth:`update` once per control tick.

    Attributes after an update: ``sample`` (the held VO sample, None before the first frame), ``new``
    (a new frame arrived this tick), ``t_arrival_s`` (tick time of the last new frame).
    """

    def __init__(self, frames, vo, *, stale_s: float = 0.25):
        self.frames, self.vo = frames, vo
        self.stale_s = float(stale_s)
        self.att = AttitudeBuffer()
        self.sample = None
        self.new = False
        self.t_arrival_s = -math.inf
        self.n_frames = 0
        cam = getattr(vo, "camera", None)
        self.rolling_shutter = bool(getattr(cam, "readout_s", 0.0) > 0)

    def record_attitude(self, st) -> None:
        self.att.record(st.t_s, st.R_wb)

    def update(self, st):
        """Poll the source; on a new frame run the VO (capture stamp, attitude at capture). Returns the sample."""
        self.new = False
        fr = self.frames(st)
        if fr is None:
            return self.sample
        if isinstance(fr, np.ndarray):
            img, t_cap, R = fr, st.t_s, None
        else:
            img, t_cap, R = fr
        if R is None:
            R = self.att.at(t_cap)
            if R is None:
                R = st.R_wb
        if self.rolling_shutter:
            self.sample = self.vo.process(img, float(t_cap), attitude=R, body_rate=self.att.rate_at(float(t_cap)))
        else:
            self.sample = self.vo.process(img, float(t_cap), attitude=R)
        self.new = True
        self.t_arrival_s = st.t_s
        self.n_frames += 1
        return self.sample

    def ok(self, t_s: float) -> bool:
        """The held sample is valid and not stale at ``t_s``."""
        s = self.sample
        return bool(s is not None and s.ok and t_s - self.t_arrival_s <= self.stale_s + 1e-9)
