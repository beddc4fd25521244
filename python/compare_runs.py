"""Summarises the runs of scripts/compare.sh as Markdown.

Reads the newest OUT/<config>-seed<N>/experiments/*/evaluation-v*.json
(what `cusgail local` writes at the end of a run) and prints one row per run
(CR, RMSE@10 s, TSR and off-road per agent count), the mean and median over
seeds of CR and RMSE@10 s, and the full metric table: every metric's mean ±
standard deviation over seeds per config and agent count, with the oracle
row (the expert data itself on the same test episodes).

    python/compare_runs.py OUT
"""

import json
import re
import statistics
import sys
from pathlib import Path

RUN = re.compile(r"(?P<algorithm>[a-z0-9-]+)-seed(?P<seed>\d+)$")


def fail(message):
    print(f"compare_runs: {message}", file=sys.stderr)
    sys.exit(1)


def load_runs(out):
    runs = []
    for run_dir in sorted(out.iterdir()):
        match = RUN.match(run_dir.name)
        if not match:
            continue
        algorithm, seed = match["algorithm"], int(match["seed"])
        found = list((run_dir / "experiments").glob("*/evaluation-v*.json"))
        if not found:
            print(f"compare_runs: {run_dir} has no evaluation yet, left out", file=sys.stderr)
            continue
        # Local mode's closing evaluation is the last one written (an
        # `exp evaluate` during the run leaves others, of other versions).
        path = max(found, key=lambda p: p.stat().st_mtime_ns)
        try:
            report = json.loads(path.read_text())
            rows = {row["agents"]: row for row in report["rows"]}
            ten_s = report["rmse_horizons_s"].index(10.0)
            horizons = report["rmse_horizons_s"]
            oracle = report.get("oracle")
        except (OSError, ValueError, KeyError) as error:
            fail(f"{path}: not an evaluation report ({error})")
        version = path.stem.removeprefix("evaluation-")
        runs.append((algorithm, seed, version, rows, ten_s, horizons, oracle))
    if not runs:
        fail(f"no evaluated runs under {out}")
    return runs


def per_count(rows, counts, value, digits):
    return " / ".join(f"{value(rows[c]):.{digits}f}" for c in counts)


def main():
    if len(sys.argv) != 2:
        fail("usage: compare_runs.py OUT")
    runs = load_runs(Path(sys.argv[1]))
    counts = sorted(set.intersection(*(set(rows) for _, _, _, rows, *_ in runs)))
    runs.sort(key=lambda r: (r[0] != "bc", r[0], r[1]))

    axis = " / ".join(map(str, counts))
    print(f"| run | best | CR at {axis} agents | RMSE@10s m | TSR | off-road |")
    print("|---|---|---|---|---|---|")
    for algorithm, seed, version, rows, ten_s, *_ in runs:
        print(
            f"| {algorithm}, seed {seed} | {version} "
            f"| {per_count(rows, counts, lambda r: r['cr'], 3)} "
            f"| {per_count(rows, counts, lambda r: r['rmse_at_horizon'][ten_s], 1)} "
            f"| {per_count(rows, counts, lambda r: r['tsr'], 2)} "
            f"| {per_count(rows, counts, lambda r: r['off_road_rate'], 2)} |"
        )

    print()
    print("| over seeds | " + " | ".join(f"{c} agent{'s' * (c != 1)}" for c in counts) + " |")
    print("|---|" + "---:|" * len(counts))
    for algorithm in dict.fromkeys(r[0] for r in runs):
        mine = [r for r in runs if r[0] == algorithm]
        for name, key, digits in [("CR", "cr", 3), ("RMSE@10s m", None, 1)]:
            for summary, reduce in [("mean", statistics.mean), ("median", statistics.median)]:
                cells = []
                for c in counts:
                    values = [r[3][c][key] if key else r[3][c]["rmse_at_horizon"][r[4]] for r in mine]
                    cells.append(f"{reduce(values):.{digits}f}")
                print(f"| {algorithm}: {name} {summary} ({len(mine)} seeds) | " + " | ".join(cells) + " |")

    full_table(runs, counts)


# (heading, value of a report row, digits) for the full table.
def metrics(horizons):
    rmse = [(f"RMSE@{h:g}s", lambda r, k=k: r["rmse_at_horizon"][k], 2) for k, h in enumerate(horizons)]
    return rmse + [
        ("MCE", lambda r: r["mce"], 3),
        ("TSR", lambda r: r["tsr"], 3),
        ("CR", lambda r: r["cr"], 3),
        ("off-road", lambda r: r["off_road_rate"], 3),
        ("TH s", lambda r: r["th"], 2),
        ("AFS m/s", lambda r: r["afs"], 2),
    ]


def mean_sd(values, digits):
    values = [v for v in values if v is not None]
    if not values:
        return "–"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{statistics.mean(values):.{digits}f} ± {statistics.stdev(values):.{digits}f}"


def full_table(runs, counts):
    """Every metric, mean ± sd over seeds, per config and agent count; the oracle last."""
    columns = metrics(runs[0][5])
    print()
    print("| config, agents | " + " | ".join(name for name, _, _ in columns) + " |")
    print("|---|" + "---:|" * len(columns))
    for algorithm in dict.fromkeys(r[0] for r in runs):
        mine = [r for r in runs if r[0] == algorithm]
        for c in counts:
            cells = [mean_sd([value(r[3][c]) for r in mine], digits) for _, value, digits in columns]
            print(f"| {algorithm} ({len(mine)} seeds), {c} | " + " | ".join(cells) + " |")
    oracle = next((r[6] for r in runs if r[6]), None)
    if oracle:
        cells = [mean_sd([value(oracle)], digits) for _, value, digits in columns]
        print("| oracle (expert data) | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
