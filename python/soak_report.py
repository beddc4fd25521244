"""Resident memory and open file descriptors of a soak run (scripts/soak.sh).

    python/soak_report.py SAMPLES.csv OUT.png

Plots both per process against the minute, and prints each process's
growth from minute 10 to the last sample (the goal: at most 5 % of RSS and
of file descriptors, give or take two). Exits 1 when a process grew more.
"""

import csv
import sys
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

SETTLED_MINUTE = 10
GOAL = 0.05


def main(samples_path: str, png_path: str) -> int:
    series = defaultdict(list)  # (process, pid) -> [(minute, rss MiB, fds)]
    with open(samples_path, newline="") as f:
        for row in csv.DictReader(f):
            key = (row["process"], row["pid"])
            series[key].append((int(row["minute"]), int(row["rss_kib"]) / 1024, int(row["fds"])))
    fig, (rss_axes, fd_axes) = plt.subplots(2, 1, figsize=(10, 8), sharex=True)
    failed = False
    print(f"{'process':<20} {'pid':>8} {'RSS MiB @10':>12} {'@end':>8} {'growth':>8} {'fds @10':>8} {'@end':>6}")
    for (process, pid), points in sorted(series.items()):
        minutes = [p[0] for p in points]
        rss_axes.plot(minutes, [p[1] for p in points], label=f"{process} ({pid})")
        fd_axes.plot(minutes, [p[2] for p in points], label=f"{process} ({pid})")
        settled = [p for p in points if p[0] >= SETTLED_MINUTE]
        if len(settled) < 2:
            print(f"{process:<20} {pid:>8} lived less than the settled part of the run")
            continue
        first, last = settled[0], settled[-1]
        growth = last[1] / first[1] - 1
        fds_grew = last[2] > first[2] * (1 + GOAL) + 2  # a connection or two come and go
        failed |= growth > GOAL or fds_grew
        print(f"{process:<20} {pid:>8} {first[1]:>12.1f} {last[1]:>8.1f} {growth:>+8.1%} {first[2]:>8} {last[2]:>6}")
    rss_axes.set_ylabel("resident memory, MiB")
    fd_axes.set_ylabel("open file descriptors")
    fd_axes.set_xlabel("minute of the run")
    for axes in (rss_axes, fd_axes):
        axes.axvline(SETTLED_MINUTE, color="grey", linestyle=":", linewidth=1)
        axes.grid(alpha=0.3)
    rss_axes.legend(fontsize="small", loc="upper left", ncol=2)
    rss_axes.set_title(f"Soak: local mode, {max(m for pts in series.values() for m, _, _ in pts)} minutes")
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    print(f"plot: {png_path}; goal: at most {GOAL:.0%} growth of RSS and of fds (+2) after minute {SETTLED_MINUTE}")
    return 1 if failed else 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    sys.exit(main(sys.argv[1], sys.argv[2]))
