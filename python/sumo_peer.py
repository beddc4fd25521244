"""SUMO peer for the side-by-side simulation benchmark (`cusgail bench sim`).

Builds the built-in "merge" training segment and its demand as a SUMO network
(plain XML through netconvert), runs SUMO headless and prints exactly one JSON
object on stdout with SUMO's own speed figures:

    python sumo_peer.py --warmup-s 120 --measure-s 300 --seed 1 [--workdir DIR] [--keep]

Output keys: sumo_version; ups (SUMO's UPS from --duration-log.statistics, whole
run); wall_s (SUMO's reported Duration of the simulation loop); vehicle_updates
(running vehicles summed over all steps of the summary output); sim_s; steps;
mean_vehicles (mean running vehicles over the steps at or after the warm-up).
Errors go to stderr and the exit code is non-zero; SUMO's warnings are passed on
to stderr.
"""

import argparse
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

# --- Road and demand: these mirror sim/scenarios/merge.toml; keep them in step. ---
LANE_WIDTH_M = 3.75
MAIN_LANES = 3
STRAIGHT_IN_M = 700.0  # reference line: straight, then left arc, then straight
ARC_LENGTH_M = 600.0
ARC_RADIUS_M = 1200.0
STRAIGHT_OUT_M = 700.0
SPEED_LIMIT_MPS = 33.33
REDUCED_LIMIT_MPS = 27.78  # between REDUCED_FROM_M and REDUCED_TO_M
REDUCED_FROM_M = 500.0
REDUCED_TO_M = 1100.0
ACCEL_LANE_FROM_M = 300.0  # acceleration lane on the right; ramp vehicles enter here
ACCEL_LANE_TO_M = 900.0  # the acceleration lane ends here (forced merge)
RAMP_LENGTH_M = 150.0
RAMP_SPEED_MPS = 22.22
# The restricted emergency shoulder (s = 1000..2000) carries no traffic: not modelled.
# Demand defaults; `cusgail bench sim` passes the scenario's own flows.
MAIN_FLOW_VPH = 4200.0  # spread evenly over the main lanes
RAMP_FLOW_VPH = 600.0
VEHICLE = {"length": "4.5", "width": "1.8", "maxSpeed": "40", "decel": "3", "sigma": "0"}
ACCEL_VALUES = (1.5, 1.625, 1.75, 1.875, 2.0)  # accel spread 1.5..2.0 m/s^2
STEP_LENGTH_S = 0.1
MAIN_LENGTH_M = STRAIGHT_IN_M + ARC_LENGTH_M + STRAIGHT_OUT_M

# Main carriageway edges: (id, start s, end s, lanes, speed). In the 4-lane edges
# lane 0 is the acceleration lane, driven at RAMP_SPEED_MPS.
MAIN_EDGES = [
    ("main_a", 0.0, ACCEL_LANE_FROM_M, MAIN_LANES, SPEED_LIMIT_MPS),
    ("main_b1", ACCEL_LANE_FROM_M, REDUCED_FROM_M, MAIN_LANES + 1, SPEED_LIMIT_MPS),
    ("main_b2", REDUCED_FROM_M, ACCEL_LANE_TO_M, MAIN_LANES + 1, REDUCED_LIMIT_MPS),
    ("main_c1", ACCEL_LANE_TO_M, REDUCED_TO_M, MAIN_LANES, REDUCED_LIMIT_MPS),
    ("main_c2", REDUCED_TO_M, MAIN_LENGTH_M, MAIN_LANES, SPEED_LIMIT_MPS),
]


def fail(message):
    """Print an error to stderr and exit with status 1."""
    print(f"sumo_peer: error: {message}", file=sys.stderr)
    sys.exit(1)


