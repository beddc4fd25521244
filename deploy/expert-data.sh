#!/bin/sh
# The cluster's expert data in /data, as local mode makes it: training
# (merge, interchange), test (offramp) and validation (arterial) data, with
# the first training data set's driver classifier on all of them. What is
# there already is kept. Generation is deterministic (same seed, same
# bytes), so every Kubernetes pod that makes its own copy gets the same data.
set -eu
cd /data
# Several containers may share the volume (the two-host layout's edge
# actors make their copy as they start): one generates, the others wait and
# then find the files there. Two writers of one file would mix their bytes.
exec 9> .expert-data.lock
flock 9
generate() { test -s "$1" || cusgail data generate --scenario "$2" --minutes "$3" --seed "$4" --no-scene --out "$1"; }
generate merge-expert.mcap merge 10 1
generate interchange-expert.mcap interchange 5 5
generate offramp-expert.mcap offramp 5 2
generate arterial-validation.mcap arterial 5 4
cusgail data styles merge-expert.mcap > /dev/null 2>&1 || cusgail data classify merge-expert.mcap
for f in interchange-expert offramp-expert arterial-validation; do
    cusgail data classify "$f.mcap" --model-from merge-expert.mcap
done
