"""The per-frame trace as a file (CSV or JSON) or in memory, and back as columns.

One row per output frame, made from a :class:`~stabcli.trace.FrameRecord`.
Conventions are those of :mod:`stabcli.geometry`: a *motion* maps frame t-1
to frame t, the *path* is the running sum of motions, the *correction* is
what was applied to frame t (smoothed path minus raw path, after the crop
budget). Columns, in file order:

=================================================  ==========================================
``frame``, ``time_s``                              output frame index, presentation time (s)
``dx_px dy_px da_rad ds_log``                      raw frame-to-frame motion (``ds_log`` = ln of scale change)
``raw_x_px raw_y_px raw_angle_rad raw_log_scale``  raw camera path (the shaky camera)
``smooth_x_px ... smooth_log_scale``               path the smoother wanted
``corr_x_px ... corr_log_scale``                   correction applied (after the crop limit)
``limit_factor``                                   1 = correction as wanted, < 1 = cut back by the crop budget
``gain_x gain_y gain_angle gain_scale``            Kalman position gain per axis (empty/NaN for other smoothers)
``innov_x_px ... innov_log_scale``                 Kalman innovation (measurement - prediction)
``trust_x trust_y trust_angle``                    share of the motion model's forecast the plan followed, 0..1
                                                   (planner-hp; empty/NaN for smoothers without one)
``features tracked inliers``                       corners tracked from, survived tracking, fitted the motion
``method``                                         ``lk``, ``phase``, ``hold`` or ``first``
``fallback``                                       why the LK estimate failed (empty when it did not)
``scene_cut``                                      1 when the smoother restarted on this frame
=================================================  ==========================================

CSV writes a missing number as ``nan``; JSON (a list of objects, one per
frame) writes it as ``null``. Both are written row by row and flushed, so
memory stays flat over any length of run and the file on disk is complete
and valid after every frame. Into a FIFO, which cannot be sought back in, the
JSON's closing brackets come once, after the last row: its reader gets the
very bytes the file would hold. Like every file stabcli writes, the trace is a
:class:`~stabcli.io.target.Target`: rows go to a hidden partial file that
:meth:`TraceWriter.close` puts in place.
"""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import replace

import numpy as np

from ..errors import StabError
from ..trace import FrameRecord

_AXES = ("x_px", "y_px", "angle_rad", "log_scale")

#: (name, kind) of every column, in file order; kind is int, float, str or bool.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("frame", "int"), ("time_s", "float"),
    ("dx_px", "float"), ("dy_px", "float"), ("da_rad", "float"), ("ds_log", "float"),
    *((f"raw_{a}", "float") for a in _AXES),
    *((f"smooth_{a}", "float") for a in _AXES),
    *((f"corr_{a}", "float") for a in _AXES),
    ("limit_factor", "float"), ("zoom", "float"),
    ("gain_x", "float"), ("gain_y", "float"), ("gain_angle", "float"), ("gain_scale", "float"),
    *((f"innov_{a}", "float") for a in _AXES),
    ("trust_x", "float"), ("trust_y", "float"), ("trust_angle", "float"),
    ("features", "int"), ("tracked", "int"), ("inliers", "int"),
    ("method", "str"), ("fallback", "str"), ("scene_cut", "bool"),
)
NAMES: tuple[str, ...] = tuple(n for n, _ in COLUMNS)
_KIND = dict(COLUMNS)
#: Columns an older trace may lack (read back as NaN).
OPTIONAL = frozenset({"zoom", "trust_x", "trust_y", "trust_angle"})
#: First word of a trace's header (the CSV comment line, the JSON object's ``format``).
TRACE_FORMAT = "stabcli-trace"
TRACE_VERSION = 1


def trace_meta(config=None, info=None) -> dict:
    """What made a trace: stabcli version, the input (name, size, fps, frames), smoother, crop, motion settings.

    Written at the head of every ``--transforms`` file, so ``stabcli plot`` needs
    no re-typed ``--size``/``--crop``. The zoom each frame was rendered with is the
    ``zoom`` column.
    """
    from dataclasses import asdict

    from .. import __version__

    meta: dict = {"stabcli": __version__}
    if info is not None:
        meta.update(input=info.name, width=int(info.width), height=int(info.height), fps=float(info.fps or 0),
                    frames=int(info.frame_count or 0))
    if config is not None:
        meta.update(smoother=config.smoothing.method, smoothing={k: _json_value(v) for k, v in
                                                               asdict(config.smoothing).items()},
                    crop_percent=float(config.render.crop_percent), auto_crop=bool(config.render.auto_crop),
                    max_zoom=config.render.max_zoom, motion=config.motion.model.value,
                    analysis_width=int(config.features.analysis_width))
    return meta


