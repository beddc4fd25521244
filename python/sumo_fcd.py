"""SUMO traffic on the built-in "merge" segment as floating car data (FCD), for
`cusgail data import --format sumo-fcd ... --road merge`, or without `--road`
to fit a road to it (each vehicle's `lane` is recorded).

Runs SUMO on sumo_peer.py's network of the segment, laid over
sim/scenarios/merge.toml exactly (the main lanes' left border 11.25 m left of the
reference line, so lanes sit where Cusgail's do; coordinates not normalised), with
three vehicle types of different aggressiveness drawn 25 / 55 / 20 % as merge.toml
draws its styles, and writes SUMO's FCD output after the warm-up:

    python sumo_fcd.py --out FCD.xml [--warmup-s 120] [--minutes 10] [--seed 1]

The types (IDM car following, LC2013 lane changing), which `--class-styles
cautious=conservative,standard=normal,sporty=aggressive` maps onto Cusgail's styles:

    cautious  accel 1.2 decel 2.5 tau 1.8 s minGap 3.0 speedFactor 0.90 lcAssertive 0.7 lcSpeedGain 0.5
    standard  accel 1.8 decel 3.0 tau 1.2 s minGap 2.5 speedFactor 1.00 lcAssertive 1.0 lcSpeedGain 1.0
    sporty    accel 2.8 decel 4.0 tau 0.7 s minGap 1.5 speedFactor 1.15 lcAssertive 2.5 lcSpeedGain 2.0

Lane changes take 3 s (`--lanechange.duration 3`; SUMO's default moves a vehicle a
whole lane in one step, a yaw rate no vehicle has). Every vehicle is 4.5 m × 1.8 m
(pass `--vehicle-size 4.5,1.8` to the import).
Errors go to stderr and the exit code is non-zero.
"""

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import sumo_peer

LEFT_BORDER_D = sumo_peer.MAIN_LANES * sumo_peer.LANE_WIDTH_M
TYPES = {
    "cautious": {"probability": "0.25", "accel": "1.2", "decel": "2.5", "tau": "1.8", "minGap": "3.0",
                 "speedFactor": "0.90", "lcAssertive": "0.7", "lcSpeedGain": "0.5"},
    "standard": {"probability": "0.55", "accel": "1.8", "decel": "3.0", "tau": "1.2", "minGap": "2.5",
                 "speedFactor": "1.00", "lcAssertive": "1.0", "lcSpeedGain": "1.0"},
    "sporty": {"probability": "0.20", "accel": "2.8", "decel": "4.0", "tau": "0.7", "minGap": "1.5",
               "speedFactor": "1.15", "lcAssertive": "2.5", "lcSpeedGain": "2.0"},
}


def main():
    """Build the network, run SUMO with FCD output, report the file written."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="FCD XML file to write")
    parser.add_argument("--warmup-s", type=float, default=120.0, help="simulated seconds before recording")
    parser.add_argument("--minutes", type=float, default=10.0, help="recorded minutes")
    parser.add_argument("--seed", type=int, default=1, help="SUMO random seed")
    args = parser.parse_args()
    if args.warmup_s < 0 or args.minutes <= 0:
        sumo_peer.fail("--warmup-s must be >= 0 and --minutes > 0")
    import sumo
    os.environ["SUMO_HOME"] = sumo.SUMO_HOME
    bin_dir = Path(sumo.SUMO_HOME) / "bin"
    end_s = args.warmup_s + 60.0 * args.minutes
    out = args.out.resolve()
    with tempfile.TemporaryDirectory(prefix="sumo_fcd_") as workdir:
        workdir = Path(workdir)
        net = sumo_peer.build_network(workdir, str(bin_dir / "netconvert"), LEFT_BORDER_D, normalize=False)
        vehicle = {k: v for k, v in sumo_peer.VEHICLE.items() if k != "decel"}
        types = [("vType", {"id": name, "carFollowModel": "IDM", **vehicle, **params}, [])
                 for name, params in TYPES.items()]
        routes = sumo_peer.write_routes(workdir, end_s, sumo_peer.MAIN_FLOW_VPH, sumo_peer.RAMP_FLOW_VPH, types)
        partial = out.with_name(f".{out.name}.tmp")
        result = subprocess.run([str(bin_dir / "sumo"), "--net-file", net.name, "--route-files", routes.name,
                                 "--begin", "0", "--end", f"{end_s}", "--step-length", f"{sumo_peer.STEP_LENGTH_S}",
                                 "--seed", str(args.seed), "--no-step-log", "true", "--precision", "4",
                                 # Lane changes over 3 s, not SUMO's default jump of a lane in one step.
                                 "--lanechange.duration", "3",
                                 "--fcd-output", str(partial), "--fcd-output.attributes", "x,y,angle,type,speed,lane",
                                 "--device.fcd.begin", f"{args.warmup_s}"],
                                cwd=workdir, capture_output=True, text=True)
        if result.returncode != 0:
            partial.unlink(missing_ok=True)
            sumo_peer.fail(f"sumo failed (exit {result.returncode}):\n{result.stderr.strip()}")
        sys.stderr.write(result.stderr)
        partial.replace(out)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): {args.minutes:g} min after {args.warmup_s:g} s, seed {args.seed}")


if __name__ == "__main__":
    main()
