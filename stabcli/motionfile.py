"""The motion of a clip as a file: vid.stab's ``.trf``, for stabcli.

``stabcli detect in.mp4 -o motion.json`` runs the first pass once (features,
tracking, robust fit) and writes what it found; ``stabilize in.mp4 -o out.mp4
--motion-file motion.json --smoother l1`` plans and renders from it without
tracking again, so several smoothers or crops can be tried on a long clip in
seconds. The one-command two-pass run goes through the same
:func:`dumps` / :func:`loads` pair, so both ways render the same frames.

Format (version 1): one JSON object (``.json``, or gzip-compressed ``.json.gz``)::

    {"format": "stabcli-motion", "version": 1,
     "stabcli": "0.1.0", "input": "in.mp4", "width": 1280, "height": 720, "fps": 29.97,
     "frames": 3, "analysis": {"model": "similarity", "analysis_width": 640, ...},
     "columns": ["dx_px", "dy_px", "da_rad", "ds_log", "dt_s", "time_s", "method", "features",
                 "tracked", "inliers", "failure", "scene_cut", "fixed_share"],
     "rows": [[0.0, 0.0, 0.0, 0.0, 0.0333, 0.0, "first", 200, 0, 0, null, false, 0.0], ...]}

``dx_px dy_px da_rad ds_log`` is the motion *from the previous frame to this
one*, in full-resolution centred coordinates (:mod:`stabcli.geometry`);
``dt_s`` the time step the smoother used; ``time_s`` the frame's timestamp
(``null`` when it had none), which the render pass checks frame by frame;
``failure`` why the tracker fell back (``null`` when it did not);
``fixed_share`` the share of the frame found fixed to the camera and left out
of the fit (``--auto-ignore``; a file from before that column reads as 0). Numbers are
written with Python's shortest round-trip repr, so reading gives back exactly
what was measured. A reader refuses a file of another format or a newer version.

``max_frames`` (only in a file `stabcli detect --max-frames N` wrote) is that
N: a file with N rows then covers only the input's first N frames, and a run
that would go further is refused before its first frame.

Every number is finite (JSON has no NaN; a failed estimate or a scene cut is
a zero motion with its ``failure``), and a motion stays within what two
overlapping pictures can show (:func:`implausible`): a file with any other
value is refused as damaged, never smoothed into a flat picture.
"""

from __future__ import annotations

import gzip
import json
import math
import os
import zlib
from dataclasses import asdict, dataclass

import numpy as np

from .errors import SettingError, StabError
from .motion import MotionEstimate


@dataclass
class MotionPass:
    """Pass 1: the motion into every frame of a clip, and nothing else."""

    fps: float
    size: tuple[int, int]
    estimates: list[MotionEstimate]
    dts: list[float]
    times: list[float | None]  # each frame's timestamp (s) as pass 1 read it

    def __len__(self) -> int:
        return len(self.estimates)

    def matches(self, index: int, time_s: float | None) -> bool:
        """Is frame ``index`` of a later pass (at ``time_s``) the frame this pass saw there?"""
        return frame_matches(self.times, index, time_s)

    @property
    def raw(self) -> np.ndarray:
        """The raw camera path: the running sum of the motions (``n x 4``)."""
        if not self.estimates:
            return np.zeros((0, 4))
        return np.cumsum([e.params for e in self.estimates], axis=0)


def frame_matches(times: list[float | None], index: int, time_s: float | None) -> bool:
    """Is frame ``index`` at ``time_s`` the frame a first pass saw there (``times``: its timestamps)?"""
    if index >= len(times):
        return False
    t = times[index]
    seen = t is not None and t == t
    now = time_s is not None and time_s == time_s
    return (not seen and not now) or (seen and now and abs(t - time_s) < 1e-6)


FORMAT = "stabcli-motion"
VERSION = 1
COLUMNS = ("dx_px", "dy_px", "da_rad", "ds_log", "dt_s", "time_s", "method", "features", "tracked", "inliers",
           "failure", "scene_cut", "fixed_share")
#: Columns a file of this version may lack (written by an older stabcli): their value then.
OPTIONAL = {"fixed_share": 0.0}


def _analysis(config) -> dict:
    """The settings the motion depends on: a file measured with others is not this run's motion."""
    motion = {k: (v.value if hasattr(v, "value") else v) for k, v in asdict(config.motion).items()}
    # As JSON gives them back (tuples are lists there), so a file compares equal to its own settings.
    return json.loads(json.dumps({**motion, **asdict(config.features)}))


