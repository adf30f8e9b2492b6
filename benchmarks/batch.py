"""How much does a batch gain from parallel files? ``--jobs 1``, ``--jobs 2``, a two-worker Dask cluster.

Stabilizes N copies (default 4) of one synthetic 640x360, 10 s shaky clip
with the ``stabilize`` command, each way in a fresh output folder, and
prints the wall time of each and its speed-up over ``--jobs 1``. Each run is
the whole command (``python -m stabcli``), process start-up and worker spawn
included, since that is what a user waits for. The cluster is a
``distributed.LocalCluster`` on loopback (two worker processes, one thread
each), skipped when Dask is not installed (``pip install .[cluster]``).

Usage::

    python benchmarks/batch.py [--copies N] [--seconds S]

The machine may be shared: the load average is printed before and after.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time


def make_inputs(folder: str, copies: int, seconds: float) -> None:
    from stabcli.synth import shaky_clip, write_clip

    frames, _ = shaky_clip(round(30 * seconds), (640, 360), 30.0, shake_px=4.0, shake_deg=0.5, seed=5)
    first = os.path.join(folder, "clip0.mp4")
    write_clip(first, frames, 30.0)
    for i in range(1, copies):
        shutil.copy(first, os.path.join(folder, f"clip{i}.mp4"))


def timed_batch(src: str, out: str, *extra: str) -> float:
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "stabcli", src, "-o", out + "/", "-q", *extra],
                         capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(f"batch {' '.join(extra)} failed: {res.stderr.strip()}")
    return seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--copies", type=int, default=4, help="files in the batch [4]")
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each clip [10]")
    args = ap.parse_args()
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "in")
        os.mkdir(src)
        make_inputs(src, args.copies, args.seconds)
        frames = args.copies * round(30 * args.seconds)
        rows = [("--jobs 1", timed_batch(src, os.path.join(tmp, "j1"), "--jobs", "1")),
                ("--jobs 2", timed_batch(src, os.path.join(tmp, "j2"), "--jobs", "2"))]
        try:
            import distributed
        except ImportError:
            print("dask distributed not installed: cluster run skipped (pip install .[cluster])")
        else:
            with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                          dashboard_address=None) as cluster:
                rows.append(("local Dask cluster, 2 workers",
                             timed_batch(src, os.path.join(tmp, "dask"), "--cluster", cluster.scheduler_address)))
    base = rows[0][1]
    print(f"{args.copies} files x {round(30 * args.seconds)} frames, 640x360 ({frames} frames in all)")
    print(f"{'run':<30}  {'seconds':>8}  {'fps':>7}  speed-up")
    for name, seconds in rows:
        print(f"{name:<30}  {seconds:>8.1f}  {frames / seconds:>7.1f}  {base / seconds:>7.2f}x")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
