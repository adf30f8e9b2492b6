"""Render the clips in sample_videos/ (shaky, with known ground-truth camera motion).

    python scripts/make_samples.py

Every picture comes from matplotlib's bundled ``grace_hopper.jpg`` (see
stabcli/synth.py); nothing is downloaded. Each clip gets a CSV beside it
with the true camera pose per frame.
"""

from __future__ import annotations

import csv
import os

from stabcli.synth import make_canvas, render, shaky_path, write_clip

OUT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "sample_videos")

CLIPS = {
    # name: (seconds, path keywords)
    "handheld_shake": (8.0, dict(shake_px=6.0, shake_deg=0.5, seed=11)),
    "pan_with_shake": (8.0, dict(shake_px=4.0, shake_deg=0.3, pan_px_per_s=60.0, pan_start_s=2.0,
                                 pan_duration_s=4.0, seed=12)),
}
SIZE, FPS = (640, 360), 30.0


def main() -> None:
    os.makedirs(OUT, exist_ok=True)
    for name, (seconds, kw) in CLIPS.items():
        n = int(seconds * FPS)
        path = shaky_path(n, FPS, **kw)
        w, h = SIZE
        span = int(abs(path.x_px).max() + abs(path.y_px).max()) + 2
        canvas = make_canvas(int(w * 1.6) + 2 * span, int(h * 1.6) + 2 * span, seed=kw["seed"])
        video = os.path.join(OUT, f"{name}.mp4")
        # Light sensor noise and CRF 24 keep the clips small enough to commit.
        frames = render(canvas, path, SIZE, noise_sigma=1.0, seed=kw["seed"])
        write_clip(video, frames, FPS, audio=True, crf=24, preset="slow")
        with open(os.path.join(OUT, f"{name}_truth.csv"), "w", newline="") as f:
            wr = csv.writer(f)
            wr.writerow(["frame", "camera_x_px", "camera_y_px", "camera_angle_rad"])
            for i, (x, y, a) in enumerate(zip(path.x_px, path.y_px, path.angle_rad)):
                wr.writerow([i, f"{x:.4f}", f"{y:.4f}", f"{a:.6f}"])
        print(f"{video}: {n} frames, {os.path.getsize(video) / 1e6:.2f} MB")


if __name__ == "__main__":
    main()
