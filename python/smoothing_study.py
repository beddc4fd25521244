"""What NGSIM's position smoothing does to the actions derived from noisy
positions, on traffic whose true actions are known.

    python/smoothing_study.py TRUTH.mcap OUT_DIR [--noise-ft 1.0] [--passes 0,1,5,10,20,40] [--seed 1]

TRUTH.mcap is a generated data set (`cusgail data generate`): its actions
are the simulation's own. The study exports it as an NGSIM CSV (`cusgail
data export --format ngsim`), adds independent Gaussian noise of
`--noise-ft` feet to every Local_X / Local_Y (and Global_X / Global_Y) —
NGSIM's video extraction leaves errors of that order — and imports the noisy
file again on the same road with each number of `--smoothing` passes. For
each it prints, beside the truth: the tracks kept and dropped, the RMSE of
the derived acceleration, yaw rate, speed and position against the true
ones over the same vehicle-frames, and the derived actions' spread
(acceleration standard deviation and 5th / 95th percentiles, the 95th
percentile of |jerk|, the yaw rate's standard deviation). Prints a Markdown
table; the noisy CSV and the imports stay in OUT_DIR.
"""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

DT = 0.1


def cusgail(binary, *args):
    result = subprocess.run([binary, *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"cusgail {' '.join(args)} failed:\n{result.stderr}")
    return result.stdout


def read(path):
    """Per vehicle-frame (source id or id, frame number): x, y, speed, acceleration, yaw rate;
    and the scenario name."""
    rows, source, scenario = [], {}, None
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, _, _, decoded in reader.iter_decoded_messages():
            if schema.name == "cusgail.v1.DatasetInfo":
                scenario = decoded.scenario_name
            elif schema.name == "cusgail.v1.VehicleInfo":
                if decoded.source_id:
                    source[decoded.id] = int(decoded.source_id)
            elif schema.name == "cusgail.v1.Frame":
                frame = round(decoded.time / DT)
                for k, vid in enumerate(decoded.vehicle_id):
                    rows.append((vid, frame, decoded.x[k], decoded.y[k], decoded.speed[k],
                                 decoded.acceleration[k], decoded.yaw_rate[k]))
    table = pd.DataFrame(rows, columns=["id", "frame", "x", "y", "speed", "acceleration", "yaw_rate"])
    if source:
        table["id"] = table["id"].map(source)
    return table.set_index(["id", "frame"]).sort_index(), scenario


def spread(table):
    """The derived actions' statistics: what a learner sees of them."""
    acceleration = table["acceleration"].to_numpy()
    jerk = table.groupby(level="id")["acceleration"].diff().dropna().abs().to_numpy() / DT
    return {
        "acceleration std": acceleration.std(),
        "acceleration p5": np.percentile(acceleration, 5),
        "acceleration p95": np.percentile(acceleration, 95),
        "|jerk| p95": np.percentile(jerk, 95),
        "yaw rate std": table["yaw_rate"].std(),
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("truth")
    parser.add_argument("out")
    parser.add_argument("--noise-ft", type=float, default=1.0)
    parser.add_argument("--passes", default="0,1,5,10,20,40")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--cusgail", default=str(Path(__file__).resolve().parent.parent / "target/release/cusgail"))
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    truth, scenario = read(args.truth)
    clean_csv, noisy_csv = out / "truth.csv", out / "noisy.csv"
    cusgail(args.cusgail, "data", "export", "--format", "ngsim", args.truth, "--out", str(clean_csv))
    rows = pd.read_csv(clean_csv)
    rng = np.random.default_rng(args.seed)
    noise = rng.normal(0.0, args.noise_ft, size=(len(rows), 2))
    for (local, world), column in ((("Local_X", "Global_X"), 0), (("Local_Y", "Global_Y"), 1)):
        rows[local] += noise[:, column]
        rows[world] += noise[:, column]
    rows.to_csv(noisy_csv, index=False, float_format="%.4f")

    results = [("truth (generated)", None, truth)]
    for passes in [int(p) for p in args.passes.split(",")]:
        imported = out / f"noisy-smoothing{passes}.mcap"
        name = f"noisy σ {args.noise_ft:g} ft, {passes} passes"
        command = [args.cusgail, "data", "import", "--format", "ngsim", str(noisy_csv), "--road", scenario,
                   "--smoothing", str(passes), "--json", "--out", str(imported)]
        result = subprocess.run(command, capture_output=True, text=True)
        if result.returncode != 0:
            # The importer refuses a file of which no track survives; say why.
            why = result.stderr.strip().splitlines()[-1].strip()
            results.append((name, why, None))
            continue
        table, _ = read(imported)
        results.append((name, json.loads(result.stdout), table))

    columns = ["data", "tracks kept / dropped", "RMSE acceleration m/s²", "RMSE yaw rate rad/s", "RMSE speed m/s",
               "RMSE position m", "acceleration std", "p5 / p95", "|jerk| p95 m/s³", "yaw rate std"]
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    for name, report, table in results:
        if table is None:
            print(f"| {name} | none kept ({report}) |" + " – |" * (len(columns) - 2))
            continue
        stats = spread(table)
        if report is None:
            kept, errors = f"{truth.index.get_level_values('id').nunique()} / –", ["0"] * 4
        else:
            dropped = sum(report["dropped"].values()) if isinstance(report.get("dropped"), dict) else report.get("dropped")
            kept = f"{report['vehicles']} / {dropped}"
            both = table.join(truth.add_suffix("_true"), how="inner")
            rmse = lambda a, b: np.sqrt(np.mean((both[a] - both[b]) ** 2))
            position = np.sqrt(np.mean((both["x"] - both["x_true"]) ** 2 + (both["y"] - both["y_true"]) ** 2))
            errors = [f"{rmse('acceleration', 'acceleration_true'):.3f}", f"{rmse('yaw_rate', 'yaw_rate_true'):.4f}",
                      f"{rmse('speed', 'speed_true'):.3f}", f"{position:.3f}"]
        print(f"| {name} | {kept} | " + " | ".join(errors) +
              f" | {stats['acceleration std']:.3f} | {stats['acceleration p5']:.2f} / {stats['acceleration p95']:.2f}"
              f" | {stats['|jerk| p95']:.2f} | {stats['yaw rate std']:.4f} |")


if __name__ == "__main__":
    sys.exit(main())
