"""The planar YUV 4:2:0 path: the same picture as the BGR path, without the colour conversions."""

import cv2
import numpy as np
import pytest

from stabcli import RenderConfig, Stabilizer
from stabcli.geometry import frame_warp
from stabcli.metrics import jitter_px
from stabcli.picture import YUV420, warp_yuv420
from stabcli.render import Renderer
from stabcli.run import stabilize_file
from stabcli.synth import make_canvas, write_clip

from .conftest import FPS, read_frames


def yuv_of(bgr):
    return YUV420.from_packed(cv2.cvtColor(bgr, cv2.COLOR_BGR2YUV_I420))


def test_planes_are_views_of_the_encoder_frame_even_with_padded_rows():
    f = YUV420.empty(1000, 750)  # PyAV pads each row of 1000 to 1008 bytes; 375 chroma rows
    u, v = f.chroma()
    assert u.shape == v.shape == (375, 500)
    f.y[:] = 50
    u[:] = 7
    v[:] = 9
    packed = f.to_av().to_ndarray(format="yuv420p")
    assert (packed[:750] == 50).all()
    np.testing.assert_array_equal(YUV420.from_packed(packed).packed(), f.packed())
    assert (YUV420.from_packed(packed).u == 7).all() and (YUV420.from_packed(packed).v == 9).all()


def test_warp_writes_into_the_frame_the_encoder_takes():
    src = YUV420.from_packed(np.full((270, 320), 90, np.uint8))
    out = warp_yuv420(src, np.array([[1.0, 0, 0], [0, 1.0, 0]]), cv2.INTER_LINEAR, cv2.BORDER_REPLICATE)
    assert out.frame is not None and (out.to_av().to_ndarray(format="yuv420p") == 90).all()


def test_whole_pixel_shift_moves_chroma_by_half():
    img = make_canvas(320, 180, seed=2)
    f = yuv_of(img)
    m = np.array([[1.0, 0.0, 4.0], [0.0, 1.0, 2.0]])  # content moves 4 px right, 2 down
    out = warp_yuv420(f, m, cv2.INTER_LINEAR, cv2.BORDER_REPLICATE)
    np.testing.assert_array_equal(out.y[10:-10, 10:-10], f.y[8:-12, 6:-14])
    for a, b in zip(out.chroma(), f.chroma()):
        np.testing.assert_array_equal(a[5:-5, 5:-5], b[4:-6, 3:-7])


def test_planar_warp_matches_the_bgr_warp():
    img = make_canvas(320, 180, seed=3)
    r = Renderer(RenderConfig(), (320, 180))
    corr = np.array([3.3, -2.1, 0.01, 0.005])
    a = r.warp(yuv_of(img), corr).to_bgr().astype(int)
    b = r.warp(yuv_of(img).to_bgr(), corr).astype(int)
    assert frame_warp(corr, r.zoom, (320, 180)).shape == (2, 3)
    assert np.abs(a - b).mean() < 2.5  # chroma resampled at half size: a little softer, no shift


@pytest.fixture(scope="module")
def yuv_clip(tmp_path_factory, handheld):
    path = tmp_path_factory.mktemp("yuv") / "in.mp4"
    write_clip(str(path), handheld[0], FPS)
    return path


def test_stabilizer_gives_the_same_picture_from_planes(handheld):
    frames = handheld[0][:30]
    sa, sb = Stabilizer(fps=FPS), Stabilizer(fps=FPS)
    a = [o for f in frames for o in sa.push(yuv_of(f))]
    b = [o for f in frames for o in sb.push(yuv_of(f).to_bgr())]
    assert len(a) == len(b) == 30 and all(isinstance(x, YUV420) for x in a)
    luma = [np.abs(x.y.astype(int) - yuv_of(y).y).mean() for x, y in zip(a, b)]
    assert max(luma) < 0.6  # the same motion, the same warp: only rounding apart


def test_file_runs_take_the_planar_path(tmp_path, yuv_clip):
    planar = stabilize_file(str(yuv_clip), str(tmp_path / "p.mp4"))
    bgr = stabilize_file(str(yuv_clip), str(tmp_path / "b.mp4"), planar=False)
    assert planar.planar and not bgr.planar
    a, b = read_frames(tmp_path / "p.mp4"), read_frames(tmp_path / "b.mp4")
    assert len(a) == len(b) == 90
    ja, jb = jitter_px(a, FPS), jitter_px(b, FPS)
    assert abs(ja - jb) < 0.1 * jb + 0.05, (ja, jb)


def test_taps_that_draw_keep_the_bgr_path(tmp_path, yuv_clip):
    from stabcli.diagnostics.overlay import CompareTap

    res = stabilize_file(str(yuv_clip), str(tmp_path / "o.mp4"), taps=[CompareTap(str(tmp_path / "cmp.mp4"))])
    assert not res.planar
    assert len(read_frames(tmp_path / "cmp.mp4")) == 90