def record_row(rec: FrameRecord) -> dict:
    """One trace row (column name -> plain Python value) from a frame record."""
    row: dict = {"frame": int(rec.index), "time_s": float(rec.time_s)}
    row.update(zip(("dx_px", "dy_px", "da_rad", "ds_log"), map(float, rec.motion[:4])))
    for prefix, vec in (("raw_", rec.raw_path), ("smooth_", rec.smoothed_path), ("corr_", rec.correction),
                        ("innov_", rec.innovation)):
        row.update(zip((prefix + a for a in _AXES), map(float, vec[:4])))
    row["limit_factor"] = float(rec.limit_factor)
    row["zoom"] = float(rec.zoom)
    row.update(zip(("gain_x", "gain_y", "gain_angle", "gain_scale"), map(float, rec.gain[:4])))
    row.update(zip(("trust_x", "trust_y", "trust_angle"), map(float, rec.trust[:3])))
    row.update(features=int(rec.features), tracked=int(rec.tracked), inliers=int(rec.inliers),
               method=str(rec.method), fallback=rec.failure or "", scene_cut=bool(rec.scene_cut))
    return {n: row[n] for n in NAMES}


def trace_columns(rows) -> dict[str, np.ndarray]:
    """Columns (name -> array, one entry per frame) from records or row dicts.

    Numbers are float64 (missing = NaN), counts int64, ``scene_cut`` bool,
    ``method`` and ``fallback`` str arrays.
    """
    rows = [record_row(r) if isinstance(r, FrameRecord) else r for r in rows]
    return {name: _column([r.get(name) for r in rows], kind) for name, kind in COLUMNS}


def _column(values: list, kind: str) -> np.ndarray:
    if kind == "float":
        return np.array([np.nan if v is None or v == "" else float(v) for v in values], dtype=np.float64)
    if kind == "int":
        return np.array([int(float(v)) for v in values], dtype=np.int64)
    if kind == "bool":
        return np.array([v in (True, 1, "1", "true", "True") for v in values], dtype=bool)
    return np.array(["" if v is None else str(v) for v in values], dtype=str)


def trace_format(path: str) -> str:
    """``"csv"`` or ``"json"`` from the file name (``-``, stdout: CSV); StabError for anything else."""
    if str(path) == "-":
        return "csv"  # rows as they come, each line whole: a script can read them as the run goes
    ext = os.path.splitext(str(path))[1].lower()
    if ext not in (".csv", ".json"):
        raise StabError(f"{path}: a trace file must end in .csv or .json")
    return ext[1:]


class TraceRecorder:
    """Tap that keeps the frame records of a run in memory (for plots right after it).

    Tracked points are dropped from the kept records, so memory grows by
    about 1 kB per frame whatever the overlays record.

    Examples
    --------
    >>> rec = TraceRecorder()
    >>> stabilize_file("in.mp4", "out.mp4", taps=[rec])      # doctest: +SKIP
    >>> plot_all(rec.columns(), "plots", title="in.mp4")      # doctest: +SKIP
    """

    needs_tracks = False
    needs_pictures = False  # numbers only: given the pictures as they are (no BGR copy made for it)

    def __init__(self) -> None:
        self.records: list[FrameRecord] = []
        self.info = None

    def start(self, info) -> None:
        self.info = info

    def add(self, record: FrameRecord) -> None:
        """Keep one record; usable as ``Stabilizer(on_frame=recorder.add)``."""
        self.records.append(replace(record, tracks=None) if record.tracks is not None else record)

    def frame(self, record: FrameRecord, source_image=None, output_image=None) -> None:
        self.add(record)

    def close(self) -> None:
        pass

    def columns(self) -> dict[str, np.ndarray]:
        """The records so far as trace columns (see :func:`trace_columns`)."""
        return trace_columns(self.records)


