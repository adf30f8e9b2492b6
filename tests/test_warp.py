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
