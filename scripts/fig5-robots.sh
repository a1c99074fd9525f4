#!/usr/bin/env bash
# Fig. 5 with robot dynamics: the two-robot merge of scenarios/lab-2-robots.toml with both
# vehicles fake robots (scenarios/lab-robots-two.toml: drive lag, input delay, motion capture
# noise, dropouts and latency), event-triggered against time-driven, for a few entry gaps of
# the merging robot. Prints one line per run: min true b2, QPs (infeasible), V2I messages, and
# the robots' lateral tracking error p99. Needs a built binary (cargo build --release -p mergebed).
# Usage: scripts/fig5-robots.sh [T2...]   (the merging robot's arrival times; default 0.1..0.5)
#        REPEAT=N scripts/fig5-robots.sh 0.3   (N runs per point: realtime runs differ)
#        ROWS=braking-aware scripts/fig5-robots.sh 0.3   (control.rows of the runs)
set -euo pipefail
root=$(cd "$(dirname "$0")/.." && pwd)
bin="$root/target/release/mergebed"
out=${OUT:-$(mktemp -d)}
gaps=("$@")
[ ${#gaps[@]} -eq 0 ] && gaps=(0.1 0.2 0.3 0.4 0.5)
port=${PORT:-7461}
rows=(--set "control.rows=${ROWS:-paper}")
echo "t2 mode min_b2 violations(controller+unavoidable) qps infeasible v2i_messages lateral_p99_mm faults"
for t2 in "${gaps[@]}"; do
 for rep in $(seq 1 "${REPEAT:-1}"); do
  for mode in event time; do
    dir="$out/t2-$t2-$mode-$rep"
    mkdir -p "$dir"
    sed "s#tcp/127.0.0.1:7448#tcp/127.0.0.1:$port#" "$root/scenarios/lab-robots-two.toml" > "$dir/robots.toml"
    set_arrivals="arrivals.explicit=[{road=\"main\",t=0.0,v0=0.6},{road=\"merge\",t=$t2,v0=0.8}]"
    "$bin" fake-robots --config "$dir/robots.toml" --scenario "$root/scenarios/lab-2-robots.toml" \
      --set "$set_arrivals" --summary "$dir/fake.json" 2> "$dir/fake.err" &
    fake=$!
    "$bin" run "$root/scenarios/lab-2-robots.toml" --robots "$dir/robots.toml" --mode "$mode" \
      --set "$set_arrivals" "${rows[@]}" --out "$dir/run" --timeout 60 > "$dir/run.out" 2> "$dir/run.err" || true
    kill -TERM "$fake"; wait "$fake" || true
    python3 - "$dir/run/report.json" "$t2" "$mode" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
v2i = r["v2i_sent"]
lat = max((x["lateral_error_m"]["p99"] or 0) for x in r.get("robots", [])) * 1000
b2 = r["safety"]["min_b_merge"]
s = r["safety"]
viol = "%d(%d+%d)" % (s["violations"], s["violations_controller"], s["violations_unavoidable"])
faults = ",".join(f["kind"] for f in r["faults"]) or "-"
print(sys.argv[2], sys.argv[3], "%.4f" % b2 if b2 is not None else "-", viol, r["qp_solved"], r["qp_infeasible"], v2i, "%.1f" % lat, faults)
PY
    port=$((port + 1))
  done
 done
done