class TraceWriter:
    """Tap that streams one trace row per frame to ``path`` (``.csv`` or ``.json``).

    The (partial) file is created at once, so an unwritable path fails before
    the run starts. Each row is flushed as it is written; :meth:`close` puts
    the file in place, :meth:`abort` removes it.

    Parameters
    ----------
    path : str or Target
        Output file; the extension picks the format. A bare path replaces an
        existing file (library use); the CLI passes a Target checked with the
        run's other outputs.
    """

    needs_tracks = False
    needs_pictures = False  # numbers only: given the pictures as they are (no BGR copy made for it)

    def __init__(self, path, config=None) -> None:
        from ..io.target import Target

        self.target = path if isinstance(path, Target) else Target.single(os.fspath(path), "--transforms")
        self.path = self.target.path
        self.format = trace_format(self.path)
        self.rows = 0
        #: the trace went to stdout and its reader has gone (``| head``): no more rows, no error
        self.reader_left = False
        try:
            # Binary for JSON: its closing bracket is overwritten by each new row (seek needs bytes).
            # Stdout is ours to close, not the process's; a FIFO is opened once its reader is there.
            self._f = self.target.open_file("wb") if self.format == "json" else \
                self.target.open_file("w", newline="")
        except OSError as e:
            raise StabError(f"{self.path}: cannot create trace ({e.strerror or e})") from None
        #: JSON rows overwrite the closing brackets (a file), or stream before them (a FIFO: no seek)
        self._rewrites = self.format == "json" and self._f.seekable()
        self.config = config
        self._head_written = False
        if self.format == "csv":
            self._csv = csv.writer(self._f)

    def _write_head(self, info=None) -> None:
        """The header (what made the trace), then the column names: written once, before the first row."""
        self._head_written = True
        meta = json.dumps(trace_meta(self.config, info), allow_nan=False, separators=(",", ":"))
        if self.format == "csv":
            self._f.write(f"# {TRACE_FORMAT} {TRACE_VERSION} {meta}\n")
            self._csv.writerow(NAMES)
        else:
            head = f'{{"format":"{TRACE_FORMAT}","version":{TRACE_VERSION},"meta":{meta},"frames":['.encode()
            self._f.write(head + (self._tail() if self._rewrites else b""))
            self._end = len(head)  # byte offset just after the last row (before the closing brackets)
        self._f.flush()

    def start(self, info) -> None:
        if not self._head_written:
            self._write_head(info)

    def add(self, record: FrameRecord) -> None:
        """Write one record's row; usable as ``Stabilizer(on_frame=writer.add)``."""
        if self._f.closed:
            raise ValueError(f"{self.path}: trace already closed")
        if self.reader_left:
            return
        if not self._head_written:  # used as Stabilizer(on_frame=writer.add), never started
            self._write_head()
        row = record_row(record)
        if self.format == "csv":
            try:
                self._csv.writerow([_csv_value(row[n]) for n in NAMES])
                self._f.flush()
            except BrokenPipeError:
                if self.path != "-":
                    raise
                # `--transforms - | head`: the reader had what it wanted, as with `-o - | head`;
                # the video goes on, and the trace is not an error.
                self.reader_left = True
                return
        else:
            text = json.dumps({k: _json_value(v) for k, v in row.items()}, allow_nan=False)
            # The new row replaces the closing "\n]}\n" and a new one follows it, so the
            # file is a complete JSON object after every frame (never shorter: no stale bytes).
            if self._rewrites:
                self._f.seek(self._end)
            self._f.write((b"\n" if self.rows == 0 else b",\n") + text.encode())
            if self._rewrites:
                self._end = self._f.tell()
                self._f.write(b"\n]}\n")
        self.rows += 1
        self._f.flush()

    def _tail(self) -> bytes:
        """What closes the JSON document after the rows so far."""
        return b"]}\n" if self.rows == 0 else b"\n]}\n"

    def frame(self, record: FrameRecord, source_image=None, output_image=None) -> None:
        self.add(record)

    def close(self) -> None:
        """Close the file (it is already complete) and put it in place; safe to call twice."""
        if not self._f.closed and not self._head_written and not self.reader_left:
            self._write_head()  # no frame at all: still a valid, self-describing trace
        if not self._f.closed and self.format == "json" and not self._rewrites:
            self._f.write(self._tail())  # streamed: the brackets a file holds after every row, once
        if not self._f.closed:
            try:
                self._f.close()
            except BrokenPipeError:
                if self.path != "-":
                    raise
            self.target.commit()

    def abort(self) -> None:
        """Close and remove the partial file (the run failed); the target is left as it was."""
        if not self._f.closed:
            try:
                self._f.close()
            except OSError:
                pass
        self.target.discard()

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _csv_value(v):
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)  # repr: shortest text that reads back exactly
    return v


