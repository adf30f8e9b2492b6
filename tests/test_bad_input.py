"""Any input, any fault: a clear answer, and nothing lost.

Every case is generated here, small (160x90 or 320x180, a second or two), and
run through the command a user types. What is checked is what the user sees:
the exit code, one line on stderr with no traceback, and, for an input that is
only partly readable, how many frames the output holds.
"""

from __future__ import annotations

import hashlib
import os
import re
import resource
import shutil
import signal
import stat
import subprocess
import sys
import threading
from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from stabcli.synth import shaky_clip, write_clip

from .conftest import FPS, probe, read_frames
from .test_cli import one_line_error, run_cli

SMALL = (160, 90)


# --- making inputs -------------------------------------------------------------------------------

def encode(path, frames, codec="libx264", pix_fmt="yuv420p", rate=30, pts=None, time_base=None,
           rotation=None, stream_options=None, container_options=None):
    """Write BGR ``frames`` with PyAV, with the knobs a camera or another tool would turn.

    ``pts`` (in ``time_base``) gives each frame its own timestamp (variable
    frame rate); ``rotation`` sets display-matrix rotation as phones do.
    """
    with av.open(str(path), "w", options=container_options) as c:
        s = c.add_stream(codec, rate=rate)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], pix_fmt
        if stream_options:
            s.options = stream_options
        if time_base is not None:
            s.time_base = s.codec_context.time_base = time_base
        if rotation is not None:
            s.set_display_rotation(rotation)
        for i, img in enumerate(frames):
            vf = _picture(img, pix_fmt)
            vf.pts = pts[i] if pts is not None else i
            vf.time_base = time_base or Fraction(1, rate)
            for p in s.encode(vf):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)
    return path


def _picture(img: np.ndarray, pix_fmt: str) -> av.VideoFrame:
    if pix_fmt == "pal8":  # swscale cannot make a palette: quantise to 64 colours ourselves
        from PIL import Image

        q = Image.fromarray(np.ascontiguousarray(img[:, :, ::-1])).quantize(64)
        rgb = np.array(q.getpalette()[:768], np.uint8).reshape(-1, 3)
        palette = np.zeros((256, 4), np.uint8)
        palette[:len(rgb), :3], palette[:, 3] = rgb[:, ::-1], 255  # BGRA
        return av.VideoFrame.from_ndarray((np.array(q, np.uint8), palette), format="pal8")
    if pix_fmt == "gray":
        return av.VideoFrame.from_ndarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), format="gray")
    return av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="bgr24").reformat(format=pix_fmt)


def decodable_frames(path) -> int:
    """Frames a plain PyAV decode gets out of ``path``, skipping packets that fail: what a player shows."""
    n = 0
    with av.open(str(path)) as c:
        try:
            for packet in c.demux(c.streams.video[0]):
                try:
                    n += len(packet.decode())
                except av.error.FFmpegError:
                    pass
        except av.error.FFmpegError:
            pass  # the container breaks off here
    return n


def leftovers(folder) -> list[str]:
    """Hidden partial files left in ``folder``: there must never be any after a run."""
    return [n for n in os.listdir(folder) if ".partial." in n]


