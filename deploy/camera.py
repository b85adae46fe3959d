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
    """``callable(vehicle_state) -> gray image`` reading the next frame of an OpenCV capture.

    ``spec``: an integer device index ("0"), a GStreamer pipeline (contains "!"), or a video file.
    Raises ``ConnectionError`` when it cannot be opened or a frame cannot be read.
    """

    def __init__(self, spec: str, camera):
        import cv2
        self._cv2 = cv2
        if spec.isdigit():
            cap = cv2.VideoCapture(int(spec))
        elif "!" in spec:
            cap = cv2.VideoCapture(spec, cv2.CAP_GSTREAMER)
        else:
            if not Path(spec).exists():
                raise ConnectionError(f"--camera {spec!r}: no such device, pipeline or file")
            cap = cv2.VideoCapture(spec)
        if not cap.isOpened():
            raise ConnectionError(f"--camera {spec!r}: OpenCV could not open it")
        self.cap, self.spec, self.camera = cap, spec, camera

    def __call__(self, st):
        ok, img = self.cap.read()
        if not ok:
            raise ConnectionError(f"--camera {self.spec!r}: no frame (end of file or device lost)")
        if img.ndim == 3:
            img = self._cv2.cvtColor(img, self._cv2.COLOR_BGR2GRAY)
        if img.shape != (self.camera.height_px, self.camera.width_px):
            raise ValueError(f"--camera {self.spec!r}: frame is {img.shape[1]}x{img.shape[0]} px but the calibration "
                             f"is for {self.camera.width_px}x{self.camera.height_px}")
        return img

    def close(self):
        self.cap.release()
