#!/usr/bin/env bash
# The GPU path end to end, one script that a GPU machine with the project's
# PyTorch wheel runs in under 8 minutes:
#
#   1. `cusgail-learner bench --device D`: the learner's PPO and
#      discriminator updates in samples/s on the device (inference and
#      rollouts stay on the CPU, as the actors run them),
#   2. `cusgail-learner parallel-check --devices LIST`: the data-parallel
#      update on the devices against the same update on one CPU replica,
#   3. a short local-mode run of the default experiment training on the
#      device (`cusgail local --devices D`), evaluated on the test road,
#
# then prints one JSON summary on stdout (and writes it to OUT/summary.json);
# exit 0 only if every step succeeded and the update on the devices agrees
# with the CPU's.
#
#   scripts/gpu-check.sh [--device cuda:0 | cuda:0,cuda:1 | cpu] [--local-seconds 180] [--out out/gpu-check] [--prebuilt]
#
# Sets up and builds first (the build of scripts/test.sh, nothing when the
# binaries are up to date); `--prebuilt` takes target/release's binaries as
# they are (carried to a machine without a toolchain). `--device cpu` runs the same
# steps on the CPU; tests/gpu_check.rs does, so that the script cannot fail
# on a typo the day it runs on a GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
device=cuda:0
seconds=180
out=out/gpu-check
prebuilt=false
while [ $# -gt 0 ]; do
    case "$1" in
        --device) device=${2:?--device takes a device list}; shift 2 ;;
        --local-seconds) seconds=${2:?--local-seconds takes seconds}; shift 2 ;;
        --out) out=${2:?--out takes a directory}; shift 2 ;;
        --prebuilt) prebuilt=true; shift ;;
        *) echo "gpu-check: unknown argument $1 (use --device, --local-seconds, --out, --prebuilt)" >&2; exit 2 ;;
    esac
done
if ! [[ $seconds =~ ^[1-9][0-9]*$ ]] || [ "$seconds" -lt 10 ]; then
    echo "gpu-check: --local-seconds takes a whole number of seconds, at least 10 (got $seconds)" >&2
    exit 2
fi
first=${device%%,*}
bins=target/release
if [ "$prebuilt" = false ]; then
    scripts/setup.sh >&2
    cargo build --workspace --release --locked --bins --tests >&2
elif [ ! -x "$bins/cusgail" ] || [ ! -x "$bins/cusgail-learner" ]; then
    echo "gpu-check: --prebuilt, but $bins/cusgail and $bins/cusgail-learner are not both there" >&2
    exit 2
fi
mkdir -p "$out"
rm -rf "$out/local"
# Step durations, s: `lap` sets $lap_s to the seconds since the last lap.
step_end=$(date +%s)
lap() { local now; now=$(date +%s); lap_s=$((now - step_end)); step_end=$now; }

ok_bench=true
"$bins/cusgail-learner" bench --device "$first" --json --no-python --rollout-steps 500 > "$out/bench.json" \
    2> "$out/bench.log" || ok_bench=false
lap
bench_s=$lap_s

ok_parallel=true
"$bins/cusgail-learner" parallel-check --devices "$device" --json > "$out/parallel.json" \
    2> "$out/parallel.log" || ok_parallel=false
lap
parallel_s=$lap_s

# The default experiment, cut to the time given; a shorter evaluation.
config="$out/ps-gail.toml"
sed -e "s/^max_duration_s = .*/max_duration_s = $seconds.0/" \
    -e 's/^realism_rollouts = .*/realism_rollouts = 0/' \
    -e 's/^episodes = .*/episodes = 4/' experiments/ps-gail.toml > "$config"
for key in "max_duration_s = $seconds.0" "realism_rollouts = 0" "episodes = 4"; do
    grep -qx "$key" "$config" || { echo "gpu-check: experiments/ps-gail.toml has no line to set $key" >&2; exit 1; }
done
ok_local=true
timeout $((seconds + 300)) "$bins/cusgail" local --config "$config" --devices "$device" --out "$out/local" \
    > "$out/local.log" 2>&1 || ok_local=false
lap
local_s=$lap_s

python3 - "$out" "$device" "$ok_bench" "$ok_parallel" "$ok_local" "$bench_s" "$parallel_s" "$local_s" "$seconds" <<'EOF'
import json, pathlib, sys
out, device = pathlib.Path(sys.argv[1]), sys.argv[2]
ok = dict(zip(["bench", "parallel_check", "local"], (a == "true" for a in sys.argv[3:6])))
seconds = dict(zip(["bench", "parallel_check", "local"], map(int, sys.argv[6:9])))
def read(name):
    try:
        return json.loads((out / name).read_text())
    except (OSError, ValueError) as e:
        return {"missing": f"{name}: {e}"}
bench, parallel, local = read("bench.json"), read("parallel.json"), read("local/result.json")
summary = {
    "device": device,
    "ok": all(ok.values()) and parallel.get("agrees") is True,
    "steps_ok": ok,
    "seconds": seconds,
    "bench": {k: bench.get(k) for k in ("device", "batch", "rust_ppo_samples_per_s",
                                         "rust_discriminator_samples_per_s", "rust_combined_samples_per_s")},
    "parallel_check": parallel,
    "local": {
        "training_seconds_limit": int(sys.argv[9]),
        "iteration": local.get("iteration"),
        "env_steps": local.get("env_steps"),
        "env_steps_per_training_second": (local.get("env_steps") or 0) / int(sys.argv[9]),
        "test": local.get("test", local.get("missing")),
    },
}
text = json.dumps(summary, indent=2)
(out / "summary.json").write_text(text + "\n")
print(text)
sys.exit(0 if summary["ok"] else 1)
EOF
