"""The memory a look-ahead holds, checked against what the machine can give before the first frame.

A smoother that looks ``lag`` frames ahead keeps that many whole pictures
waiting for their correction: about 3 bytes a pixel, 25 MB a frame at
3840x2160, so ``--lag 100`` holds 2.6 GB. (Measured: 2.6 MB per frame of
look-ahead at 1280x720 on the BGR path and 2.5 MB on the YUV path, whose
planes keep the decoder's frame buffers alive; --lag 1 against 50 and 100,
peak RSS.) That is the price of the look-ahead, flat over any stream
length; a run that cannot pay it is refused with the figures, instead of
being killed by the kernel hours into a file.
"""

from __future__ import annotations

import resource

from .errors import SettingError

#: Frames held besides the look-ahead: the reader's and the writer's queues, and the one being warped.
QUEUED_FRAMES = 5
#: Share of the available memory the held frames may take; the rest is for decoder, encoder and the rest.
MAX_SHARE = 0.8
#: Held frames above this are said (not refused) so that the figure is never a surprise.
SAY_ABOVE_BYTES = 1 << 30


def frame_bytes(width: int, height: int, planar: bool) -> int:
    """Memory one held frame takes (``planar`` or not: see the module docstring)."""
    return width * height * 3


def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available() -> int | None:
    """Room left under a container's memory limit (cgroup v2), if there is one."""
    try:
        with open("/sys/fs/cgroup/memory.max") as f:
            limit = f.read().strip()
        if limit == "max":
            return None
        with open("/sys/fs/cgroup/memory.current") as f:
            return int(limit) - int(f.read().strip())
    except (OSError, ValueError):
        return None


def _address_space_available() -> int | None:
    """Room left under ``ulimit -v`` (RLIMIT_AS), if it is set."""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return None
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmSize:"):
                    return soft - int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return soft


def available_bytes() -> int | None:
    """What this process can still allocate: the least of free memory, a cgroup limit and ulimit -v."""
    known = [b for b in (_meminfo_available(), _cgroup_available(), _address_space_available()) if b is not None]
    return max(0, min(known)) if known else None


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB"


def check_look_ahead(lag: int, width: int, height: int, planar: bool, option: str = "--lag") -> str | None:
    """Refuse a look-ahead whose frames do not fit in memory; a sentence about it when it is large.

    Raises
    ------
    SettingError
        The held frames need more than :data:`MAX_SHARE` of the available memory.
    """
    if lag <= 0:
        return None
    per = frame_bytes(width, height, planar)
    need = (lag + QUEUED_FRAMES) * per
    avail = available_bytes()
    if avail is not None and need > MAX_SHARE * avail:
        fits = int(MAX_SHARE * avail // per) - QUEUED_FRAMES
        hint = f"{option} {fits} at most here" if fits >= 1 else "no look-ahead fits here (use kalman)"
        raise SettingError(f"{option} {lag} holds {lag} frames of {width}x{height} in memory ({_gb(need)}), but "
                           f"{_gb(avail)} is available: {hint}, or a smaller picture")
    if need > SAY_ABOVE_BYTES:
        return f"{option} {lag} holds {lag} frames of {width}x{height} in memory ({_gb(need)})"
    return None
