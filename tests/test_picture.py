"""The planar YUV 4:2:0 path: the same picture as the BGR path, without the colour conversions."""

import cv2
import numpy as np
import pytest

from stabcli import RenderConfig, Stabilizer
from stabcli.geometry import frame_warp
from stabcli.job import stabilize_file
from stabcli.metrics import jitter_px
from stabcli.picture import YUV420, chroma_warp, warp_yuv420
from stabcli.render import Renderer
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
    for i in (0, 1):  # U with U, V with V: swapped or misplaced planes differ by tens of levels
        chroma = [np.abs(x.chroma()[i].astype(int) - yuv_of(y).chroma()[i]).mean() for x, y in zip(a, b)]
        assert max(chroma) < 1.5, (i, max(chroma))


def test_file_runs_take_the_planar_path(tmp_path, yuv_clip):
    planar = stabilize_file(str(yuv_clip), str(tmp_path / "p.mp4"))
    bgr = stabilize_file(str(yuv_clip), str(tmp_path / "b.mp4"), planar=False)
    assert planar.planar and not bgr.planar
    a, b = read_frames(tmp_path / "p.mp4"), read_frames(tmp_path / "b.mp4")
    assert len(a) == len(b) == 90
    ja, jb = jitter_px(a, FPS), jitter_px(b, FPS)
    assert abs(ja - jb) < 0.1 * jb + 0.05, (ja, jb)


def test_chroma_follows_the_luma_with_centred_siting():
    """Warping the half-size planes must land where warping full-size chroma would."""
    rng = np.random.default_rng(0)
    u = cv2.GaussianBlur(rng.integers(0, 255, (90, 160)).astype(np.uint8), (0, 0), 1.2)
    m = frame_warp(np.array([3.0, -2.0, 0.03, 0.0]), 1.3, (320, 180))

    def warp(c, mm, size):
        return cv2.warpAffine(c, mm, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(float)

    up = cv2.resize(u, (320, 180), interpolation=cv2.INTER_LINEAR)  # centred siting, as decoders upsample
    ref = cv2.resize(warp(up, m, (320, 180)), (160, 90), interpolation=cv2.INTER_AREA)
    inner = (slice(8, -8), slice(8, -8))
    ours = np.abs(warp(u, chroma_warp(m), (160, 90)) - ref)[inner].mean()
    naive = np.abs(warp(u, np.hstack([m[:, :2], m[:, 2:] / 2]), (160, 90)) - ref)[inner].mean()
    assert ours < 0.85 * naive and ours < 1.0, (ours, naive)


def test_odd_sizes_are_refused():
    with pytest.raises(ValueError, match="even"):
        YUV420.from_packed(np.zeros((271, 321), np.uint8))
    with pytest.raises(ValueError, match="even"):
        YUV420(np.zeros((181, 320), np.uint8), np.zeros((90, 160), np.uint8), np.zeros((90, 160), np.uint8))


def test_full_range_input_keeps_the_bgr_path(tmp_path, handheld):
    """yuvj420p planes would reach an encoder that marks them limited range: washed out."""
    import av

    path = tmp_path / "full.mp4"
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = 320, 180, "yuvj420p"
        for i, f in enumerate(handheld[0][:30]):
            vf = av.VideoFrame.from_ndarray(f, format="bgr24").reformat(format="yuvj420p")
            vf.pts = i
            c.mux(s.encode(vf))
        c.mux(s.encode(None))
    from stabcli.io import open_source

    src = open_source(str(path))
    assert src.full_range
    src.close()
    res = stabilize_file(str(path), str(tmp_path / "o.mp4"))
    assert not res.planar and len(read_frames(tmp_path / "o.mp4")) == 30


def test_unknown_taps_get_bgr_pictures(tmp_path, yuv_clip):
    seen = []

    class MyTap:  # written against the documented tap API, before the planar path existed
        def start(self, info):
            pass

        def frame(self, record, source, output):
            seen.append(type(output))

        def close(self):
            pass

    res = stabilize_file(str(yuv_clip), str(tmp_path / "o.mp4"), taps=[MyTap()])
    # BGR copies for the tap; the video itself stays planar (a diagnostic never changes the result).
    assert res.planar and set(seen) == {np.ndarray}
