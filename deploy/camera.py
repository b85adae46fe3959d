"""Real cameras for ``fly.py``: OpenCV capture (device index, GStreamer pipeline or video file) and
the calibration file.

Calibration: the one reader of :mod:`vo.calib` (shared with ``vo.evaluate --calib``): the JSON of
:class:`vo.camera.PinholeCamera` fields ``{"fx_px", "fy_px", "cx_px", "cy_px", "width_px", "height_px",
"dist": [k1, k2, p1, p2(, k3)]}``, OpenCV FileStorage YAML/XML, ROS ``camera_info`` YAML, Kalibr camchain,
EuRoC ``sensor.yaml`` or a plain ``fx, fy, cx, cy, width, height`` YAML/JSON; the file must give the image
size.
"""
from __future__ import annotations

import logging
from pathlib import Path

log = logging.getLogger(__name__)


def load_calibration(path: str | Path):
    """A ``vo.camera.PinholeCamera`` from a calibration file, read by :func:`vo.calib.read_camera`.

    The file must give the image size (``fly.py`` has no image to take it from). ValueError (a
    ``vo.io.VOInputError``) naming the file and the bad key.
    """
    from vo.calib import read_camera
    return read_camera(path)


class CaptureFrames:
    """Frame source for the flight loop: the newest frame of an OpenCV capture, stamped with its capture time.

    ``spec``: an integer device index ("0"), a GStreamer pipeline (contains "!"), or a video file.
    A reader thread grabs frames as the camera delivers them (so a 30 fps camera never blocks a
    100 Hz control loop) and notes the monotonic time each was read. A call returns None when no
    new frame arrived since the last call, else ``(gray image, capture_t_s, None)`` with
    ``capture_t_s`` = the read time on the vehicle clock (``st.t_s`` minus the frame's age) minus
    ``latency_s`` (the camera's configured/declared capture-to-read latency); the attitude is None:
    the flight loop looks it up at the capture stamp. A video file is read at ``file_fps`` (its
    own rate if it reports one, else 30 frames/s). Raises ``ConnectionError`` when it cannot be
    opened, or once the device is lost / the file ended and no unread frame is left.
    """

    def __init__(self, spec: str, camera, *, latency_s: float = 0.0, file_fps: float | None = None):
        import threading
        import time

        import cv2
        self._cv2, self._time = cv2, time
        self._is_file = False
        if spec.isdigit():
            cap = cv2.VideoCapture(int(spec))
        elif "!" in spec:
            cap = cv2.VideoCapture(spec, cv2.CAP_GSTREAMER)
        else:
            if not Path(spec).exists():
                raise ConnectionError(f"--camera {spec!r}: no such device, pipeline or file")
            cap = cv2.VideoCapture(spec)
            self._is_file = True
        if not cap.isOpened():
            raise ConnectionError(f"--camera {spec!r}: OpenCV could not open it")
        if not (0.0 <= float(latency_s) <= 1.0):
            raise ValueError(f"--camera-latency-ms {latency_s * 1e3!r}: expected 0..1000 ms")
        self.cap, self.spec, self.camera = cap, spec, camera
        self.latency_s = float(latency_s)
        fps = file_fps or (cap.get(cv2.CAP_PROP_FPS) if self._is_file else 0.0) or 30.0
        self._file_period_s = 1.0 / fps if self._is_file else 0.0
        self._lock = threading.Lock()
        self._latest = None           # (image, monotonic read time, sequence number)
        self._seq_read = 0
        self._seq_returned = 0
        self._error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._reader, name="camera-reader", daemon=True)
        self._thread.start()

    def _reader(self) -> None:
        next_t = self._time.monotonic()
        while not self._stop.is_set():
            ok, img = self.cap.read()
            t_read = self._time.monotonic()
            if not ok:
                with self._lock:
                    self._error = f"--camera {self.spec!r}: no frame (end of file or device lost)"
                return
            with self._lock:
                self._seq_read += 1
                self._latest = (img, t_read, self._seq_read)
            if self._file_period_s > 0:               # a file plays at its frame rate, not as fast as it decodes
                next_t += self._file_period_s
                self._stop.wait(max(0.0, next_t - self._time.monotonic()))

    def __call__(self, st):
        with self._lock:
            latest, err = self._latest, self._error
        if latest is None or latest[2] == self._seq_returned:
            if err is not None:
                raise ConnectionError(err)
            return None
        img, t_read, seq = latest
        self._seq_returned = seq
        if img.ndim == 3:
            img = self._cv2.cvtColor(img, self._cv2.COLOR_BGR2GRAY)
        if img.shape != (self.camera.height_px, self.camera.width_px):
            raise ValueError(f"--camera {self.spec!r}: frame is {img.shape[1]}x{img.shape[0]} px but the calibration "
                             f"is for {self.camera.width_px}x{self.camera.height_px}")
        age_s = self._time.monotonic() - t_read
        return img, st.t_s - age_s - self.latency_s, None

    def close(self):
        self._stop.set()
        self._thread.join(timeout=1.0)
        self.cap.release()
