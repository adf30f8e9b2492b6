"""The warp computes only the pixels that are shown: crop and zoom are part of the one warp."""

import cv2
import numpy as np

from stabcli.config import RenderConfig
from stabcli.geometry import frame_warp
from stabcli.picture import YUV420
from stabcli.render import Renderer

W, H = 640, 360


def smooth_picture(seed: int = 3) -> np.ndarray:
    """A textured but smooth picture (so two interpolations agree with one), values 40..215."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.normal(0, 1, (H, W)).astype(np.float32), (0, 0), 6)
    img = (img - img.min()) / (img.max() - img.min())
    return (40 + 175 * img).astype(np.uint8)


def crop_and_zoom(img: np.ndarray, zoom: float) -> np.ndarray:
    """The long way: cut the centre window of 1/zoom of each side out and scale it back up."""
    m = frame_warp(np.zeros(4), zoom, (W, H))
    return cv2.warpAffine(img, m, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def test_one_warp_equals_full_warp_then_crop_with_no_border():
    img = smooth_picture()
    corr = np.array([7.5, -4.25, 0.012, 0.004])  # shift, a small turn and zoom: within the 10 % crop
    r = Renderer(RenderConfig(), (W, H))
    shown = r.warp(img, corr)
    full = cv2.warpAffine(img, frame_warp(corr, 1.0, (W, H)), (W, H), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    long_way = crop_and_zoom(full, r.zoom)
    assert shown.shape == img.shape
    diff = np.abs(shown.astype(int) - long_way.astype(int))
    # Within one grey level on average, and no pixel off by more than a rounding of two interpolations.
    assert diff.mean() <= 1.0 and diff.max() <= 3, (diff.mean(), diff.max())
    # The long way warped the whole frame, black corners included; the crop cut every one of them off.
    assert full.min() == 0 and long_way.min() >= 40 and shown.min() >= 40


def test_planar_warp_is_one_warp_per_plane_and_matches_the_long_way():
    y = smooth_picture(4)
    uv = cv2.resize(smooth_picture(5), (W // 2, H // 2), interpolation=cv2.INTER_AREA)
    frame = YUV420(y, uv, uv.copy())
    corr = np.array([-6.0, 3.5, -0.01, 0.0])
    r = Renderer(RenderConfig(), (W, H))
    out = r.warp(frame, corr)
    full_y = cv2.warpAffine(y, frame_warp(corr, 1.0, (W, H)), (W, H), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
    diff = np.abs(out.y.astype(int) - crop_and_zoom(full_y, r.zoom).astype(int))
    assert (out.width, out.height) == (W, H) and diff.mean() <= 1.0 and diff.max() <= 3
    assert out.u.shape == (H // 2, W // 2) and out.u.min() >= 40 and out.v.min() >= 40


def test_outputs_kept_are_never_written_over_and_let_go_ones_are_reused():
    # The renderer reuses an output picture once nobody holds it (a fresh one costs its page
    # faults every frame); one the caller keeps, or only a plane of, stays as it was given.
    r = Renderer(RenderConfig(), (W, H))
    y = smooth_picture(6)
    frames = [YUV420(np.roll(y, 3 * i, axis=1), y[::2, ::2].copy(), y[1::2, 1::2].copy()) for i in range(8)]
    corr = np.array([2.0, -1.0, 0.004, 0.0])
    kept = [r.warp(f, corr) for f in frames]  # all held: eight distinct pictures
    assert len({o.y.__array_interface__["data"][0] for o in kept}) == 8
    copies = [o.y.copy() for o in kept]
    u_planes = [o.u for o in kept]  # only a plane kept still holds its picture
    u_copies = [u.copy() for u in u_planes]
    del kept
    again = [r.warp(f, np.array([-3.0, 2.0, -0.006, 0.0])) for f in frames]
    assert all(np.array_equal(u, c) for u, c in zip(u_planes, u_copies))
    assert not any(np.shares_memory(a.y, u) or np.shares_memory(a.u, u) for a in again for u in u_planes)
    del again, u_planes
    # Let go by then, their memory is used again, for the same pictures as fresh memory gives.
    assert all(np.array_equal(r.warp(f, corr).y, c) for f, c in zip(frames, copies))
    # Let go a frame later, as the frame loop does: memory already mapped comes back, so the warp
    # does not fault in a fresh picture each frame (a 1280x720 one is 338 pages; fresh ones
    # faulted in 130 or more a frame).
    import resource

    hd = Renderer(RenderConfig(), (1280, 720))
    big = YUV420.from_packed(cv2.resize(y, (1280, 1080)))
    last = [hd.warp(big, corr)]
    for _ in range(5):  # the pool fills
        last = [last[-1], hd.warp(big, corr)]
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(20):
        last = [last[-1], hd.warp(big, corr)]
    assert (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults) / 20 < 20
    # BGR frames (the library's Stabilizer.process) alike, and a kept one stays untouched.
    bgr = cv2.cvtColor(y, cv2.COLOR_GRAY2BGR)
    first = r.warp(bgr, corr)
    snapshot = first.copy()
    second = r.warp(np.ascontiguousarray(bgr[:, ::-1]), corr)
    assert not np.shares_memory(first, second) and np.array_equal(first, snapshot)
    del first, second
    a = r.warp(bgr, corr).__array_interface__["data"][0]
    assert r.warp(bgr, corr).__array_interface__["data"][0] == a


def test_reused_pictures_give_the_same_video_as_fresh_ones(tmp_path, clip_with_audio, monkeypatch):
    # The encoder (x264 with its look-ahead and frame threads in a file run) must be done with a
    # picture by the time it lets it go: a reused one written over too soon would show in the video.
    from stabcli.job import stabilize_file
    from stabcli.render import warp

    from .conftest import read_frames

    videos = []
    for size in (warp.POOL_SIZE, 0):
        monkeypatch.setattr(warp, "POOL_SIZE", size)
        out = tmp_path / f"pool{size}.mp4"
        stabilize_file(str(clip_with_audio), str(out), max_frames=40)
        videos.append(read_frames(out))
    assert len(videos[0]) == 40 and all(np.array_equal(a, b) for a, b in zip(*videos))
