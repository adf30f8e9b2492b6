"""Every file a run writes, under one rule.

The video, ``--stats-json``, ``--transforms``, the ``--plot`` figures and the
overlay videos are all :class:`Target` objects, planned together by
:func:`plan_targets` before the first frame is read:

* a target is never the input, nor another target of the same run, whatever
  the spelling (``./a/../x.mp4``, a symbolic or a hard link);
* an existing file is replaced only with ``overwrite`` (``-y``);
* a regular file is written to a hidden partial file beside it, unique to this
  run (``.NAME.partial.PID.EXT``: two runs writing the same name never share
  one), and put in place by :meth:`Target.commit` only when complete;
* the commit never replaces a file another program put there after this run's
  checks: with no file there at the check, the partial file is *linked* onto
  the name, which fails if one appeared meanwhile; with ``-y``, the file
  replaced must still be the one that was checked. Otherwise this run's file
  is kept beside it under a visible name, and the error says where;
* devices, FIFOs, sockets and a process's open files (``/dev/stdout``,
  ``/dev/fd/3``, a link to ``/proc/self/fd/1``) are written in place, never
  replaced: renaming onto ``/dev/stdout`` would replace the link itself with a
  regular file. What counts is what the path finally is, not how it is
  spelled: a regular file reached through ``/proc/self/cwd``, ``/dev/shm`` or a
  link into ``/proc`` is a file like any other;
* a FIFO is opened only once a program has it open to read, waiting at most
  the run's stall timeout (:func:`open_fifo_writer`): a plain open would wait
  for ever. The CLI opens the FIFOs of its diagnostics when it plans them
  (:func:`open_fifos`), so one nobody reads fails the run before any work,
  not after it (``--stats-json`` and the figures are written at the end).
  A diagnostics FIFO's writes then wait as long at most for a reader that
  stopped reading (:mod:`stabcli.io.pipe`), as the video's do.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import stat
import time
from dataclasses import dataclass

from ..errors import StabError
from .writer import STALL_TIMEOUT_S

#: errno -> what a user can do about a failed write.
WRITE_REASONS = {
    errno.EFBIG: "file too large: a file-size limit (ulimit -f) or the file system's maximum",
    errno.ENOSPC: "no space left on device",
    getattr(errno, "EDQUOT", -1): "disk quota exceeded",  # not in every errno module
    errno.EROFS: "read-only file system",
    errno.EACCES: "permission denied",
    errno.EIO: "input/output error (failing disk or lost network share?)",
}

#: A process's open file as a path (``/proc/self/fd/1``, ``/proc/PID/task/TID/fd/3``; ``/dev/stdout`` and
#: ``/dev/fd/N`` are links to one): the stream the caller gave, written as it is, whatever it leads to.
_FD_LINK = re.compile(r"^/proc/(?:self|thread-self|\d+)(?:/task/\d+)?/fd/\d+$")


def write_reason(e: BaseException) -> str:
    """The reason a write failed, in words a user can act on."""
    return WRITE_REASONS.get(getattr(e, "errno", None)) or getattr(e, "strerror", None) or str(e) or type(e).__name__


def is_url(spec: str) -> bool:
    from .sources import is_url as _is_url

    return _is_url(spec)


#: The FFmpeg protocols an output URL may name: network streams. Any other writes on this machine behind
#: every file rule (no input check, no -y, no partial file): ``file://``, ``crypto+file://``, ``async://``,
#: ``tee://``, ``md5://`` open the local path after the scheme, ``pipe://`` and ``fd://`` a descriptor.
NETWORK_SCHEMES = frozenset({
    "udp", "udplite", "rtp", "srtp", "tcp", "tls", "unix", "sctp", "srt", "rist", "zmq", "prompeg",
    "http", "https", "ftp", "sftp", "icecast", "gopher", "gophers", "rtsp", "rtsps",
    "rtmp", "rtmpe", "rtmps", "rtmpt", "rtmpte", "rtmpts"})


def check_output_name(spec: str, role: str = "-o") -> None:
    """Refuse an output FFmpeg would write as a local file past the file rules, before any work.

    ``file:`` (``file://PATH``, ``file:PATH``) is FFmpeg's spelling of a local file:
    the path itself is checked like any other (never the input, -y, a partial file).
    An URL (``scheme://``) must be a network stream (:data:`NETWORK_SCHEMES`, each
    part of a nested ``a+b://``). Other names with a colon (``pipe:1``, ``tee:a``)
    are local file names, written as such through a partial file, as inputs are read.

    Raises
    ------
    SettingError : one line naming the output and the option, exit 2.
    """
    from ..errors import SettingError

    spec = os.fspath(spec)
    where = f"{spec} ({role})" if role != "-o" else spec
    if spec[:5].lower() == "file:":
        plain = spec[5:]
        if plain.startswith("//"):
            plain = plain[2:]
        raise SettingError(f"{where}: for a local file give its path itself, without file: ({plain or '.'})")
    if is_url(spec):
        scheme = spec.split(":", 1)[0].lower()
        if not all(part in NETWORK_SCHEMES for part in scheme.split("+")):
            raise SettingError(f"{where}: {scheme}:// is not a network stream (FFmpeg would write on this machine "
                               f"past the output checks); give a file path, - for stdout, or an URL such as "
                               f"udp://, srt://, rtmp://")


def _link_chain(path: str, max_hops: int = 40) -> list[str]:
    """``path`` and every path its symbolic links lead to, as absolute paths (magic /proc links included)."""
    chain = [os.path.abspath(path)]
    for _ in range(max_hops):
        try:
            link = os.readlink(chain[-1])
        except OSError:
            break
        chain.append(os.path.abspath(os.path.join(os.path.dirname(chain[-1]), link)))
    return chain


def written_in_place(path: str) -> bool:
    """Stdout, an URL, or a path that must be written as it is, never through a partial file renamed onto it.

    That is what the path finally is, links followed (magic ``/proc`` links
    too), not where it is spelled: a device, a FIFO or a socket (``/dev/null``,
    ``mkfifo`` pipes), or an open file descriptor of this process
    (``/dev/stdout``, ``/dev/fd/3``, ``/proc/self/fd/1``, or a link to one),
    whatever it leads to: redirected to a file it is the caller's stream, and
    replacing it would replace the link. A regular file or a new name is a
    file, however it is reached (``/proc/self/cwd/x.mp4``, ``/dev/shm/x.mp4``,
    a link into ``/proc``): ``-y``, a partial file, the container from its name.
    """
    if path == "-" or is_url(path):
        return True
    if os.path.exists(path) and any(_FD_LINK.match(_canonical(p)) for p in _link_chain(path)):
        return True
    try:
        mode = os.stat(path).st_mode
    except (OSError, ValueError):
        return False
    return not (stat.S_ISREG(mode) or stat.S_ISDIR(mode))


def _canonical(path: str) -> str:
    """``path`` with its folder resolved (``/dev/fd/1`` -> ``/proc/PID/fd/1``) and its last part kept as it is."""
    d, name = os.path.split(path)
    try:
        return os.path.join(os.path.realpath(d or "."), name)
    except (OSError, ValueError):
        return path


def is_fifo(path: str) -> bool:
    """Is ``path`` (links followed) a FIFO?"""
    try:
        return stat.S_ISFIFO(os.stat(path).st_mode)
    except (OSError, ValueError):
        return False


def open_fifo_writer(path: str, timeout_s: float | None) -> int:
    """Open a FIFO for writing once a reader has it open, waiting at most ``timeout_s`` (None: for ever).

    A plain open waits for ever, and a reader that never comes is a stalled output like
    one that stops reading. The wait polls a non-blocking open, so a signal ends it at once.
    """
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    while True:
        try:
            fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK)
        except OSError as e:
            if e.errno != errno.ENXIO:  # ENXIO: no reader yet
                raise
            if deadline is not None and time.monotonic() >= deadline:
                raise StabError(f"{path}: no program opened this FIFO to read within {timeout_s:g} s "
                                f"(--stall-timeout)") from None
            time.sleep(0.05)
            continue
        os.set_blocking(fd, True)
        return fd


def partial_name(path: str, pid: int | None = None) -> str:
    """The hidden file ``path`` is written to until it is complete: same folder, same extension, the pid
    of the run writing it (``pid``; default this process).

    The folder is resolved as the kernel will resolve the target's (symbolic
    links followed, ``..`` after them), so the final rename never crosses file systems.
    """
    d, name = os.path.split(path)
    stem, ext = os.path.splitext(name)
    folder = os.path.realpath(d or ".")
    return os.path.join(folder, _fitted(folder, ".", stem, f".partial.{os.getpid() if pid is None else pid}{ext}"))


def _fitted(folder: str, head: str, stem: str, tail: str) -> str:
    """``head + stem + tail``, the stem shortened to fit the folder's longest name.

    A name the folder takes must not fail for the longer one made from it (a partial file, a
    file kept aside); a digest of the stem keeps two long names that begin alike apart.
    """
    room = _name_max(folder) - len(os.fsencode(head + tail))
    if len(os.fsencode(stem)) > room:
        digest = "~" + hashlib.sha1(os.fsencode(stem)).hexdigest()[:8]
        while len(os.fsencode(stem + digest)) > room and stem:
            stem = stem[:-1]
        stem += digest
    return head + stem + tail


def _name_max(folder: str) -> int:
    """Longest file name (bytes) the folder's file system takes."""
    try:
        return int(os.pathconf(folder, "PC_NAME_MAX"))
    except (OSError, ValueError, AttributeError):
        return 255


def _identity(path: str) -> tuple[int, int, int] | None:
    """Which file is at ``path``: device, inode and change time (a freed inode is soon reused).

    A symbolic link that points nowhere is the link itself: ``-o dangling.mp4 -y`` then replaces
    the link, as it would one that points to a file (the whole run was done, then its file was
    kept aside as though the link had "appeared while this run was writing").
    """
    try:
        st = os.stat(path)
    except OSError:
        try:
            st = os.lstat(path)
        except OSError:
            return None
    return st.st_dev, st.st_ino, st.st_ctime_ns


def file_id(path: str) -> tuple[int, int] | None:
    """(device, inode) of the file at ``path`` (links followed); None when there is none."""
    ident = _identity(path)
    return None if ident is None else ident[:2]


def same_file(a: str, b: str) -> bool:
    """Do two paths name one file (any spelling, a symbolic or a hard link)?"""
    ia, ib = _identity(a), _identity(b)
    if ia is not None and ib is not None:
        return ia[:2] == ib[:2]
    return os.path.realpath(a) == os.path.realpath(b)


def _place(spec: str, fd: int, streams: bool) -> tuple[int, int] | None:
    """(device, inode) of where ``spec`` reads or writes (``-``: the standard stream ``fd``), or None where
    sharing loses nothing or cannot be told: an URL, a missing path, a device other than a terminal
    (``/dev/null`` twice), a closed stream; and, unless ``streams``, anything but a regular file (stdin
    and stdout may be the two ends of one socket, as under socat, inetd or systemd)."""
    if is_url(spec):
        return None
    try:
        st = os.fstat(fd) if spec == "-" else os.stat(spec)
    except (OSError, ValueError):
        return None
    if stat.S_ISREG(st.st_mode):
        return st.st_dev, st.st_ino
    if not streams:
        return None
    if stat.S_ISFIFO(st.st_mode) or stat.S_ISSOCK(st.st_mode):
        return st.st_dev, st.st_ino
    if stat.S_ISCHR(st.st_mode) and _is_terminal(spec, fd):
        return st.st_rdev, 0
    return None


def _is_terminal(spec: str, fd: int) -> bool:
    if spec == "-":
        return os.isatty(fd)
    try:
        f = os.open(spec, os.O_WRONLY | os.O_NOCTTY | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        return os.isatty(f)
    finally:
        os.close(f)


def is_terminal_output(path: str) -> bool:
    """Does ``path`` (``-``: stdout) write onto a terminal, whatever its spelling (``/dev/stdout``, ``/dev/tty``)?"""
    try:
        return stat.S_ISCHR((os.fstat(1) if path == "-" else os.stat(path)).st_mode) and _is_terminal(path, 1)
    except OSError:
        return False


def _same_place(a: str, fd_a: int, b: str, fd_b: int, streams: bool = True) -> bool:
    """Do ``a`` and ``b`` name one file or stream? ``-`` is the standard stream ``fd_a`` / ``fd_b`` (stdin as an
    input, stdout as an output): ``-o -`` and ``--transforms /dev/stdout`` share it, and ``stabilize - -o
    clip.mkv < clip.mkv`` reads the very file it would replace. ``streams``: pipes, sockets and terminals
    count (two outputs into one stream mix); without, only regular files do (an input and an output)."""
    if a == b and fd_a == fd_b and not is_url(a):
        return a == "-" or _place(a, fd_a, streams) is not None or not os.path.exists(a)
    if is_url(a) or is_url(b):
        return a == b
    ia, ib = _place(a, fd_a, streams), _place(b, fd_b, streams)
    if ia is not None and ib is not None:
        return ia == ib
    if "-" in (a, b) or os.path.exists(a) or os.path.exists(b):
        return False  # a stream or a device the other is not, or one that loses nothing
    return os.path.realpath(a) == os.path.realpath(b)  # two spellings of a file not there yet


@dataclass
class Target:
    """One file (or stream) a run writes.

    ``path`` is what the user named; ``role`` names it in messages (``-o``,
    ``--stats-json``); ``write_path`` is where bytes go: the partial file, or
    ``path`` itself when it is written in place.
    """

    path: str
    role: str = "-o"
    in_place: bool = False
    overwrite: bool = False
    #: (st_dev, st_ino, st_ctime_ns) of the file at ``path`` when it was checked; None when there was none
    checked: tuple[int, int, int] | None = None
    committed: bool = False
    #: the write end of a FIFO opened ahead of the writing (:func:`open_fifos`); :meth:`open_file` takes it
    fd: int | None = None
    #: seconds a FIFO's reader may take to come, then to take each write (None: for ever); the run's,
    #: set by :func:`open_fifos`
    stall_timeout_s: float | None = STALL_TIMEOUT_S
    #: (st_dev, st_ino) of the folder the partial file is written in, when it was checked: found again
    #: beside its old name should it be renamed mid-run (:meth:`_moved_partial`)
    folder_id: tuple[int, int] | None = None

    @property
    def write_path(self) -> str:
        return self.path if self.in_place else partial_name(self.path)

    @property
    def is_file(self) -> bool:
        """A regular file written through a partial file (not stdout, an URL or a device)."""
        return not self.in_place

    def open_file(self, mode: str = "wb", **kw):
        """A file object on where this target's bytes go: stdout for ``-``, the FIFO, else :attr:`write_path`.

        A FIFO is the one :func:`open_fifos` opened, or is opened now, waiting at most
        :attr:`stall_timeout_s` for its reader, never for ever; and its writes wait
        at most as long for a reader that stopped reading (:mod:`stabcli.io.pipe`): a
        write it does not take fails with ``ETIMEDOUT``, as a full disk fails one.
        """
        if self.fd is None and self.in_place and is_fifo(self.path):
            self.fd = open_fifo_writer(self.path, self.stall_timeout_s)
        if self.fd is not None:
            from .pipe import open_guarded

            fd, self.fd = self.fd, None  # the file object owns it from here
            return open_guarded(fd, mode, self.stall_timeout_s, **kw)
        if self.path == "-":  # stdout, as for every other output (not a file named "-")
            return open(1, mode, closefd=False, **kw)
        return open(self.write_path, mode, **kw)

    def release(self) -> None:
        """Close a FIFO opened ahead that nothing took (the run ended before writing it)."""
        fd, self.fd = self.fd, None
        if fd is not None:
            os.close(fd)

    def commit(self) -> str:
        """Put the finished partial file in place; returns the path it ended up at."""
        self.committed = True
        if self.in_place:
            return self.path
        partial = self.write_path
        now = _identity(self.path)
        if now is not None and now != self.checked:
            # Another program put a file there after our checks: keep both.
            return self._keep_beside(partial, "appeared while this run was writing")
        if now is None:
            try:
                os.link(partial, self.path)  # fails with EEXIST if a file appeared since the stat
            except FileExistsError:
                return self._keep_beside(partial, "appeared while this run was writing")
            except OSError:  # no hard links here (FAT, some shares): a rename, checked just before
                if os.path.lexists(self.path):
                    return self._keep_beside(partial, "appeared while this run was writing")
                self._rename(partial, self.path)
                return self.path
            os.remove(partial)
            return self.path
        self._rename(partial, self.path)
        return self.path

    def _rename(self, partial: str, path: str) -> None:
        try:
            os.replace(partial, path)
        except OSError as e:
            if e.errno == errno.ENOENT and not os.path.lexists(partial):
                # The folder was renamed or removed while this run wrote: the finished file went with it.
                raise StabError(f"{path}: cannot put the finished file in place: its folder was moved or removed "
                                f"while this run was writing; the finished file is {self._moved_partial(partial)}"
                                ) from None
            self.discard()
            raise StabError(f"{path}: cannot put the finished file in place ({write_reason(e)})") from None

    def _moved_partial(self, partial: str) -> str:
        """Where the partial file is now its folder was renamed: the folder is looked for beside its old
        name (``od1`` renamed ``od1moved``), by its identity; else the partial file's name, to look for."""
        folder, name = os.path.split(partial)
        if self.folder_id is not None:
            try:
                with os.scandir(os.path.dirname(folder)) as entries:
                    for entry in entries:
                        if entry.is_dir(follow_symlinks=False):
                            st = entry.stat(follow_symlinks=False)
                            moved = os.path.join(entry.path, name)
                            if (st.st_dev, st.st_ino) == self.folder_id and os.path.lexists(moved):
                                return moved
            except OSError:
                pass
        return f"the hidden {name}, in that folder wherever it went"

    def _keep_beside(self, partial: str, why: str) -> str:
        folder, name = os.path.split(self.path)
        stem, ext = os.path.splitext(name)
        aside = os.path.join(folder, _fitted(folder or ".", "", stem, f".{os.getpid()}{ext}"))
        self._rename(partial, aside)
        raise StabError(f"{self.path}: {why}; left it alone and kept this run's file as {aside}")

    def write_bytes(self, data: bytes) -> str:
        """Write a small file whole (stats, a motion file) and put it in place; StabError naming it if that fails."""
        try:
            with self.open_file("wb") as f:
                f.write(data)
        except OSError as e:
            self.discard()
            where = f"{self.path} ({self.role})" if self.role != "-o" else self.path
            raise StabError(f"{where}: write failed ({write_reason(e)})") from None
        return self.commit()

    def discard(self) -> None:
        """Remove the partial file (nothing worth keeping); the target is left as it was."""
        self.release()
        if self.in_place or self.committed:
            return
        try:
            os.remove(self.write_path)
        except FileNotFoundError:
            pass

    @classmethod
    def single(cls, path: str, role: str = "-o", overwrite: bool = True) -> Target:
        """One target checked on its own (library use: a tap given a bare path)."""
        return plan_targets(None, [(role, path)], overwrite)[0]


def plan_targets(input_spec: str | None, outputs: list[tuple[str, str]], overwrite: bool,
                 reads: list[tuple[str, str]] = ()) -> list[Target]:
    """Check every file a run will write, together, before any work; one :class:`Target` each.

    Parameters
    ----------
    input_spec : the run's input (a path, ``-``, a camera, an URL), or None.
    outputs : ``(role, path)`` pairs, e.g. ``("-o", "out.mp4")``, ``("--stats-json", "s.json")``.
    overwrite : replace existing files (``-y``).
    reads : ``(role, path)`` of the other files the run reads (``--motion-file``): no output may be one.

    Raises
    ------
    StabError : one line naming the path and the option it came from (SettingError, exit 2, for an
        output FFmpeg would write past these rules: :func:`check_output_name`).
    """
    targets: list[Target] = []
    for role, path in outputs:
        path = os.fspath(path)
        check_output_name(path, role)
        where = f"{path} ({role})" if role != "-o" else path
        in_place = written_in_place(path)
        for other in targets:
            if _same_place(path, 1, other.path, 1):
                also = f" ({other.path})" if other.path != path else ""
                raise StabError(f"{path}: named for both {other.role}{also} and {role}; give each its own file")
        if input_spec is not None and _reads_from(input_spec) and _same_place(input_spec, 0, path, 1, streams=False):
            raise StabError(f"{where}: output is the input file; choose another name")
        for read_role, read in reads:
            if read and _same_place(os.fspath(read), 0, path, 1, streams=False):
                raise StabError(f"{where}: is the file this run reads for {read_role}; choose another name")
        target = Target(path, role, in_place=in_place, overwrite=overwrite)
        if not in_place:
            _check_file(target, where)
            target.checked = _identity(path)
            target.folder_id = file_id(os.path.dirname(target.write_path))
        targets.append(target)
    return targets


def open_fifos(targets: list[Target], timeout_s: float | None) -> None:
    """Open now every target that is a FIFO, waiting at most ``timeout_s`` for each one's reader (None: for ever).

    Written later (a tap's first frame, ``--stats-json`` after the whole run), a FIFO
    nobody reads would be found out only then; opened here, it fails the run before
    any work. Should one fail, those opened are closed and the error goes on. Every
    target keeps ``timeout_s`` as its :attr:`Target.stall_timeout_s`: its writes wait as long.

    Raises
    ------
    StabError : ``PATH: no program opened this FIFO to read within N s (--stall-timeout)``.
    """
    for t in targets:
        t.stall_timeout_s = timeout_s
    try:
        for t in targets:
            if t.in_place and t.fd is None and is_fifo(t.path):
                t.fd = open_fifo_writer(t.path, timeout_s)
    except BaseException:
        for t in targets:
            t.release()
        raise


def _reads_from(spec: str) -> bool:
    """Is the input a file or stdin (not a camera index or an URL, which no output can be)?"""
    return spec == "-" or os.path.exists(spec)


def _check_file(target: Target, where: str) -> None:
    path = target.path
    if os.path.isdir(path):
        raise StabError(f"{where}: is a directory; give a file name")
    if os.path.lexists(path) and not target.overwrite:
        raise StabError(f"{where}: already exists (use -y to overwrite)")
    # The folder as the kernel resolves it: ``nodir/../x.mp4`` has no folder even
    # though abspath() would tidy ``nodir/..`` away.
    parent = os.path.dirname(path) or "."
    if not os.path.isdir(parent):
        role = f" (for {target.role})" if target.role != "-o" else ""
        raise StabError(f"{parent}: output folder does not exist{role}")
    probe_create(target.write_path, target)


def probe_create(path: str, target: Target | None = None) -> None:
    """Create and remove ``path`` now, so an output that cannot be written fails before any work.

    ``os.access`` says yes to root everywhere, and says nothing about file
    systems that refuse new files (/proc, some network shares); PyAV opens the
    file only when the first frame is muxed.
    """
    existed = os.path.exists(path)
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT, 0o644))
    except OSError as e:
        folder = os.path.dirname(path)
        role = f" (for {target.role})" if target is not None and target.role != "-o" else ""
        raise StabError(f"{folder}: cannot create the output there{role} ({write_reason(e)})") from None
    if not existed:
        os.remove(path)