def _json_value(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _open_trace(path):
    """(format, rows, header columns, meta) of a trace file; StabError for anything that is not one."""
    path = os.fspath(path)
    fmt = trace_format(path)
    meta: dict = {}
    try:
        with open(path, newline="", encoding="utf-8") as f:
            if fmt == "csv":
                first = f.readline()
                if first.startswith(f"# {TRACE_FORMAT} "):
                    try:
                        meta = json.loads(first.split(" ", 3)[3])
                    except (IndexError, ValueError):
                        meta = {}
                else:
                    f.seek(0)  # a trace of an older stabcli: no header line
                reader = csv.DictReader(f)
                header = reader.fieldnames or []
                rows = [r for r in reader if None not in r.values()]
            else:
                try:
                    doc = json.load(f)
                except json.JSONDecodeError as e:
                    raise StabError(f"{path}: not a JSON trace ({e.msg} at line {e.lineno})") from None
                except RecursionError:  # lists in lists a thousand deep: no trace, and no reason to recurse
                    raise StabError(f"{path}: not a stabcli trace (nested too deep)") from None
                if isinstance(doc, dict) and doc.get("format") == TRACE_FORMAT:
                    meta, rows = doc.get("meta"), doc.get("frames")
                else:
                    rows = doc  # an older stabcli's trace: a bare list of rows
                if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
                    raise StabError(f"{path}: not a stabcli trace (expected a JSON list of objects)")
                header = list(rows[0]) if rows else list(NAMES)
    except FileNotFoundError:
        raise StabError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise StabError(f"{path}: is a directory, not a trace") from None
    except UnicodeDecodeError:
        raise StabError(f"{path}: not a stabcli trace (binary data)") from None
    except OSError as e:
        raise StabError(f"{path}: cannot read ({e.strerror or e})") from None
    return rows, header, checked_meta(meta, path)


#: Header fields the tools read, and the check each must pass (a trace's header may be edited by hand).
_META_CHECKS = {
    "width": ("a positive whole number", lambda v: _whole(v) and v > 0),
    "height": ("a positive whole number", lambda v: _whole(v) and v > 0),
    "crop_percent": ("a number from 0 to 50", lambda v: _number(v) and 0 <= v <= 50),
    "input": ("a file name", lambda v: isinstance(v, str)),
}


def _whole(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def checked_meta(meta, path) -> dict:
    """A trace's header as read, refused as damaged when the tools could not use it.

    ``plot`` and ``view`` take the frame size, crop and input name from it; a
    field they cannot use is one line naming the file, never a traceback later.
    A field given as ``null`` reads as missing: the tools' defaults apply.
    """
    if meta is None:
        return {}
    if not isinstance(meta, dict):
        raise StabError(f"{path}: damaged trace header (expected a JSON object, found {type(meta).__name__})")
    for key, (want, ok) in _META_CHECKS.items():
        if meta.get(key) is not None and not ok(meta[key]):
            raise StabError(f"{path}: damaged trace header ({key} must be {want}, found {meta[key]!r})")
    return {k: v for k, v in meta.items() if not (k in _META_CHECKS and v is None)}


def read_trace_meta(path) -> dict:
    """The header of a trace (:func:`trace_meta`): what made it; empty for a trace of an older stabcli."""
    return _open_trace(path)[2]


def read_trace(path) -> dict[str, np.ndarray]:
    """Load a trace written by :class:`TraceWriter` as columns (see :func:`trace_columns`).

    A CSV cut off in the middle of its last line (a killed run) loses that
    line only. Raises :class:`~stabcli.errors.StabError` for a missing file, an
    unknown extension or a file that is not a stabcli trace. Its header is
    :func:`read_trace_meta`'s.
    """
    rows, header, _ = _open_trace(path)
    missing = [n for n in NAMES if n not in header and n not in OPTIONAL]
    if missing:
        shown = ", ".join(missing[:4]) + (" ..." if len(missing) > 4 else "")
        raise StabError(f"{path}: not a stabcli trace (missing columns: {shown})")
    try:
        return {name: _column([r.get(name) for r in rows], kind) for name, kind in COLUMNS}
    except (TypeError, ValueError, OverflowError) as e:  # OverflowError: a frame number past int64
        raise StabError(f"{path}: not a stabcli trace (bad value: {e})") from None
