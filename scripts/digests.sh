#!/usr/bin/env bash
# Digests of the reports a change must not move: `mergebed sim` (the in-process bus; lockstep
# over Zenoh gives the same reports bit for bit, tests/e2e) of lab-5, table1-paper and the crowd,
# in both modes. Each line: scenario, mode, sha256 of report.json without `timing` and `wall`
# (the only keys that differ between two equal runs), sha256 of events.csv.
#
#   scripts/digests.sh [MERGEBED] > before.txt   # then, after the change: diff before.txt -
#
# Extra arguments after the binary go to every `sim` (e.g. --set control.kind=...).
set -euo pipefail
bin=${1:-target/release/mergebed}
shift || true
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for scenario in lab-5-robots table1-paper crowd; do
    for mode in event time; do
        dir="$out/$scenario-$mode"
        "$bin" sim "scenarios/$scenario.toml" --mode "$mode" --no-record --out "$dir" "$@" >/dev/null
        report=$(jq -S 'del(.timing, .wall)' "$dir/report.json" | sha256sum | cut -c1-16)
        events=$(sha256sum <"$dir/events.csv" | cut -c1-16)
        echo "$scenario $mode report=$report events=$events"
    done
done