def sha(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def ring_min(frame: np.ndarray) -> int:
    """Darkest pixel of the outermost ring: a black border shows as ~0."""
    ring = np.concatenate([frame[0], frame[-1], frame[:, 0], frame[:, -1]])
    return int(ring.max(axis=1).min())


@pytest.fixture(scope="module")
def small():
    return shaky_clip(60, SMALL, FPS, shake_px=2.0, seed=31)[0]


@pytest.fixture(scope="module")
def sample(tmp_path_factory, small):
    """60 frames of 160x90 H.264 + AAC in MP4: the input of the option and output-safety cases."""
    path = tmp_path_factory.mktemp("sample") / "clip.mp4"
    write_clip(str(path), small, FPS, audio=True)
    return path


# --- inputs that are not videos ------------------------------------------------------------------

def _text(d):
    (d / "notes.txt").write_text("hello\n" * 50)
    return d / "notes.txt"


def _jpeg(d, small):
    cv2.imwrite(str(d / "photo.jpg"), small[0])
    return d / "photo.jpg"


def _empty(d):
    (d / "empty.mp4").write_bytes(b"")
    return d / "empty.mp4"


def _audio_only(d):
    with av.open(str(d / "voice.m4a"), "w") as c:
        a = c.add_stream("aac", rate=48000, layout="mono")
        for i in range(20):
            t = (i * 1024 + np.arange(1024)) / 48000
            af = av.AudioFrame.from_ndarray((0.2 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)[None],
                                            format="fltp", layout="mono")
            af.sample_rate, af.pts = 48000, i * 1024
            c.mux(a.encode(af))
        c.mux(a.encode(None))
    return d / "voice.m4a"


def _mp4_cut_before_index(d, small):
    # An ordinary MP4 keeps its index (moov) at the end: a recording cut off
    # before it was finished has every frame and no way to find them.
    write_clip(str(d / "full.mp4"), small, FPS)
    data = (d / "full.mp4").read_bytes()
    (d / "cut.mp4").write_bytes(data[:int(len(data) * 0.6)])
    return d / "cut.mp4"


@pytest.mark.parametrize("make,needle", [
    (lambda d, s: d / "missing.mp4", "no such file"),
    (lambda d, s: d, "is a directory"),
    (lambda d, s: _text(d), "cannot open as video"),
    (_jpeg, "is a still image"),
    (lambda d, s: _empty(d), "empty file (0 bytes)"),
    (lambda d, s: _audio_only(d), "no video stream (found: audio)"),
    (_mp4_cut_before_index, "index (moov box) not found"),
], ids=["missing", "directory", "text", "jpeg", "zero-bytes", "audio-only", "mp4-without-index"])
def test_what_is_not_a_video_is_refused_in_one_line(tmp_path, small, make, needle):
    src = make(tmp_path, small)
    out = tmp_path / "out.mp4"
    code, text = run_cli(src, "-o", out)
    line = one_line_error(text)
    assert code == 1
    assert line.startswith(f"stabilize: error: {src}:") and needle in line, line
    assert not out.exists() and leftovers(tmp_path) == []


def _without_root_file_access():
    """preexec_fn that takes away root's licence to read any file; None when not root.

    Root reads a mode-000 file anyway, and ``os.access`` agrees, so refusing it
    in code would refuse what the system allows. Instead the CLI runs without
    CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH (dropped from the bounding set, so
    exec does not give them back): the denial is then the kernel's, as a user's is.
    """
    if os.geteuid() != 0:
        return None
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)

    def drop():
        for cap in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
            if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
                raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")

    return drop


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="capabilities are Linux")
def test_unreadable_file_is_refused(tmp_path, small):
    src, out = tmp_path / "secret.mp4", tmp_path / "out.mp4"
    write_clip(str(src), small[:5], FPS)
    os.chmod(src, 0)
    try:
        res = subprocess.run([sys.executable, "-m", "stabcli", str(src), "-o", str(out)], capture_output=True,
                             text=True, timeout=60, preexec_fn=_without_root_file_access())
    except subprocess.SubprocessError as e:  # no CAP_SETPCAP (a restricted container)
        pytest.skip(f"cannot give up root's file access here: {e}")
    assert res.returncode == 1, res.stderr
    assert one_line_error(res.stderr) == f"stabilize: error: {src}: permission denied"
    assert not out.exists() and leftovers(tmp_path) == []


# --- damaged inputs: keep every frame that decodes -----------------------------------------------

def _cut(path, share: float):
    data = path.read_bytes()
    cut = path.with_name(f"cut_{path.name}")
    cut.write_bytes(data[:int(len(data) * share)])
    return cut


