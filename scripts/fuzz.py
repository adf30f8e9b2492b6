"""Feed damaged copies of a small clip to the CLI and tally how each run ended.

    python scripts/fuzz.py --count 100 --seed 1

Every variant is a sample clip (H.264 + AAC in MP4, Matroska or MPEG-TS) with
bytes flipped at random offsets, cut short, its header damaged, or a block
zeroed. Each is stabilized by ``python -m stabcli`` in its own process under a
timeout. A run passes when it exits 0 (with an output that decodes) or 1 (with
one line on stderr and no file left behind); anything else -- a traceback,
another exit code, a hang, a corrupt or stray output -- is a finding, printed
with the command that reproduces it.

``tests/test_fuzz.py`` runs a small fixed-seed set of the same variants.
"""

from __future__ import annotations

import argparse
import collections
import os
import random
import re
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

#: Containers the samples are written in: each fails differently when damaged
#: (MP4 needs its index, MKV resyncs on clusters, TS on 188-byte packets).
CONTAINERS = ("mp4", "mkv", "ts")
#: Damage kinds, drawn in turn so every kind appears in any run of 4 or more.
KINDS = ("flip", "truncate", "header", "zero")
TIMEOUT_S = 60.0


@dataclass(frozen=True)
class Variant:
    """One damaged copy: which sample, what was done to it, and the seed that redoes it."""

    name: str
    container: str
    kind: str
    seed: int


@dataclass
class Outcome:
    variant: Variant
    verdict: str  # "ok" (exit 0), "refused" (exit 1), or a finding: "traceback", "exit N", "hang", ...
    detail: str = ""

    @property
    def passed(self) -> bool:
        return self.verdict in ("ok", "refused")


def make_samples(folder: str, frames: int = 45, size: tuple[int, int] = (160, 90)) -> dict[str, bytes]:
    """Bytes of one short shaky clip (H.264 + AAC) per container in :data:`CONTAINERS`.

    x264 on one thread and bit-exact muxing make the samples, and so the variants
    of a seed, the same bytes from run to run (with the same FFmpeg build).
    """
    from stabcli.synth import shaky_clip

    images, _ = shaky_clip(frames, size, 30.0, shake_px=2.0, seed=7)
    samples = {}
    for ext in CONTAINERS:
        path = os.path.join(folder, f"sample.{ext}")
        _encode(path, images, 30)
        with open(path, "rb") as f:
            samples[ext] = f.read()
    return samples


def _encode(path: str, images, fps: int) -> None:
    """H.264 (single-threaded, so deterministic) with a 440 Hz AAC tone, interleaved."""
    import av
    import numpy as np

    # bitexact: no random Matroska UIDs or TS service ids, no encoder version strings.
    with av.open(path, "w", container_options={"fflags": "+bitexact"}) as out:
        v = out.add_stream("libx264", rate=fps)
        v.width, v.height, v.pix_fmt = images[0].shape[1], images[0].shape[0], "yuv420p"
        v.options = {"crf": "20", "preset": "veryfast", "threads": "1", "g": "15"}
        a = out.add_stream("aac", rate=48000, layout="mono")
        done = 0
        for i, img in enumerate(images):
            vf = av.VideoFrame.from_ndarray(img, format="bgr24")
            vf.pts = i
            out.mux(v.encode(vf))
            while done + 1024 <= (i + 1) * 48000 // fps:
                t = (done + np.arange(1024)) / 48000
                af = av.AudioFrame.from_ndarray((0.2 * np.sin(2 * np.pi * 440 * t)).astype(np.float32)[None],
                                                format="fltp", layout="mono")
                af.sample_rate, af.pts = 48000, done
                out.mux(a.encode(af))
                done += 1024
        out.mux(v.encode(None))
        out.mux(a.encode(None))


def damage(data: bytes, kind: str, rng: random.Random) -> bytes:
    """A damaged copy of ``data``.

    ``flip`` XORs 1-40 bytes anywhere past the first 64; ``truncate`` cuts at 5-95 %;
    ``header`` overwrites 1-16 bytes among the first 512 (box sizes, EBML ids, TS sync);
    ``zero`` blanks a block of 188-4096 bytes (a lost network chunk or disk sector).
    """
    b = bytearray(data)
    if kind == "flip":
        for _ in range(rng.randint(1, 40)):
            i = rng.randrange(64, len(b))
            b[i] ^= rng.randint(1, 255)
    elif kind == "truncate":
        del b[int(len(b) * rng.uniform(0.05, 0.95)):]
    elif kind == "header":
        for _ in range(rng.randint(1, 16)):
            b[rng.randrange(0, min(512, len(b)))] = rng.randrange(256)
    elif kind == "zero":
        n = rng.randint(188, 4096)
        i = rng.randrange(0, max(1, len(b) - n))
        b[i:i + n] = bytes(min(n, len(b) - i))
    else:
        raise ValueError(f"unknown damage kind {kind!r}")
    return bytes(b)


