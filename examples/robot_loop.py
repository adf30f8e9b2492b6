"""Stabilize a robot's camera inside its own control loop.

    python examples/robot_loop.py [CAMERA_OR_FILE] [--show]

Reads frames with OpenCV (a camera index such as 0, or a video file to try
it without a camera), stabilizes each one as it arrives, and reports the
per-frame cost. ``Stabilizer.process`` takes and returns H x W x 3 uint8
BGR frames of the same size, with zero look-ahead: the frame you get back is
the one you gave.
"""

from __future__ import annotations

import argparse
import time

import cv2

from stabcli import RenderConfig, SmoothingConfig, Stabilizer, StabilizerConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", nargs="?", default="sample_videos/handheld_shake.mp4")
    ap.add_argument("--show", action="store_true",
                    help="show original | stabilized in a window (needs opencv-python, not -headless)")
    args = ap.parse_args()

    cap = cv2.VideoCapture(int(args.source) if args.source.isdigit() else args.source)
    if not cap.isOpened():
        raise SystemExit(f"cannot open {args.source}")
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0

    config = StabilizerConfig(
        smoothing=SmoothingConfig(time_constant_s=0.4),  # seconds, whatever the camera's fps
        render=RenderConfig(crop_percent=10.0),  # the margin that hides the correction
    )
    # on_frame gets the per-frame trace: motion, correction, fallbacks (here: print the bad ones).
    stab = Stabilizer(config, fps=fps, on_frame=lambda r: r.failure and print(f"frame {r.index}: {r.failure}"))

    n, busy = 0, 0.0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        t0 = time.perf_counter()
        steady = stab.process(frame)
        busy += time.perf_counter() - t0
        n += 1
        if args.show:
            cv2.imshow("original | stabilized", cv2.hconcat([frame, steady]))
            if cv2.waitKey(1) == 27:
                break
    cap.release()
    s = stab.stats
    print(f"{n} frames, {1e3 * busy / max(n, 1):.1f} ms per frame of stabilization, "
          f"mean correction {s.corr_mean_px:.1f} px, {s.fallback_frames} fallbacks")


if __name__ == "__main__":
    main()