@pytest.mark.parametrize("name,options", [
    ("frag.mp4", {"movflags": "frag_keyframe+empty_moov"}),  # what cameras write to survive a power cut
    ("clip.mkv", None),
    ("clip.ts", None),
])
def test_truncated_input_keeps_every_frame_that_decodes(tmp_path, small, name, options):
    src = encode(tmp_path / name, small, stream_options={"g": "10"}, container_options=options)
    cut = _cut(src, 0.6)
    n_ok = decodable_frames(cut)
    assert 0 < n_ok < 60  # the cut really loses frames
    out = tmp_path / "out.mp4"
    code, text = run_cli(cut, "-o", out, "-q")
    assert probe(out)["frames"] == n_ok
    assert "Traceback" not in text
    m = re.search(r"only (\d+) of about (\d+) frames could be decoded \((\d+) lost", text)
    if name == "clip.ts":
        # MPEG-TS declares no duration: it is estimated from the cut file itself,
        # so nothing is known to be lost, and nothing may be claimed beyond that.
        assert m is None or int(m.group(1)) == n_ok
        assert code == (1 if m else 0), text
        return
    # Ended early: the output keeps every frame that decoded, and the exit code says it is not the whole.
    assert code == 1, text
    line = one_line_error(text)  # -q: the error is all there is
    assert line.startswith(f"stabilize: error: {cut}: ended early:") and m, line
    assert line.endswith(f"{out} holds the {n_ok} frames done"), line
    got, declared, lost = map(int, m.groups())
    assert got == n_ok and lost == declared - got
    if name == "clip.mkv":  # Matroska's header declares the whole duration
        assert abs(declared - 60) <= 1


def flip_video_payloads(path, first: int, last: int) -> bytes:
    """The bytes of ``path`` with video packets ``first``..``last`` damaged in the middle of their data.

    The container's own structure (cluster and TS headers) is left intact, so
    this is packet damage (a bad sector, a lost radio block), not a truncation.
    """
    with av.open(str(path)) as c:
        spots = [(p.pos, p.size) for p in c.demux(video=0) if p.size and p.pos is not None]
    data = bytearray(Path(path).read_bytes())
    for pos, size in spots[first:last + 1]:
        mid = pos + size // 2
        mid += 8 - mid % 188 if mid % 188 < 8 else 0  # off a TS packet header (TS packets are 188 bytes)
        for j in range(4):
            data[mid + j] ^= 0xFF
    return bytes(data)


@pytest.mark.parametrize("ext", ["ts", "mkv"])
def test_corrupted_packets_are_skipped_not_fatal(tmp_path, small, ext):
    src = tmp_path / f"clip.{ext}"
    write_clip(str(src), small, FPS, audio=True)
    bad = tmp_path / f"bad.{ext}"
    bad.write_bytes(flip_video_payloads(src, 20, 40))
    assert bad.read_bytes() != src.read_bytes()
    out = tmp_path / "out.mp4"
    code, text = run_cli(bad, "-o", out, "-q")
    assert code == 0, text
    assert "Traceback" not in text
    n = probe(out)["frames"]
    assert n == decodable_frames(bad) and n >= 50  # the decoder conceals; nothing else is dropped
    assert len(read_frames(out)) == n  # and every one of them plays


def test_frame_size_change_mid_stream_is_scaled_and_said(tmp_path):
    # Two recordings spliced byte-wise (MPEG-TS allows it): the second is half the size.
    a, b = shaky_clip(20, (320, 180), FPS, seed=1)[0], shaky_clip(20, (160, 90), FPS, seed=2)[0]
    write_clip(str(tmp_path / "a.ts"), a, FPS)
    write_clip(str(tmp_path / "b.ts"), b, FPS)
    src = tmp_path / "spliced.ts"
    src.write_bytes((tmp_path / "a.ts").read_bytes() + (tmp_path / "b.ts").read_bytes())
    out = tmp_path / "out.mp4"
    code, text = run_cli(src, "-o", out, "-q")
    assert code == 0, text
    assert one_line_error(text) == (f"stabilize: warning: {src}: 20 frames changed size mid-stream and were "
                                    f"scaled to 320x180")
    p = probe(out)
    assert (p["frames"], p["width"], p["height"]) == (40, 320, 180)


# --- unusual but valid pictures ------------------------------------------------------------------

def _upscaled(frames, size):
    return [cv2.resize(f, size, interpolation=cv2.INTER_LINEAR) for f in frames]


