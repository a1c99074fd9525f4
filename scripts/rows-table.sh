#!/usr/bin/env bash
# The paper's CBF rows against the braking-aware ones (control.rows), both modes, on the same
# traffic: table1-paper seeds 1..20 and crowd.toml (its own seed). Writes the reports under
# $OUT and prints the table of docs/benchmarks.md, "Braking-aware rows: the summary"
# (scripts/rows_table.py sums them).
#
#   cargo build --release -p mergebed && scripts/rows-table.sh
#   SEEDS="1 2 3" OUT=/tmp/rows scripts/rows-table.sh
#   SET="arrivals.insertion=when-safe" scripts/rows-table.sh   (--set for every run; several
#   KEY=VALUE separated by spaces)
set -euo pipefail
cd "$(dirname "$0")/.."
BIN=${MERGEBED:-target/release/mergebed}
OUT=${OUT:-runs/rows-table}
SEEDS=${SEEDS:-$(seq 1 20)}
CROWD_SEEDS=${CROWD_SEEDS:-11}  # crowd.toml's own seed
sweep=(--sweep control.rows=paper,braking-aware)
for kv in ${SET:-}; do sweep+=(--set "$kv"); done
for s in $SEEDS; do
  "$BIN" compare scenarios/table1-paper.toml --seed "$s" "${sweep[@]}" \
    --out "$OUT/table1-paper/seed$s" > /dev/null
done
for s in $CROWD_SEEDS; do
  "$BIN" compare scenarios/crowd.toml --seed "$s" "${sweep[@]}" --out "$OUT/crowd/seed$s" > /dev/null
done
python3 scripts/rows_table.py "$OUT"
