#!/usr/bin/env bash
# Wall time, CPU time and memory of whole `klguard run`s of the scale scenario
# (scenarios/paper-scale.toml: the paper's, k-NN estimate off) at several particle
# counts, with one truth process, with two shards, and with shard 1 through the zenoh
# relay (--loopback): the README's "Figures of scale".
#
#   cargo build --release --workspace && benches/scale.sh OUTDIR N...
#
# KLGUARD_SCALE_MODES picks the modes (default "one shards2 zenoh2"). Prints one line
# per run: particles, mode, wall seconds, CPU seconds (user + sys of the launcher and
# every process it waited for), the peak of the summed resident set of all the run's
# processes (one session, sampled every 0.1 s from /proc), the load average at
# the start and the end, and each process's own peak resident set (VmHWM, MB). Each
# run's report stays under OUTDIR/<mode>-<N>/.
set -euo pipefail
out=${1:?usage: benches/scale.sh OUTDIR N...}
shift
root=$(cd "$(dirname "$0")/.." && pwd)
bin=$root/target/release
scenario=$root/scenarios/paper-scale.toml
modes=${KLGUARD_SCALE_MODES:-"one shards2 zenoh2"}
mkdir -p "$out"
load() { cut -d' ' -f1 /proc/loadavg; }
printf '%-9s %-8s %7s %7s %8s %11s  %s\n' particles mode wall_s cpu_s peak_MB load per-process_peak_MB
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
    load0=$(load)
    start=$(date +%s.%N)
    setsid /usr/bin/time -f '%U %S' -o "$out/$mode-$n.time" "$bin/klguard" run \
      --scenario "$scenario" --out "$dir" --particles "$n" --seed 1 --timeout 3600 \
      "${extra[@]}" >"$out/$mode-$n.log" 2>&1 &
    pid=$!
    peak=0
    declare -A hwm=()
    while kill -0 "$pid" 2>/dev/null; do
      kb=0
      for p in $(pgrep -s "$pid" 2>/dev/null || true); do
        st=$(cat "/proc/$p/status" 2>/dev/null) || continue
        name=$(awk '/^Name:/ {print $2}' <<<"$st")
        rss=$(awk '/^VmRSS:/ {print $2}' <<<"$st")
        h=$(awk '/^VmHWM:/ {print $2}' <<<"$st")
        [ -n "$rss" ] || continue
        kb=$((kb + rss))
        [ "${hwm[$p]:-0 x}" = "0 x" ] && hwm[$p]="0 $name"
        [ "$h" -gt "${hwm[$p]%% *}" ] && hwm[$p]="$h $name"
      done
      [ "$kb" -gt "$peak" ] && peak=$kb
      sleep 0.1
    done
    wait "$pid" || { echo "run $mode $n failed: see $out/$mode-$n.log" >&2; exit 1; }
    end=$(date +%s.%N)
    procs=$(for p in "${!hwm[@]}"; do echo "${hwm[$p]}"; done |
      awk '$2 != "time" && $2 != "klguard" || $1 > 20000 {printf "%s %.0f, ", $2, $1 / 1024}' | sed 's/, $//')
    unset hwm
    awk -v n="$n" -v m="$mode" -v a="$start" -v b="$end" -v kb="$peak" -v l0="$load0" \
      -v l1="$(load)" -v cpu="$(awk '{print $1 + $2}' "$out/$mode-$n.time")" -v p="$procs" \
      'BEGIN { printf "%-9s %-8s %7.1f %7.1f %8.0f %5s-%-5s  %s\n", n, m, b - a, cpu, kb / 1024, l0, l1, p }'
  done
done