def reference_point(s):
    """Return (x, y, heading) of the reference line (left border of the main lanes) at s."""
    if s <= STRAIGHT_IN_M:
        return s, 0.0, 0.0
    if s <= STRAIGHT_IN_M + ARC_LENGTH_M:
        phi = (s - STRAIGHT_IN_M) / ARC_RADIUS_M
        return STRAIGHT_IN_M + ARC_RADIUS_M * math.sin(phi), ARC_RADIUS_M * (1 - math.cos(phi)), phi
    x0, y0, phi = reference_point(STRAIGHT_IN_M + ARC_LENGTH_M)
    d = s - STRAIGHT_IN_M - ARC_LENGTH_M
    return x0 + d * math.cos(phi), y0 + d * math.sin(phi), phi


def format_shape(points):
    """Return the SUMO shape string for a sequence of (x, y) points."""
    return " ".join(f"{x:.3f},{y:.3f}" for x, y in points)


def offset_point(s, d):
    """Return (x, y) of the point d metres left of the reference line at s."""
    x, y, heading = reference_point(s)
    return x - d * math.sin(heading), y + d * math.cos(heading)


def reference_shape(s0, s1, step=20.0, d=0.0):
    """Return a SUMO shape string sampling the line d metres left of the reference line from s0 to s1."""
    n = max(1, math.ceil((s1 - s0) / step))
    return format_shape(offset_point(s0 + (s1 - s0) * i / n, d) for i in range(n + 1))


def write_xml(path, root_tag, children):
    """Write an XML file with root_tag holding (tag, attributes, sub-children) tuples."""
    root = ET.Element(root_tag)
    for tag, attrs, subs in children:
        element = ET.SubElement(root, tag, attrs)
        for sub_tag, sub_attrs, _ in subs:
            ET.SubElement(element, sub_tag, sub_attrs)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)


def build_network(workdir, netconvert, left_border_d=0.0, normalize=True):
    """Write plain nodes/edges/connections and build merge.net.xml with netconvert.

    The main lanes spread to the right of their edges' shape (SUMO's default), which
    lies left_border_d metres left of the reference line; normalize=False keeps
    netconvert from moving the network to the origin (so that positions stay ours).
    """
    cuts = [0.0] + [e[2] for e in MAIN_EDGES]
    nodes = [("node", {"id": f"n{int(s)}", "x": f"{x:.3f}", "y": f"{y:.3f}"}, [])
             for s, (x, y) in ((s, offset_point(s, left_border_d)) for s in cuts)]
    # The ramp comes in from the right and ends flush with the acceleration lane
    # (its left border on that of lane 0), so that the merge junction stays small.
    x, y = offset_point(ACCEL_LANE_FROM_M, left_border_d)
    y_join = y - MAIN_LANES * LANE_WIDTH_M
    ramp_shape = [(x - RAMP_LENGTH_M, y_join - 4 * LANE_WIDTH_M), (x - RAMP_LENGTH_M / 3, y_join), (x, y_join)]
    nodes.append(("node", {"id": "ramp_start", "x": f"{ramp_shape[0][0]:.3f}",
                           "y": f"{ramp_shape[0][1]:.3f}"}, []))
    edges = []
    for edge_id, s0, s1, lanes, speed in MAIN_EDGES:
        has_accel_lane = lanes > MAIN_LANES
        accel_lane = [("lane", {"index": "0", "speed": f"{RAMP_SPEED_MPS}"}, [])] if has_accel_lane else []
        edges.append(("edge", {"id": edge_id, "from": f"n{int(s0)}", "to": f"n{int(s1)}",
                               "numLanes": str(lanes), "speed": f"{speed}", "width": f"{LANE_WIDTH_M}",
                               "shape": reference_shape(s0, s1, d=left_border_d)}, accel_lane))
    edges.append(("edge", {"id": "ramp", "from": "ramp_start", "to": f"n{int(ACCEL_LANE_FROM_M)}",
                           "numLanes": "1", "speed": f"{RAMP_SPEED_MPS}", "width": f"{LANE_WIDTH_M}",
                           "length": f"{RAMP_LENGTH_M}", "shape": format_shape(ramp_shape)}, []))
    lane_maps = [("main_a", "main_b1", [(i, i + 1) for i in range(MAIN_LANES)]),
                 ("ramp", "main_b1", [(0, 0)]),
                 ("main_b1", "main_b2", [(i, i) for i in range(MAIN_LANES + 1)]),
                 # Lane 0 (acceleration lane) has no successor: SUMO forces the merge.
                 ("main_b2", "main_c1", [(i + 1, i) for i in range(MAIN_LANES)]),
                 ("main_c1", "main_c2", [(i, i) for i in range(MAIN_LANES)])]
    connections = [("connection", {"from": a, "to": b, "fromLane": str(i), "toLane": str(j)}, [])
                   for a, b, pairs in lane_maps for i, j in pairs]
    write_xml(workdir / "merge.nod.xml", "nodes", nodes)
    write_xml(workdir / "merge.edg.xml", "edges", edges)
    write_xml(workdir / "merge.con.xml", "connections", connections)
    net = workdir / "merge.net.xml"
    result = subprocess.run([netconvert, "--node-files", "merge.nod.xml", "--edge-files", "merge.edg.xml",
                             "--connection-files", "merge.con.xml", "--no-turnarounds", "true",
                             "--offset.disable-normalization", "false" if normalize else "true",
                             "--output-file", net.name],
                            cwd=workdir, capture_output=True, text=True)
    if result.returncode != 0 or not net.exists():
        fail(f"netconvert failed (exit {result.returncode}):\n{result.stderr.strip()}")
    return net


