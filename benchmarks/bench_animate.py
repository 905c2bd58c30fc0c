"""Wall time of ``cfot animate`` on Rotterdam, GIF and MP4 (the target: under a minute each).

    python benchmarks/bench_animate.py [--dir DIR] [--repeats R]

Runs ``cfot simulate`` of Rotterdam into a temporary directory (or takes the run in DIR),
then renders it R times in each format, alternating, each render a fresh ``cfot animate``
process as a user would start it. Prints the median, the smallest and the largest wall
time per format, the frames and the file's size, and the load average beside them.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CLI = [sys.executable, "-m", "cfot.cli"]
TARGET_S = 60.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dir", help="a run's directory to render (default: a fresh cfot simulate of Rotterdam)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as scratch:
        run = Path(args.dir) if args.dir else Path(scratch) / "rotterdam"
        if not args.dir:
            subprocess.run([*CLI, "simulate", "--scenario", "rotterdam", "--out", str(run), "--no-figures", "--quiet"], check=True)
        frames = int(np.load(run / "results.npz")["t"].size)
        times: dict[str, list[float]] = {"gif": [], "mp4": []}
        for _ in range(args.repeats):
            for fmt in times:
                start = time.perf_counter()
                subprocess.run([*CLI, "animate", str(run), "--format", fmt], check=True, stdout=subprocess.DEVNULL)
                times[fmt].append(time.perf_counter() - start)
        load = os.getloadavg()[0]
        print(f"Rotterdam, {frames} frames, {args.repeats} renders per format alternated (load average {load:.1f}):")
        for fmt, values in times.items():
            size = (run / f"animation.{fmt}").stat().st_size / 1e6
            median = statistics.median(values)
            print(f"  {fmt}: median {median:.1f} s (min {min(values):.1f}, max {max(values):.1f}), "
                  f"{1e3 * median / frames:.0f} ms a frame, {size:.1f} MB; target under {TARGET_S:.0f} s: "
                  f"{'met' if median < TARGET_S else 'NOT met'}")


if __name__ == "__main__":
    main()