def dumps(motion, config, input_name: str, max_frames: int | None = None) -> bytes:
    """A :class:`MotionPass` as the file's bytes (see the module docstring).

    ``max_frames`` is the limit the motion was measured under (``stabcli detect
    --max-frames``), recorded so that a run past it can be refused.
    """
    from . import __version__

    rows = []
    for est, dt, t in zip(motion.estimates, motion.dts, motion.times):
        dx, dy, da, ds = (float(v) for v in est.params)
        time_s = None if t is None or t != t else float(t)
        rows.append([dx, dy, da, ds, float(dt), time_s, est.method, int(est.features), int(est.tracked),
                     int(est.inliers), est.failure, bool(est.scene_cut), float(est.fixed_share)])
    doc = {"format": FORMAT, "version": VERSION, "stabcli": __version__, "input": input_name,
           "width": int(motion.size[0]), "height": int(motion.size[1]), "fps": float(motion.fps),
           "frames": len(rows), "analysis": _analysis(config), "columns": list(COLUMNS), "rows": rows}
    if max_frames is not None:
        doc["max_frames"] = int(max_frames)
    return json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()


def loads(data: bytes, name: str = "motion file"):
    """The :class:`MotionPass` and the header (everything but the rows) of a file's bytes."""
    if data[:2] == b"\x1f\x8b":
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error):  # cut off (EOFError) or not gzip past its magic (BadGzipFile)
            raise StabError(f"{name}: damaged motion file (its gzip data is cut off or corrupt)") from None
    try:
        doc = json.loads(data)
    except (ValueError, UnicodeDecodeError, RecursionError):  # RecursionError: lists nested a thousand deep
        raise StabError(f"{name}: not a stabcli motion file (not JSON)") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise StabError(f"{name}: not a stabcli motion file (made by `stabcli detect`)")
    if not _is_int(doc.get("version")):
        raise StabError(f"{name}: damaged motion file (its version is {doc.get('version')!r}, not a number)")
    if doc["version"] > VERSION:
        raise StabError(f"{name}: motion file version {doc.get('version')} is newer than this stabcli reads "
                        f"({VERSION}); upgrade stabcli or run `stabcli detect` again")
    try:
        cols = {c: i for i, c in enumerate(doc["columns"])}
        estimates, dts, times = [], [], []
        for r in doc["rows"]:
            params = np.array([_number(r[cols[c]]) for c in COLUMNS[:4]], float)
            extra = {k: _number(r[cols[k]]) if k in cols else v for k, v in OPTIONAL.items()}
            estimates.append(MotionEstimate(params, _text(r[cols["method"]]), _count(r[cols["features"]]),
                                            _count(r[cols["tracked"]]), _count(r[cols["inliers"]]),
                                            _text(r[cols["failure"]], none=True), _flag(r[cols["scene_cut"]]),
                                            **extra))
            dts.append(_number(r[cols["dt_s"]]))
            t = r[cols["time_s"]]
            times.append(None if t is None else _number(t))
        motion = MotionPass(_number(doc["fps"]), (_count(doc["width"]), _count(doc["height"])), estimates, dts,
                            times)
        declared = doc["frames"]
        if not isinstance(doc.get("analysis", {}), dict):
            raise TypeError("analysis")
    except (KeyError, IndexError, TypeError, ValueError, OverflowError):
        raise StabError(f"{name}: damaged motion file (a row or a header field is missing or of the wrong "
                        f"kind)") from None
    why = implausible(motion)
    if why is None and declared != len(motion):
        why = f"its header says {declared} frames, it holds {len(motion)}"
    if why is not None:
        raise StabError(f"{name}: damaged motion file ({why})")
    header = {k: v for k, v in doc.items() if k != "rows"}
    return motion, header


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v) -> float:
    """A JSON number as written (``"30"`` or ``true`` is damage, not a number)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(v)
    return float(v)


def _count(v) -> int:
    if not _is_int(v) or not 0 <= v < 2**31:
        raise ValueError(v)
    return v


def _text(v, none: bool = False) -> str | None:
    if (v is None and none) or isinstance(v, str):
        return v
    raise TypeError(v)


def _flag(v) -> bool:
    if not isinstance(v, bool):  # "yes" was taken as true, and changed the output's frames
        raise TypeError(v)
    return v


#: The largest change of scale a row may hold between two frames (ln 2: twice the size). The
#: estimator refuses far less (``max_scale_change``); this only tells a measure from damage.
MAX_LOG_SCALE = math.log(2.0)
#: The highest frame rate a file may declare: past a high-speed camera's (1e308 was taken).
MAX_FPS = 100_000.0
#: The longest time step between two frames of one clip that a row may hold (s): a day.
MAX_DT_S = 86400.0


def implausible(motion: MotionPass) -> str | None:
    """Why ``motion`` cannot have been measured (a number a frame pair cannot give), or None.

    A shift of more than the picture's width (height) leaves two pictures
    nothing in common to measure it on; a turn past half a turn or a zoom past
    twice is no motion between neighbours either. NaN, infinities and values
    such as 1e300 (a damaged or hand-edited file) would make every smoother's
    path, and so every picture, NaN.
    """
    w, h = motion.size
    if not (w > 0 and h > 0 and 0 < motion.fps <= MAX_FPS):
        return f"frame size {w}x{h} at {motion.fps:g} fps"
    bounds = np.array([w, h, math.pi, MAX_LOG_SCALE])
    for i, (est, dt, t) in enumerate(zip(motion.estimates, motion.dts, motion.times)):
        p = np.asarray(est.params, float)
        bad = [(COLUMNS[k], p[k]) for k in range(4) if not abs(p[k]) <= bounds[k]]  # `not <=`: NaN fails too
        if not 0 <= dt <= MAX_DT_S:
            bad.append(("dt_s", dt))
        if t is not None and not math.isfinite(t):
            bad.append(("time_s", t))
        if not 0 <= est.fixed_share <= 1:
            bad.append(("fixed_share", est.fixed_share))
        if bad:
            return f"row {i}: " + ", ".join(f"{k} {float(v):g}" for k, v in bad) + " is out of range"
    return None


def write_motion(target, motion, config, input_name: str, max_frames: int | None = None) -> None:
    """Write the file through the output rule (``target``: a :class:`~stabcli.io.target.Target`)."""
    data = dumps(motion, config, input_name, max_frames)
    target.write_bytes(gzip.compress(data, mtime=0) if target.path.endswith(".gz") else data)


def read_motion(path: str, config, info, max_frames: int | None = None) -> object:
    """Load ``path`` for a run of ``config`` on an input described by ``info`` (a StreamInfo); refuse a mismatch.

    ``max_frames`` is the run's limit: a file measured on fewer frames (``stabcli
    detect --max-frames``) is refused for a run that would go past them.
    """
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as e:
        raise StabError(f"{path}: cannot read the motion file ({e.strerror or e})") from None
    motion, header = loads(data, path)
    if (header["width"], header["height"]) != (info.width, info.height):
        raise StabError(f"{path}: measured on {header['width']}x{header['height']} pictures, the input is "
                        f"{info.width}x{info.height}; run `stabcli detect` on this input")
    differ = [k for k, v in _analysis(config).items() if header.get("analysis", {}).get(k, v) != v]
    if differ:
        raise StabError(f"{path}: measured with other motion settings ({', '.join(differ)}); give the same "
                        f"--motion/--analysis-width as `stabcli detect` had, or detect again")
    _check_covers(path, motion, header, max_frames)
    return motion


def _check_covers(path: str, motion: MotionPass, header: dict, max_frames: int | None) -> None:
    """Refuse a file cut short by detect's ``--max-frames`` for a run that goes further.

    Only a file that says so is refused up front: one that ended with its
    input covers all of it, whatever the container declares (a truncated
    file declares more than it holds). A run that still runs out of motion
    (another input) stops there with an error (:mod:`stabcli.job`).
    """
    cut = header.get("max_frames")
    n = len(motion)
    if isinstance(cut, int) and n >= cut and (max_frames is None or max_frames > n):
        raise SettingError(f"{path}: covers only the first {n} frames (`stabcli detect --max-frames {cut}`); "
                           f"give --max-frames {n} or detect the whole input")


def motion_file_name(path: str) -> bool:
    """Does ``path`` name a motion file (``.json`` or ``.json.gz``)?"""
    name = os.path.basename(path).lower()
    return name.endswith(".json") or name.endswith(".json.gz")