def write_routes(workdir, end_s, main_flow_vph, ramp_flow_vph, types=None):
    """Write the vehicle types (default: IDM cars of ACCEL_VALUES, equally likely) and the
    Poisson main/ramp flows drawing from them; return the file path."""
    if types is None:
        types = [("vType", {"id": f"car{i}", "accel": f"{a}", "carFollowModel": "IDM", **VEHICLE}, [])
                 for i, a in enumerate(ACCEL_VALUES)]
    distribution = ("vTypeDistribution", {"id": "car", "vTypes": " ".join(t[1]["id"] for t in types)}, [])
    rest = " ".join(e[0] for e in MAIN_EDGES[1:])
    routes = [("route", {"id": "main", "edges": f"main_a {rest}"}, []),
              ("route", {"id": "onramp", "edges": f"ramp {rest}"}, [])]
    # departSpeed="max" starves IDM insertion in SUMO (a growing queue of waiting
    # vehicles); "avg" inserts at the lane's current mean speed and meets the demand.
    common = {"type": "car", "begin": "0", "end": f"{end_s}", "departSpeed": "avg"}
    flows = [("flow", {"id": f"main{lane}", "route": "main", "departLane": str(lane),
                       "period": f"exp({main_flow_vph / MAIN_LANES / 3600:.6f})", **common}, [])
             for lane in range(MAIN_LANES)]
    flows.append(("flow", {"id": "ramp", "route": "onramp", "departLane": "0",
                           "period": f"exp({ramp_flow_vph / 3600:.6f})", **common}, []))
    path = workdir / "merge.rou.xml"
    write_xml(path, "routes", types + [distribution] + routes + flows)
    return path


def parse_statistics(stdout):
    """Return (ups, duration_s) from the "Performance:" block of SUMO's duration log."""
    block = stdout.partition("Performance:")[2]
    ups = re.search(r"^\s*UPS:\s*([0-9.eE+-]+)", block, re.MULTILINE)
    duration = re.search(r"^\s*Duration:\s*([0-9.eE+-]+)\s*(ms|s)\b", block, re.MULTILINE)
    if not ups or not duration:
        fail(f"could not find UPS/Duration in SUMO's output:\n{stdout.strip()}")
    duration_s = float(duration.group(1)) / (1000.0 if duration.group(2) == "ms" else 1.0)
    return float(ups.group(1)), duration_s