PICTURES = {
    # id: (writer(dir, small) -> path, frames, output size)
    "one-frame": (lambda d, s: encode(d / "one.mp4", s[:1]), 1, SMALL),
    "tiny-16x16": (lambda d, s: encode(d / "tiny.mp4", [f[37:53, 72:88].copy() for f in s[:20]]), 20, (16, 16)),
    "uhd-3840x2160": (lambda d, s: encode(d / "uhd.mp4", _upscaled(s[:3], (3840, 2160))), 3, (3840, 2160)),
    # H.264 4:2:0 needs even sides: the last column and row go, nothing else.
    "odd-161x91": (lambda d, s: encode(d / "odd.mkv", _upscaled(s[:20], (161, 91)), "ffv1", "yuv444p"), 20, SMALL),
    "10-bit": (lambda d, s: encode(d / "hi10.mp4", s[:20], "libx264", "yuv420p10le"), 20, SMALL),
    "yuvj444p": (lambda d, s: encode(d / "mjpeg.mkv", s[:20], "mjpeg", "yuvj444p"), 20, SMALL),
    "gray": (lambda d, s: encode(d / "gray.mkv", s[:20], "ffv1", "gray"), 20, SMALL),
    "pal8-gif": (lambda d, s: encode(d / "anim.gif", s[:15], "gif", "pal8", rate=10), 15, SMALL),
    "pal8-png-in-mov": (lambda d, s: encode(d / "png.mov", s[:15], "png", "pal8"), 15, SMALL),
}


@pytest.mark.parametrize("kind", list(PICTURES))
def test_unusual_pictures_are_stabilized_frame_for_frame(tmp_path, small, kind):
    make, frames, size = PICTURES[kind]
    src = make(tmp_path, small)
    out = tmp_path / "out.mp4"
    code, text = run_cli(src, "-o", out, "-q")
    assert code == 0, text
    p = probe(out)
    assert (p["frames"], (p["width"], p["height"])) == (frames, size)


def _times_ms(path) -> list[float]:
    with av.open(str(path)) as c:
        return [float(f.time) * 1000 for f in c.decode(video=0)]


@pytest.mark.parametrize("out_ext", ["mp4", "mkv"])
def test_variable_frame_rate_keeps_every_timestamp(tmp_path, small, out_ext):
    gaps_ms = np.random.default_rng(8).integers(15, 70, len(small) - 1)  # 14 to 67 fps
    pts = np.concatenate([[0], np.cumsum(gaps_ms)]).tolist()
    src = encode(tmp_path / "vfr.mkv", small, pts=pts, time_base=Fraction(1, 1000))
    t_in = _times_ms(src)
    assert len(set(np.round(np.diff(t_in)))) > 10  # really irregular
    out = tmp_path / f"out.{out_ext}"
    code, text = run_cli(src, "-o", out, "-q")
    assert code == 0, text
    t_out = _times_ms(out)
    assert len(t_out) == len(t_in)
    assert np.max(np.abs(np.array(t_out) - np.array(t_in))) <= 1.0


def test_phone_rotation_is_kept(tmp_path, small):
    src = encode(tmp_path / "phone.mp4", small[:20], rotation=90)
    with av.open(str(src)) as c:
        assert next(c.decode(video=0)).rotation == 90  # the input does carry it
    out = tmp_path / "out.mp4"
    code, text = run_cli(src, "-o", out, "-q")
    assert code == 0, text
    with av.open(str(out)) as c:
        frames = list(c.decode(video=0))
    assert len(frames) == 20 and {f.rotation for f in frames} == {90}
    assert (frames[0].width, frames[0].height) == SMALL  # stored as shot, turned on display


@pytest.mark.parametrize("ext", ["ts", "nut", "mkv", "mov", "avi"])
def test_every_output_container_keeps_every_frame(tmp_path, sample, ext):
    out = tmp_path / f"out.{ext}"
    code, text = run_cli(sample, "-o", out, "-q")
    assert code == 0, text
    assert probe(out)["frames"] == 60


# --- hard pictures: the run goes on, and says what it did ----------------------------------------

SHAPE = (320, 180)


def _summary(text: str) -> str:
    return text.strip().splitlines()[-1]


