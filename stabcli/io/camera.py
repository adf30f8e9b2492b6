"""Camera devices through OpenCV's ``cv2.VideoCapture``.

PyAV's wheels are built without libavdevice's v4l2 input, while OpenCV's V4L2
backend ships in the opencv-python-headless wheel and handles the usual
MJPEG/YUYV webcams. Timestamps are the host's clock: cameras drift from their nominal fps.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from fractions import Fraction

import cv2
import numpy as np

from ..errors import StabError
from .sources import Frame, SourceOptions, StreamInfo, check_picture_size


class CameraSource:
    """Frames from a camera device through OpenCV's VideoCapture."""

    def __init__(self, device: int | str, opts: SourceOptions):

        # OpenCV logs its own warnings for a missing device; the CLI says it in one line.
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        self.name = f"camera {device}"
        self._cap = cv2.VideoCapture(device)
        if not self._cap.isOpened():
            raise StabError(f"{self.name}: cannot open (no such device, or busy)")
        if opts.size:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, opts.size[0])
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, opts.size[1])
        if opts.fps:
            self._cap.set(cv2.CAP_PROP_FPS, opts.fps)
        ok, first = self._cap.read()
        if not ok or first is None:
            self._cap.release()
            raise StabError(f"{self.name}: opened but delivers no frames")
        try:
            check_picture_size(self.name, first.shape[1], first.shape[0])
        except StabError:
            self._cap.release()
            raise
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0) or (opts.fps or 30.0)
        self._t0 = time.monotonic()
        self._first = Frame(first, 0, 0.0)
        self.on_packet = None
        self.decode_errors = 0
        # Timestamps in microseconds of the host clock: cameras drift from nominal fps.
        self.info = StreamInfo(first.shape[1], first.shape[0], fps, Fraction(1, 1_000_000), None,
                               "camera", "bgr24", name=self.name, live=True)

    def __iter__(self) -> Iterator[Frame]:
        if self._first is not None:
            first, self._first = self._first, None
            yield first
        while True:
            ok, img = self._cap.read()
            if not ok:
                return
            t = time.monotonic() - self._t0
            yield Frame(img if img.ndim == 3 else np.dstack([img] * 3), int(t * 1e6), t)

    def close(self) -> None:
        self._cap.release()
