#!/usr/bin/env bash
# Wall time and memory of whole `klguard run`s of the paper scenario at several particle
# counts, with one producer, with shards, and with a shard through the zenoh relay
# (--loopback): the README's "Figures of scale". Memory is the peak of the summed
# resident set of every process of the run (the launcher and all its children, one
# process group), sampled every 0.1 s from /proc.
#
#   cargo build --release --workspace && benches/scale.sh OUTDIR N...
#
# Prints one line per run: particles, mode, wall seconds, peak total RSS (MB), and
# keeps each run's report under OUTDIR/<mode>-<N>/.
set -euo pipefail
out=${1:?usage: benches/scale.sh OUTDIR N...}
shift
bin=$(cd "$(dirname "$0")/.." && pwd)/target/release
scenario=$(cd "$(dirname "$0")/.." && pwd)/scenarios/paper-sigma5e-6.toml
modes=${KLGUARD_SCALE_MODES:-"one shards2 zenoh2"}
mkdir -p "$out"
printf '%-10s %-8s %8s %10s\n' particles mode wall_s peak_MB
for n in "$@"; do
  for mode in $modes; do
    case $mode in
      one) extra=() ;;
      shards2) extra=(--shards 2) ;;
      zenoh2) extra=(--shards 2 --remote-shards 1 --loopback) ;;
      *) echo "unknown mode $mode" >&2; exit 2 ;;
    esac
    dir="$out/$mode-$n"
    rm -rf "$dir"
    start=$(date +%s.%N)
    setsid "$bin/klguard" run --scenario "$scenario" --out "$dir" --particles "$n" \
      --seed 1 --timeout 3600 "${extra[@]}" >"$out/$mode-$n.log" 2>&1 &
    pid=$!
    peak=0
    while kill -0 "$pid" 2>/dev/null; do
      kb=$( (ps -o rss= -g "$pid" 2>/dev/null || true) | awk '{s += $1} END {print s + 0}')
      [ "$kb" -gt "$peak" ] && peak=$kb
      sleep 0.1
    done
    wait "$pid" || { echo "run $mode $n failed: see $out/$mode-$n.log" >&2; exit 1; }
    end=$(date +%s.%N)
    awk -v n="$n" -v m="$mode" -v a="$start" -v b="$end" -v kb="$peak" \
      'BEGIN { printf "%-10s %-8s %8.1f %10.0f\n", n, m, b - a, kb / 1024 }'
  done
done