def test_black_and_white_stretches(tmp_path):
    frames = shaky_clip(60, SHAPE, FPS, shake_px=3.0, seed=2)[0]
    for i in range(15, 25):
        frames[i] = np.zeros_like(frames[i])
    for i in range(35, 45):
        frames[i] = np.full_like(frames[i], 255)
    src, out = tmp_path / "blank.mp4", tmp_path / "out.mp4"
    write_clip(str(src), frames, FPS)
    code, text = run_cli(src, "-o", out)
    assert code == 0, text
    assert probe(out)["frames"] == 60
    m = re.search(r"(\d+) frames fell back \(blank or featureless frame: (\d+)", _summary(text))
    assert m and int(m.group(2)) >= 18, _summary(text)


def test_scene_cuts(tmp_path):
    a, b, c = (shaky_clip(20, SHAPE, FPS, shake_px=3.0, seed=s)[0] for s in (1, 40, 80))
    shots = a + [255 - f[::-1] for f in b] + [f[:, ::-1].copy() for f in c]  # three unrelated pictures
    src, out = tmp_path / "cuts.mp4", tmp_path / "out.mp4"
    write_clip(str(src), shots, FPS)
    code, text = run_cli(src, "-o", out)
    assert code == 0, text
    assert "scene cut: 2" in _summary(text), _summary(text)
    frames = read_frames(out)
    assert len(frames) == 60 and min(ring_min(f) for f in frames) >= 15  # no border after a cut


def test_shake_beyond_the_crop_budget(tmp_path):
    # 25 px RMS at 320 px wide; the default 10 % crop holds 16 x 9 px.
    src, out = tmp_path / "violent.mp4", tmp_path / "out.mp4"
    write_clip(str(src), shaky_clip(60, SHAPE, FPS, shake_px=25.0, seed=3)[0], FPS)
    code, text = run_cli(src, "-o", out)
    assert code == 0, text
    m = re.search(r"(\d+) frames held by the crop budget", _summary(text))
    assert m and int(m.group(1)) >= 20, _summary(text)
    frames = read_frames(out)
    assert len(frames) == 60 and min(ring_min(f) for f in frames) >= 15  # held back, never a black edge


# --- options: usage errors, exit 2 ---------------------------------------------------------------

@pytest.mark.parametrize("args,needle", [
    (["--codec", "nosuchcodec"], "unknown or unavailable video encoder 'nosuchcodec'"),
    (["--size", "12x"], "'12x' is not WIDTHxHEIGHT"),
    (["--size", "0x10"], "'0x10' is not WIDTHxHEIGHT"),
    (["--crop", "-5"], "-5 is not between 0 and 50"),
    (["--live", "--smoother", "gaussian"], "need a causal smoother"),
], ids=["codec", "size-12x", "size-0x10", "negative-crop", "live-gaussian"])
def test_bad_options_are_usage_errors(tmp_path, sample, args, needle):
    out = tmp_path / "out.mp4"
    code, text = run_cli(sample, "-o", out, *args)
    assert code == 2
    assert "Traceback" not in text
    errors = [ln for ln in text.splitlines() if ln.startswith("Error:")]
    assert len(errors) == 1 and needle in errors[0], text
    assert not out.exists()


# --- output safety -------------------------------------------------------------------------------

def _same(d, src):
    return src


def _dotted(d, src):
    (d / "sub").mkdir(exist_ok=True)
    return f"{d}/sub/../{src.name}"


def _symlink(d, src):
    os.symlink(src, d / "link.mp4")
    return d / "link.mp4"


def _hardlink(d, src):
    os.link(src, d / "hard.mp4")
    return d / "hard.mp4"


@pytest.mark.parametrize("spell", [_same, _dotted, _symlink, _hardlink], ids=["same", "dotted", "symlink", "hardlink"])
def test_never_overwrites_the_input(tmp_path, sample, spell):
    src = tmp_path / "in.mp4"
    shutil.copy(sample, src)
    before = sha(src)
    target = spell(tmp_path, src)
    code, text = run_cli(src, "-o", target, "-y", "-q")
    assert code == 1 and "output is the input file" in one_line_error(text)
    assert sha(src) == before and leftovers(tmp_path) == []


def test_existing_output_is_replaced_only_with_y(tmp_path, sample):
    out = tmp_path / "out.mp4"
    out.write_bytes(b"keep me")
    code, text = run_cli(sample, "-o", out, "-q")
    assert code == 1 and one_line_error(text) == f"stabilize: error: {out}: already exists (use -y to overwrite)"
    assert out.read_bytes() == b"keep me"
    assert run_cli(sample, "-o", out, "-q", "-y")[0] == 0
    assert probe(out)["frames"] == 60


