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
    line = one_line_error(text)  # no usage block: the one line a script reads, with where to look
    assert line.startswith("stabilize: error: ") and needle in line and "stabilize --help" in line, text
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
              "from stabcli.job import stabilize_file\n"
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


# --- every setting checked before the first frame ------------------------------------------------

def stab(*args, timeout=60, **kw) -> subprocess.CompletedProcess:
    """``stabilize ARGS`` as a user runs it: its own process, stderr as text, bounded in time."""
    return subprocess.run([sys.executable, "-m", "stabcli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kw)


def refused(res: subprocess.CompletedProcess, code: int = 2) -> str:
    """The one error line of a run that must have been refused with ``code``."""
    assert res.returncode == code, (res.returncode, res.stderr)
    line = one_line_error(res.stderr)
    assert line.startswith("stabilize: error: "), line
    return line


@pytest.mark.parametrize("args,needle", [
    (["--smoothing", "nan"], "'--smoothing': 'nan' is not a finite number"),
    (["--max-zoom", "nan"], "'--max-zoom': 'nan' is not a finite number"),
    (["--fps", "nan"], "'--fps': 'nan' is not a finite number"),
    (["--smoothing", "inf"], "'--smoothing': inf is not in the range"),
    (["--crop", "nan"], "nan is not between 0 and 50"),
], ids=["smoothing-nan", "max-zoom-nan", "fps-nan", "smoothing-inf", "crop-nan"])
def test_non_finite_numbers_are_refused(tmp_path, sample, args, needle):
    before = sha(sample)
    out = tmp_path / "out.mp4"
    line = refused(stab(sample, "-o", out, *args))
    assert needle in line and "stabilize --help" in line
    assert sha(sample) == before and not out.exists() and leftovers(tmp_path) == []


def test_the_library_config_refuses_nan_by_name():
    from stabcli.config import FeatureConfig, RenderConfig, SmoothingConfig

    for make, needle in [(lambda: SmoothingConfig(time_constant_s=float("nan")), "time constant s must be finite"),
                         (lambda: RenderConfig(max_zoom=float("nan")), "max zoom must be finite"),
                         (lambda: RenderConfig(crop_percent=float("inf")), "crop percent must be finite"),
                         (lambda: FeatureConfig(quality_level=float("nan")), "quality level must be finite")]:
        with pytest.raises(ValueError, match=needle.replace("must be", "must be a")):
            make()


@pytest.mark.parametrize("args,needle", [
    (["-crf", "18"], "-crf: stabilize's long options take two dashes: --crf 18"),
    (["-preset", "fast"], "--preset fast"),
    (["-c:v", "libx265"], "-c:v is FFmpeg's spelling; stabilize's is --codec libx265"),
    (["-an"], "stabilize's is --no-audio"),
    (["-q:v", "2"], "stabilize's quality setting is --crf"),
    (["-b:v", "2M"], "not a bitrate: use --crf"),
], ids=["crf", "preset", "c:v", "an", "q:v", "b:v"])
def test_ffmpeg_spellings_get_the_stabcli_one(tmp_path, sample, args, needle):
    out = tmp_path / "out.mp4"
    line = refused(stab(sample, "-o", out, *args))
    assert needle in line, line
    assert not out.exists()


def test_dash_i_gets_the_stabcli_spelling(tmp_path, sample):
    out = tmp_path / "out.mp4"
    line = refused(stab("-i", sample, "-o", out))
    assert f"-i: stabilize takes its input without -i: stabilize {sample} -o OUT" in line
    assert not out.exists()


def has_encoder(name: str) -> bool:
    return name in av.codecs_available


@pytest.mark.parametrize("out,args,needle", [
    ("x.xyz", [], "-o {out}: no video container is known for the extension .xyz; use .mp4"),
    ("noext", [], "-o {out}: no extension to choose the container by; add one (.mp4"),
    ("x.jpg", [], "-o {out}: the image2 muxer writes pictures or segments, not one video file"),
    ("x.mp4", ["--preset", "turbo"], "--preset turbo: libx264 has no such preset (its presets: ultrafast,"),
    ("x.mp4", ["--codec", "libvpx-vp9", "--preset", "fast"], "--preset fast: libvpx-vp9 has no presets"),
    ("x.webm", ["--codec", "libx264"], "the webm container cannot hold libx264; leave --codec out (libvpx-vp9"),
    ("x.mkv", ["--codec", "ffv1", "--crf", "3"], "--crf 3: ffv1 has no quality setting to map it to"),
    ("x.mp4", ["--crf", "60"], "--crf 60: libx264 takes 0 to 51"),
    ("x.mp4", ["--compare", "c.xyz"], "--compare c.xyz: no video container is known for the extension .xyz"),
    ("x.mp4", ["--smoother", "l1", "--preset", "turbo"], "--preset turbo: libx264 has no such preset"),
    # Only containers that hold the encoder are suggested: never the one refused.
    ("x.mkv", ["--codec", "png"], "-o x.mkv: the matroska container cannot hold png; write .mp4 or .mov instead"),
    ("x.mp4", ["--codec", "qtrle"], "-o x.mp4: the mp4 container cannot hold qtrle; write .mov instead"),
], ids=["unknown-ext", "no-ext", "image", "preset", "preset-vp9", "webm-h264", "crf-lossless", "crf-range",
        "compare-ext", "two-pass", "mkv-png", "mp4-qtrle"])
def test_outputs_that_cannot_work_are_refused_before_the_first_frame(tmp_path, sample, monkeypatch, out, args,
                                                                       needle):
    monkeypatch.chdir(tmp_path)
    before = sha(sample)
    line = refused(stab(sample, "-o", out, *args))
    assert needle.format(out=out) in line, line
    assert sha(sample) == before and sorted(os.listdir(tmp_path)) == []  # nothing written, not even a partial file


@pytest.mark.skipif(not has_encoder("libx265"), reason="no libx265 in this FFmpeg")
def test_x265_preset_is_checked_too(tmp_path, sample):
    line = refused(stab(sample, "-o", tmp_path / "x.mp4", "--codec", "libx265", "--preset", "turbo"))
    assert "--preset turbo: libx265 has no such preset" in line
    assert os.listdir(tmp_path) == []


def test_raw_stdout_refuses_a_crf_it_would_ignore(sample):
    line = refused(stab(sample, "-o", "-", "--crf", "18"))
    assert line.endswith("--crf 18: rawvideo stores pictures uncompressed (add --codec libx264 to encode)")


def test_mp4_on_stdout_is_written_fragmented(sample):
    import io

    res = subprocess.run([sys.executable, "-m", "stabcli", str(sample), "-o", "-", "--format", "mp4", "-q"],
                         capture_output=True, timeout=60)
    assert res.returncode == 0 and res.stderr == b"", res.stderr
    with av.open(io.BytesIO(res.stdout)) as c:  # what `| ffplay -` reads
        assert sum(1 for _ in c.decode(video=0)) == 60
        assert [s.codec_context.name for s in c.streams.audio] == ["aac"]


def test_an_encoder_without_crf_gets_it_as_a_quantiser_and_says_so(tmp_path, sample):
    sizes = {}
    for crf in (5, 40):
        out = tmp_path / f"q{crf}.mp4"
        res = stab(sample, "-o", out, "--codec", "mpeg4", "--crf", crf, "-q")
        assert res.returncode == 0, res.stderr
        q = 1 if crf == 5 else 31
        assert one_line_error(res.stderr) == (f"stabilize: warning: --crf {crf}: mpeg4 has no crf; mapped to its "
                                              f"quantiser -q:v {q} (1 best, 31 worst)")
        assert probe(out)["frames"] == 60
        sizes[crf] = os.path.getsize(out)
    assert sizes[5] > 3 * sizes[40]  # the setting is obeyed, not ignored


def test_crf_to_quantiser_follows_the_h264_step_size():
    from stabcli.io.encoding import crf_to_qscale

    assert [crf_to_qscale(c) for c in (0, 12, 18, 20, 30, 40, 51)] == [1, 1, 2, 3, 10, 31, 31]


@pytest.mark.skipif(not has_encoder("libvpx-vp9"), reason="no libvpx-vp9 in this FFmpeg")
def test_webm_gets_vp9_and_says_so(tmp_path, sample):
    out = tmp_path / "out.webm"
    res = stab(sample, "-o", out, timeout=120)
    assert res.returncode == 0, res.stderr
    assert (f"stabilize: note: -o {out}: webm holds no H.264; encoding libvpx-vp9 (--codec changes it)"
            in res.stderr.splitlines())
    with av.open(str(out)) as c:
        assert c.streams.video[0].codec_context.name == "vp9"
        assert sum(1 for _ in c.decode(video=0)) == 60


def test_rtmp_output_is_flv_as_ffmpeg_sends_it(sample):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"rtmp://127.0.0.1:{port}/live/test"
    got: dict = {}

    def server():  # what an RTMP ingest (nginx-rtmp, a streaming service) receives
        try:
            with av.open(url, format="flv", options={"listen": "1"}, timeout=20) as c:
                v = c.streams.video[0]
                got["codec"], got["frames"] = v.codec_context.name, 0
                try:
                    for packet in c.demux(v):
                        got["frames"] += len(packet.decode())
                except av.error.FFmpegError:
                    pass  # the sender hung up: what it sent is in
                got["frames"] += len(v.codec_context.decode(None))
        except Exception as e:  # reported by the assertion below
            got["error"] = repr(e)

    t = threading.Thread(target=server, daemon=True)
    t.start()
    res = None
    for _ in range(50):  # until the listener is up
        res = stab(sample, "-o", url, "-q")
        if "Connection refused" not in res.stderr:
            break
        import time

        time.sleep(0.1)
    t.join(timeout=30)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert got == {"codec": "h264", "frames": 60}


def _raw_nut(path, width: int, height: int, n: int = 10):
    """A NUT file of raw BGR pictures of any size: H.264 cannot even hold 1x1."""
    rng = np.random.default_rng(5)
    with av.open(str(path), "w") as c:
        s = c.add_stream("rawvideo", rate=30)
        s.width, s.height, s.pix_fmt = width, height, "bgr24"
        for i in range(n):
            vf = av.VideoFrame.from_ndarray(rng.integers(0, 255, (height, width, 3), np.uint8), format="bgr24")
            vf.pts, vf.time_base = i, Fraction(1, 30)
            for p in s.encode(vf):
                c.mux(p)
    return path


@pytest.mark.parametrize("size", [(1, 1), (1, 100), (100, 1)], ids=["1x1", "1x100", "100x1"])
def test_pictures_too_small_to_measure_are_refused(tmp_path, size):
    src = _raw_nut(tmp_path / "thin.nut", *size)
    before = sha(src)
    out = tmp_path / "out.mp4"
    line = refused(stab(src, "-o", out), code=1)  # the input, not a setting: exit 1 as for other bad inputs
    w, h = size
    assert line == f"stabilize: error: {src}: the picture is {w}x{h} pixels, too small to stabilize (at least 2x2)"
    assert sha(src) == before and not out.exists() and leftovers(tmp_path) == []


def test_the_smallest_picture_is_stabilized(tmp_path):
    src = _raw_nut(tmp_path / "two.nut", 2, 2)
    out = tmp_path / "out.mp4"
    res = stab(src, "-o", out, "-q")
    assert res.returncode == 0, res.stderr
    assert probe(out)["frames"] == 10


@pytest.fixture()
def clips(tmp_path, sample):
    d = tmp_path / "clips"
    d.mkdir()
    for name in ("a.mp4", "b.mp4"):
        shutil.copy(sample, d / name)
    return d


def test_several_inputs_into_a_file_name_are_refused(tmp_path, clips, monkeypatch):
    monkeypatch.chdir(tmp_path)
    line = refused(stab(clips / "a.mp4", clips / "b.mp4", "-o", "out.mp4"))
    assert line.startswith("stabilize: error: -o out.mp4: several inputs need an output folder, not a video file")
    assert not (tmp_path / "out.mp4").exists()  # no folder called out.mp4 either


def test_empty_suffix_into_the_inputs_folder_is_refused(clips):
    before = {n: sha(clips / n) for n in os.listdir(clips)}
    for spec in (clips, clips / "a.mp4"):
        line = refused(stab(spec, "-o", f"{clips}/", "--suffix", ""))
        assert f"{clips / 'a.mp4'}: its output would be the file itself" in line and "--suffix" in line
    assert {n: sha(clips / n) for n in os.listdir(clips)} == before  # and nothing else appeared


def test_batch_extension_is_checked_before_any_file(tmp_path, clips):
    out = tmp_path / "out"
    line = refused(stab(clips, "-o", f"{out}/", "--ext", "xyz"))
    assert "--ext xyz: no video container is known for the extension .xyz" in line
    assert not out.exists()


@pytest.mark.parametrize("codec", ["libx265", "libsvtav1"])
def test_quiet_means_quiet_with_any_encoder(tmp_path, sample, codec):
    if not has_encoder(codec):
        pytest.skip(f"no {codec} in this FFmpeg")
    env = {k: v for k, v in os.environ.items() if k != "SVT_LOG"}
    res = stab(sample, "-o", tmp_path / "out.mkv", "--codec", codec, "-q", env=env, timeout=180)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert probe(tmp_path / "out.mkv")["frames"] == 60


@pytest.mark.skipif(not has_encoder("libx265"), reason="no libx265 in this FFmpeg")
def test_quiet_batch_workers_are_quiet_too(tmp_path, clips):
    env = {k: v for k, v in os.environ.items() if k != "SVT_LOG"}
    res = stab(clips, "-o", f"{tmp_path}/out/", "--codec", "libx265", "--jobs", "2", "-q", env=env, timeout=180)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert sorted(os.listdir(tmp_path / "out")) == ["a_stab.mp4", "b_stab.mp4"]


@pytest.mark.parametrize("name", ["pipe:0", "file:take1.mp4", "rtsp:cam.mp4"])
def test_local_names_that_look_like_protocols_are_files(tmp_path, sample, monkeypatch, name):
    monkeypatch.chdir(tmp_path)
    shutil.copy(sample, tmp_path / name)
    res = stab(name, "-o", "out.mp4", "-q", stdin=subprocess.DEVNULL)  # pipe:0 must not read stdin
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert probe(tmp_path / "out.mp4")["frames"] == 60
    assert sha(tmp_path / name) == sha(sample)


def test_a_file_url_is_answered_with_the_path(tmp_path, sample):
    out = tmp_path / "out.mp4"
    line = refused(stab(f"file:{sample}", "-o", out), code=1)
    assert line.endswith(f"file:{sample}: no such file (for a local file give its path itself, without file:)")
    assert not out.exists()


@pytest.fixture(scope="module")
def streamable(tmp_path_factory, small):
    """The sample as Matroska: what is piped (an MP4 with its index at the end cannot be read from a pipe)."""
    path = tmp_path_factory.mktemp("streamable") / "clip.mkv"
    write_clip(str(path), small, FPS, audio=True)
    return path


def test_fifo_input_is_read_as_a_stream(tmp_path, streamable):
    sample = streamable
    fifo = tmp_path / "feed.fifo"
    os.mkfifo(fifo)

    def feed():
        with open(fifo, "wb") as f:
            f.write(Path(sample).read_bytes())

    t = threading.Thread(target=feed, daemon=True)
    t.start()
    out = tmp_path / "out.mp4"
    res = stab(fifo, "-o", out, "-q")
    t.join(timeout=10)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert probe(out)["frames"] == 60


def test_dev_stdin_from_a_pipe(tmp_path, streamable):
    sample = streamable
    out = tmp_path / "out.mp4"
    with open(sample, "rb") as f:
        cat = subprocess.Popen(["cat"], stdin=f, stdout=subprocess.PIPE)
        res = stab("/dev/stdin", "-o", out, "-q", stdin=cat.stdout)
        cat.stdout.close()
        cat.wait(timeout=10)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert probe(out)["frames"] == 60


@pytest.mark.skipif(shutil.which("bash") is None, reason="process substitution is bash's")
def test_process_substitution_input(tmp_path, streamable):
    sample = streamable
    out = tmp_path / "out.mp4"
    cmd = f"{sys.executable} -m stabcli <(cat {sample}) -o {out} -q"
    res = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert probe(out)["frames"] == 60


def test_two_passes_over_a_fifo_are_refused(tmp_path, streamable):
    sample = streamable
    fifo = tmp_path / "feed.fifo"
    os.mkfifo(fifo)
    t = threading.Thread(target=lambda: open(fifo, "wb").write(Path(sample).read_bytes()), daemon=True)
    t.start()
    res = stab(fifo, "-o", tmp_path / "out.mp4", "--smoother", "l1")
    line = refused(res, code=2)
    assert "reads the input twice; give it a file" in line
    if t.is_alive():  # let the writer finish, whatever was read
        with open(fifo, "rb") as f:
            f.read()
    t.join(timeout=10)


# --- progress: one bar per pass, each drawn complete once ----------------------------------------

def bar_states(stderr: str) -> list[str]:
    """Every state a progress bar was drawn in (tqdm separates them with carriage returns)."""
    return [s.strip() for s in re.split(r"[\r\n]", stderr) if "frame/s]" in s or "file/s]" in s or "s/file]" in s]


def test_two_pass_bars_name_their_pass_and_end_once_each(tmp_path, sample):
    res = stab(sample, "-o", tmp_path / "out.mp4", "--smoother", "l1", timeout=120)
    assert res.returncode == 0, res.stderr
    states = bar_states(res.stderr)
    assert states and all("pass 1/2 (motion)" in s or "pass 2/2 (warp)" in s for s in states), states
    done = [s for s in states if "100%" in s]
    assert len(done) == 2 and "pass 1/2" in done[0] and "pass 2/2" in done[1], done


def test_batch_bar_ends_once(tmp_path, clips):
    res = stab(clips, "-o", f"{tmp_path}/out/", "--jobs", "1", timeout=120)
    assert res.returncode == 0, res.stderr
    assert len([s for s in bar_states(res.stderr) if s.startswith("batch: 100%")]) == 1, res.stderr


def test_long_names_keep_the_end_that_tells_them_apart(tmp_path, sample):
    from stabcli.cli.display import bar_label

    a, b = "drone_flight_2024_05_12_morning_session_take_1.mp4", "drone_flight_2024_05_12_morning_session_take_2.mp4"
    assert bar_label(a) != bar_label(b) and len(bar_label(a)) == 40 and bar_label(a).endswith("take_1.mp4")
    src = tmp_path / a
    shutil.copy(sample, src)
    res = stab(src, "-o", tmp_path / "out.mp4")
    assert res.returncode == 0, res.stderr
    assert all(s.startswith(bar_label(a) + ":") for s in bar_states(res.stderr))


# --- diagnostics on the command line -------------------------------------------------------------

def test_trace_to_stdout(tmp_path, sample):
    import csv
    import io

    out, plots = tmp_path / "out.mp4", tmp_path / "plots"
    res = stab(sample, "-o", out, "-q", "--transforms", "-", "--plot", plots, timeout=120)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    head, body = res.stdout.split("\n", 1)
    assert head.startswith("# stabcli-trace 1 {")  # what made it, then the rows
    rows = list(csv.DictReader(io.StringIO(body)))
    assert [int(r["frame"]) for r in rows] == list(range(60))
    assert probe(out)["frames"] == 60
    assert "summary.png" in os.listdir(plots)  # drawn from their own copy: stdout cannot be read back


def test_trace_reader_leaving_is_not_the_videos_end(tmp_path, sample):
    out = tmp_path / "out.mp4"
    cmd = [sys.executable, "-m", "stabcli", str(sample), "-o", str(out), "-q", "--transforms", "-"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.readline()  # `| head -1`
    proc.stdout.close()
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0 and err == "", err
    assert probe(out)["frames"] == 60


@pytest.mark.parametrize("args,needle", [
    (["-o", "-", "--transforms", "-"], "--transforms - and -o -: the video and the trace cannot share stdout"),
    (["-o", "OUT", "--plot-format", "svg"], "--plot-format svg: figures are drawn only with --plot DIR"),
], ids=["both-on-stdout", "plot-format-alone"])
def test_diagnostics_options_that_cannot_work(tmp_path, sample, args, needle):
    args = [str(tmp_path / "out.mp4") if a == "OUT" else a for a in args]
    res = stab(sample, *args)
    assert needle in refused(res) and res.stdout == ""
    assert os.listdir(tmp_path) == []


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="/dev/full is Linux")
def test_compare_into_a_full_device_is_a_write_error_not_an_internal_one(tmp_path, sample):
    out = tmp_path / "out.mp4"
    line = refused(stab(sample, "-o", out, "-q", "--compare", "/dev/full"), code=1)
    assert line == "stabilize: error: /dev/full: no space left on device"
    assert probe(out)["frames"] == 60 and leftovers(tmp_path) == []  # the video does not pay for it


@pytest.mark.parametrize("args", [["--size", "10x10"], ["--pix-fmt", "gray"], ["--fps", "0.1"]])
def test_raw_input_options_on_an_input_that_says_its_own_are_refused(tmp_path, args):
    """They were ignored without a word: the run looked as asked and was not."""
    from stabcli.synth import shaky_clip, write_clip

    clip = tmp_path / "in.mp4"
    write_clip(str(clip), shaky_clip(10, (160, 90), 30.0, shake_px=1.0, seed=2)[0], 30.0)
    res = subprocess.run([sys.executable, "-m", "stabcli", str(clip), "-o", str(tmp_path / "o.mp4"), *args],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and f"{args[0]}: for raw input" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "o.mp4").exists()
