"""Which validation data picks a run's best policy? Evaluates every distinct
policy version in a folder of `PolicyWeights` files on several data sets and
prints, per version, the validation loss of each (the learner's, which
`cusgail-actor evaluate --json` reports) and its collision rates, then how well each set's loss ranks the versions as the reference set
(the test segment) does (Spearman's rho) and which version each would pick.

Keep the versions of a local-mode run by copying its weights-latest.pb now
and then while it trains, e.g.

    while sleep 15; do cp out/local/experiments/ps-gail/weights-latest.pb snaps/w-$(date +%s).pb; done

then

    python python/validation_sweep.py snaps test=D/offramp-expert.mcap \\
        merge=D/merge-validation.mcap arterial=D/arterial-validation.mcap

The first NAME=DATA is the reference. Needs target/release/cusgail-actor.
"""

import argparse
import hashlib
import json
import math
import pathlib
import subprocess

ACTOR = "target/release/cusgail-actor"


def evaluate(weights, data, agents, episodes):
    command = [ACTOR, "evaluate", "--weights", str(weights), "--data", data, "--agents", agents,
               "--episodes", str(episodes), "--json"]
    report = json.loads(subprocess.run(command, capture_output=True, check=True, text=True).stdout)
    if report["validation_loss"] is None:  # no row had an RMSE
        report["validation_loss"] = math.nan
    return report


def ranks(values):
    order = sorted(range(len(values)), key=lambda i: values[i])
    result = [0] * len(values)
    for rank, index in enumerate(order):
        result[index] = rank
    return result


def spearman(a, b):
    ra, rb = ranks(a), ranks(b)
    mean = (len(a) - 1) / 2
    covariance = sum((x - mean) * (y - mean) for x, y in zip(ra, rb))
    spread = math.sqrt(sum((x - mean) ** 2 for x in ra) * sum((y - mean) ** 2 for y in rb))
    return covariance / spread


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("snapshots", type=pathlib.Path, help="folder of PolicyWeights files (*.pb)")
    parser.add_argument("sets", nargs="+", metavar="NAME=DATA", help="data sets; the first is the reference")
    parser.add_argument("--agents", default="1,5,10,20")
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    sets = [tuple(s.split("=", 1)) for s in args.sets]
    if any(len(s) != 2 for s in sets) or len(sets) < 2:
        parser.error("give at least two data sets as NAME=DATA")

    seen, versions = set(), []
    for path in sorted(args.snapshots.glob("*.pb"), key=lambda p: p.stat().st_mtime):
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        if digest in seen:
            continue
        seen.add(digest)
        results = {name: evaluate(path, data, args.agents, args.episodes) for name, data in sets}
        version = next(iter(results.values()))["policy_version"]
        cells = []
        for name, result in results.items():
            rates = "/".join(f"{row['cr']:.2f}" for row in result["rows"])
            cells.append(f"{name} L={result['validation_loss']:.3f} CR={rates}")
        print(f"v{version:<6}", " | ".join(cells), flush=True)
        versions.append((version, {name: r["validation_loss"] for name, r in results.items()}))

    reference = sets[0][0]
    truth = [losses[reference] for _, losses in versions]
    print(f"\n{len(versions)} versions; Spearman's rho of each set's loss with {reference}'s, and its pick:")
    for name, _ in sets[1:]:
        losses = [l[name] for _, l in versions]
        pick = min(range(len(versions)), key=lambda i: losses[i])
        print(f"  {name:<12} rho {spearman(losses, truth):.3f}  picks v{versions[pick][0]} "
              f"({reference} loss {truth[pick]:.3f}; best there {min(truth):.3f})")


if __name__ == "__main__":
    main()