def read_summary(summary_path, warmup_s):
    """Return (running vehicles summed over all steps, mean running over steps >= warmup_s)."""
    total, measured = 0, []
    for _, step in ET.iterparse(summary_path):
        if step.tag == "step":
            running = int(step.get("running"))
            total += running
            if float(step.get("time")) >= warmup_s - 1e-9:
                measured.append(running)
    if not measured:
        fail(f"no summary steps at or after {warmup_s} s in {summary_path}")
    return total, sum(measured) / len(measured)


def run(args, workdir):
    """Build the scenario in workdir, run SUMO and return the result dictionary."""
    try:
        import sumo
    except ImportError:
        fail("the 'sumo' package is missing: pip install -r python/requirements.txt")
    os.environ["SUMO_HOME"] = sumo.SUMO_HOME  # lets SUMO validate its XML input
    bin_dir = Path(sumo.SUMO_HOME) / "bin"
    sumo_bin, netconvert = bin_dir / "sumo", bin_dir / "netconvert"
    if not sumo_bin.exists() or not netconvert.exists():
        fail(f"sumo/netconvert not found in {bin_dir}")
    end_s = args.warmup_s + args.measure_s
    net = build_network(workdir, str(netconvert))
    routes = write_routes(workdir, end_s, args.main_flow_vph, args.ramp_flow_vph)
    summary = workdir / "summary.xml"
    result = subprocess.run([str(sumo_bin), "--net-file", net.name, "--route-files", routes.name,
                             "--begin", "0", "--end", f"{end_s}", "--step-length", f"{STEP_LENGTH_S}",
                             "--seed", str(args.seed), "--duration-log.statistics", "true",
                             "--no-step-log", "true", "--summary-output", summary.name],
                            cwd=workdir, capture_output=True, text=True)
    if result.returncode != 0:
        fail(f"sumo failed (exit {result.returncode}):\n{result.stderr.strip()}")
    sys.stderr.write(result.stderr)
    ups, wall_s = parse_statistics(result.stdout)
    updates, mean_vehicles = read_summary(summary, args.warmup_s)
    version = subprocess.run([str(sumo_bin), "--version"], capture_output=True, text=True).stdout
    match = re.search(r"SUMO sumo\s+(\S+)", version)
    steps = round(end_s / STEP_LENGTH_S)
    return {"sumo_version": match.group(1) if match else version.splitlines()[0],
            "ups": ups,
            "vehicle_updates": updates,
            "wall_s": wall_s,
            "sim_s": float(end_s),
            "mean_vehicles": mean_vehicles,
            "steps": steps}


def main():
    """Parse the command line, run the benchmark and print one JSON object."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--warmup-s", type=float, default=120.0, help="simulated warm-up seconds")
    parser.add_argument("--measure-s", type=float, default=300.0, help="simulated measured seconds")
    parser.add_argument("--seed", type=int, default=1, help="SUMO random seed")
    parser.add_argument("--main-flow-vph", type=float, default=MAIN_FLOW_VPH, help="main-road demand, all lanes")
    parser.add_argument("--ramp-flow-vph", type=float, default=RAMP_FLOW_VPH, help="on-ramp demand")
    parser.add_argument("--workdir", type=Path,
                        help="work directory, never deleted (default: a temporary one)")
    parser.add_argument("--keep", action="store_true", help="keep the temporary work directory")
    args = parser.parse_args()
    if args.warmup_s < 0 or args.measure_s <= 0:
        fail("--warmup-s must be >= 0 and --measure-s > 0")
    temporary = args.workdir is None
    workdir = Path(tempfile.mkdtemp(prefix="sumo_peer_")) if temporary else args.workdir
    workdir.mkdir(parents=True, exist_ok=True)
    try:
        print(json.dumps(run(args, workdir.resolve())))
    finally:
        if temporary and not args.keep:
            shutil.rmtree(workdir, ignore_errors=True)
        elif temporary:
            print(f"sumo_peer: work directory kept: {workdir}", file=sys.stderr)


if __name__ == "__main__":
    main()
