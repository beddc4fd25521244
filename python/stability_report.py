"""Does adversarial training hold together over a long run? Reads the
learner logs of scripts/compare.sh runs (OUT/<config>-seed<N>/logs/learner.log)
and their closing evaluations, and prints one Markdown row per run:

- the best validation loss and its iteration;
- the mean validation loss over the two quarters of the run's second half
  and the least-squares slope over the whole second half (per 100
  iterations): issue 13's goal is no rise;
- the discriminator's accuracy over the second half (median / max), the
  share of its updates skipped (`discriminator.max_accuracy`), the policy's
  entropy and σ per action (acceleration m/s², yaw rate rad/s) at the end
  (σ's collapse shows as falling entropy; `network.min_std` floors σ);
- whether the best policy drives too fast on the test road: its AFS above
  the expert's (the oracle row, the expert data on the same episodes) by
  more than 1 m/s at any agent count.

    python/stability_report.py OUT [ITERATIONS]   (ITERATIONS: the run length, default 1500)
"""

import json
import re
import statistics
import sys
from pathlib import Path

RUN = re.compile(r"(?P<config>[a-z0-9-]+)-seed(?P<seed>\d+)$")
PAIR = re.compile(r"([a-z_]+/[a-z0-9_]+|iteration)=([-0-9.e+]+)")
TOO_FAST_M_S = 1.0


def read_log(path):
    """Per iteration, the scalars the learner logged (the last line wins)."""
    by_iteration = {}
    for line in path.read_text(errors="replace").splitlines():
        values = dict(PAIR.findall(line))
        if "iteration" not in values:
            continue
        iteration = int(float(values.pop("iteration")))
        by_iteration.setdefault(iteration, {}).update({k: float(v) for k, v in values.items()})
    return by_iteration


def slope(points):
    """Least-squares slope of (x, y) points; None for fewer than two."""
    if len(points) < 2:
        return None
    xs, ys = [p[0] for p in points], [p[1] for p in points]
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    return sum((x - mx) * (y - my) for x, y in points) / sxx if sxx else None


def too_fast(run_dir):
    found = list((run_dir / "experiments").glob("*/evaluation-v*.json"))
    if not found:
        return "not evaluated"
    report = json.loads(max(found, key=lambda p: p.stat().st_mtime_ns).read_text())
    oracle = report.get("oracle")
    if not oracle:
        return "no oracle"
    worst = max(row["afs"] - oracle["afs"] for row in report["rows"])
    return f"{'yes' if worst > TOO_FAST_M_S else 'no'} ({worst:+.1f} m/s)"


def fmt(value, digits=3):
    return "–" if value is None else f"{value:.{digits}f}"


def main():
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    out, length = Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) == 3 else 1500
    half, three_quarters = length // 2, (3 * length) // 4
    print(
        f"| run | iterations | best (iteration) | loss {half + 1}–{three_quarters} | "
        f"{three_quarters + 1}–{length} | slope / 100 it | D accuracy median / max | "
        "D skipped | entropy at end | σ at end (acceleration / yaw rate) | too fast on test |"
    )
    print("|---|---:|---|---:|---:|---:|---|---:|---:|---|---|")
    for run_dir in sorted(out.iterdir()):
        if not RUN.match(run_dir.name) or not (run_dir / "logs/learner.log").exists():
            continue
        log = read_log(run_dir / "logs/learner.log")
        if not log:
            continue
        last = max(log)
        loss = sorted((i, v["validation/loss"]) for i, v in log.items() if "validation/loss" in v)
        best = min(loss, key=lambda p: p[1]) if loss else None
        second = [(i, l) for i, l in loss if i > half]
        early = [l for i, l in second if i <= three_quarters]
        late = [l for i, l in second if i > three_quarters]
        accuracy = [v["discriminator/accuracy"] for i, v in log.items() if i > half and "discriminator/accuracy" in v]
        skipped = [v["discriminator/skipped"] for v in log.values() if "discriminator/skipped" in v]
        entropy = [log[i]["ppo/entropy"] for i in sorted(log) if "ppo/entropy" in log[i]]
        gradient = slope(second)
        std = [[log[i][f"ppo/std_{action}"] for i in sorted(log) if f"ppo/std_{action}" in log[i]]
               for action in ("acceleration", "yaw_rate")]
        print(
            f"| {run_dir.name} | {last} | "
            + (f"{best[1]:.3f} ({best[0]})" if best else "–")
            + f" | {fmt(statistics.fmean(early) if early else None)} | {fmt(statistics.fmean(late) if late else None)}"
            + f" | {fmt(gradient * 100 if gradient is not None else None, 4)}"
            + (f" | {statistics.median(accuracy):.3f} / {max(accuracy):.3f}" if accuracy else " | –")
            + f" | {fmt(statistics.fmean(skipped) if skipped else None, 2)}"
            + f" | {fmt(statistics.fmean(entropy[-20:]) if entropy else None, 2)}"
            + (f" | {statistics.fmean(std[0][-20:]):.3f} / {statistics.fmean(std[1][-20:]):.4f}" if all(std) else " | –")
            + f" | {too_fast(run_dir)} |"
        )


if __name__ == "__main__":
    main()