@pytest.mark.parametrize("where", ["nodir/out.mp4", "nodir/../out.mp4"])
def test_missing_output_folder(tmp_path, sample, where, monkeypatch):
    # ``nodir/..`` tidies away on paper, but the kernel needs nodir to exist.
    monkeypatch.chdir(tmp_path)
    code, text = run_cli(sample, "-o", where, "-q")
    parent = os.path.dirname(where)
    assert code == 1 and one_line_error(text) == f"stabilize: error: {parent}: output folder does not exist"
    assert os.listdir(tmp_path) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc is Linux")
def test_folder_that_refuses_new_files(tmp_path, sample):
    # /proc refuses new files even to root, for whom every mode bit says yes.
    code, text = run_cli(sample, "-o", "/proc/out.mp4", "-q")
    assert code == 1 and one_line_error(text).startswith("stabilize: error: /proc: cannot create the output there")


def _file_size_limit(limit: int):
    def set_limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return set_limit


def test_full_disk_fails_cleanly_and_keeps_the_old_output(tmp_path, sample):
    # A file-size limit stands in for a full disk: writes past it fail with EFBIG.
    out = tmp_path / "out.mp4"
    out.write_bytes(b"previous result")
    limit = os.path.getsize(sample) // 3  # the output is about as large as the input
    res = subprocess.run([sys.executable, "-m", "stabcli", str(sample), "-o", str(out), "-y", "-q"],
                         capture_output=True, text=True, timeout=60, preexec_fn=_file_size_limit(limit))
    assert res.returncode == 1, res.stderr
    line = one_line_error(res.stderr)
    assert line == (f"stabilize: error: {out}: write failed (file too large: a file-size limit (ulimit -f) or the "
                    f"file system's maximum); {out} left as it was")
    assert out.read_bytes() == b"previous result" and leftovers(tmp_path) == []


def test_file_size_limit_does_not_kill_an_embedding_program(tmp_path, sample):
    # CPython ignores SIGXFSZ, so the CLI test above cannot tell; a program that
    # embeds stabcli may have the default action (kill). The library must not die.
    out = tmp_path / "out.mp4"
    script = ("import signal, sys\n"
              "signal.signal(signal.SIGXFSZ, signal.SIG_DFL)\n"
              "from stabcli.errors import StabError\n"
              "from stabcli.run import stabilize_file\n"
              "try:\n"
              f"    stabilize_file({str(sample)!r}, {str(out)!r})\n"
              "except StabError as e:\n"
              "    print(e); sys.exit(1)\n")
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                         preexec_fn=_file_size_limit(os.path.getsize(sample) // 3))
    assert res.returncode == 1, (res.returncode, res.stderr)  # -SIGXFSZ if killed
    assert "write failed (file too large" in res.stdout
    assert not out.exists() and leftovers(tmp_path) == []
    assert signal.getsignal(signal.SIGXFSZ) is not None  # (the test process is untouched)


def test_dev_null_is_written_not_replaced(sample):
    # A device is a stream, not a file to replace: no -y needed, and renaming a
    # finished partial file onto it would turn /dev/null into a regular file.
    code, text = run_cli(sample, "-o", os.devnull, "-q")
    assert code == 0, text
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)
    assert leftovers(os.path.dirname(os.devnull)) == []


def test_fifo_receives_the_stream(tmp_path, sample):
    fifo = tmp_path / "player.fifo"
    os.mkfifo(fifo)
    got = {}

    def player():  # what `ffplay player.fifo` would see
        with av.open(str(fifo)) as c:
            got["frames"] = sum(1 for _ in c.decode(video=0))

    t = threading.Thread(target=player)
    t.start()
    code, text = run_cli(sample, "-o", fifo, "-q")
    t.join(timeout=60)
    assert code == 0, text
    assert got.get("frames") == 60  # NUT by default, as for stdout
    assert stat.S_ISFIFO(os.stat(fifo).st_mode) and leftovers(tmp_path) == []