def variants(count: int, seed: int) -> list[Variant]:
    """``count`` variants cycling through containers and kinds; ``seed`` fixes the damage."""
    out = []
    for i in range(count):
        container = CONTAINERS[i % len(CONTAINERS)]
        kind = KINDS[(i // len(CONTAINERS)) % len(KINDS)]
        out.append(Variant(f"{i:03d}_{kind}.{container}", container, kind, seed * 100_003 + i))
    return out


def write_variant(v: Variant, samples: dict[str, bytes], folder: str) -> str:
    path = os.path.join(folder, v.name)
    with open(path, "wb") as f:
        f.write(damage(samples[v.container], v.kind, random.Random(v.seed)))
    return path


def _decodes(path: str) -> int:
    """Frames that decode from ``path`` (-1 if it does not open)."""
    import av

    try:
        with av.open(path) as c:
            return sum(1 for _ in c.decode(video=0))
    except Exception:
        return -1


def run_one(v: Variant, samples: dict[str, bytes], folder: str, timeout_s: float = TIMEOUT_S) -> Outcome:
    """Stabilize one variant in a subprocess and judge what a user would see."""
    src = write_variant(v, samples, folder)
    out = os.path.join(folder, f"out_{v.name}.mp4")
    cmd = [sys.executable, "-m", "stabcli", src, "-o", out, "-q", "-y"]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return Outcome(v, "hang", f"no exit after {timeout_s:.0f} s: {' '.join(cmd)}")
    return judge(v, res.returncode, res.stderr, folder, out)


def judge(v: Variant, returncode: int, stderr: str, folder: str, out: str) -> Outcome:
    """Pass exit 0 with an output that decodes, or exit 1 with one clear line and nothing left behind.

    An input that ended early (exit 1, "ended early ... OUT holds the N frames done") keeps its output:
    it passes when exactly those N frames decode from it.
    """
    err = stderr.strip()
    stray = [n for n in os.listdir(folder) if n.startswith(f".{os.path.basename(out).rsplit('.', 1)[0]}.partial")]
    if "Traceback" in err:
        return Outcome(v, "traceback", err.splitlines()[-1])
    if stray:
        return Outcome(v, "partial file left", ", ".join(stray))
    if returncode == 0:
        n = _decodes(out)
        return Outcome(v, "ok", f"{n} frames") if n > 0 else Outcome(v, "bad output", f"{out} does not decode")
    if returncode == 1:
        lines = [ln for ln in err.splitlines() if ln.strip()]
        if len(lines) != 1 or not lines[0].startswith("stabilize: error: "):
            return Outcome(v, "unclear error", " | ".join(lines[-3:]))
        kept = re.search(r": ended early: .* holds the (\d+) frames done$", lines[0])
        if kept:  # an input cut short: the frames that came are kept, and they must be all there
            n = _decodes(out)
            if n != int(kept.group(1)):
                return Outcome(v, "bad output", f"{out}: {n} frames decode, {kept.group(1)} reported")
            return Outcome(v, "ok", f"ended early, {n} frames kept")
        if os.path.exists(out):
            return Outcome(v, "output left on error", out)
        if "internal error" in lines[0]:  # the CLI's catch-all: a bug, however politely put
            return Outcome(v, "internal error", lines[0])
        return Outcome(v, "refused", lines[0].split(": ", 3)[-1])
    return Outcome(v, f"exit {returncode}", err.splitlines()[-1] if err else "")


def run_all(count: int, seed: int, workers: int = 2, folder: str | None = None) -> list[Outcome]:
    """Make the samples, damage them ``count`` ways, and run every variant (``workers`` at a time)."""
    with tempfile.TemporaryDirectory(prefix="stabcli-fuzz-") as tmp:
        folder = folder or tmp
        samples = make_samples(folder)
        with ThreadPoolExecutor(max_workers=workers) as pool:
            return list(pool.map(lambda v: run_one(v, samples, folder), variants(count, seed)))


def tally(outcomes: list[Outcome]) -> str:
    """Counts by verdict and by damage kind, then one line per finding."""
    lines = [f"{len(outcomes)} variants: " + ", ".join(f"{k} {n}" for k, n in
                                                       collections.Counter(o.verdict for o in outcomes).most_common())]
    for kind in KINDS:
        c = collections.Counter(o.verdict for o in outcomes if o.variant.kind == kind)
        if c:
            lines.append(f"  {kind:9s} " + ", ".join(f"{k} {n}" for k, n in sorted(c.items())))
    reasons = collections.Counter(o.detail for o in outcomes if o.verdict == "refused")
    for reason, n in reasons.most_common(6):
        lines.append(f"  refused x{n}: {reason}")
    for o in outcomes:
        if not o.passed:
            lines.append(f"FINDING {o.variant.name} (seed {o.variant.seed}): {o.verdict}: {o.detail}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=100, help="number of damaged variants [100]")
    ap.add_argument("--seed", type=int, default=1, help="seed of the damage [1]")
    ap.add_argument("--workers", type=int, default=2, help="runs at a time [2]")
    ap.add_argument("--keep", metavar="DIR", help="write the variants and outputs here and keep them")
    args = ap.parse_args(argv)
    if args.keep:
        os.makedirs(args.keep, exist_ok=True)
    outcomes = run_all(args.count, args.seed, args.workers, args.keep)
    print(tally(outcomes))
    return 0 if all(o.passed for o in outcomes) else 1


if __name__ == "__main__":
    sys.exit(main())
