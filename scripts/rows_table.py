#!/usr/bin/env python3
"""The rows table: sums the reports that scripts/rows-table.sh wrote, per scenario, rows and mode.

Usage: scripts/rows_table.py OUT   (OUT holds <scenario>/seed<N>/rows-<rows>/<mode>/report.json)
Prints one markdown table: QPs, infeasible QPs (by constraint, by phase, on states inside the
safe set), violations by class, mean travel time and V2I messages, summed over the seeds.
"""
import json
import pathlib
import sys
from collections import defaultdict

def main(out: pathlib.Path) -> None:
    rows = defaultdict(lambda: defaultdict(float))
    seeds = defaultdict(set)
    for path in sorted(out.glob("*/seed*/rows-*/*/report.json")):
        mode, rows_name, seed, scenario = path.parts[-2], path.parts[-3][5:], path.parts[-4], path.parts[-5]
        r = json.loads(path.read_text())
        a = rows[(scenario, rows_name, mode)]
        seeds[scenario].add(seed)
        a["runs"] += 1
        a["qp"] += r["qp_solved"]
        a["infeasible"] += r["qp_infeasible"]
        for k, v in r["qp_infeasible_by_constraint"].items():
            a["c:" + k] += v
        for k, v in r["qp_infeasible_by_phase"].items():
            a["p:" + k] += v
        a["in_safe"] += r.get("qp_infeasible_in_safe_set", 0)
        a["controller"] += r["safety"]["violations_controller"]
        a["unavoidable"] += r["safety"]["violations_unavoidable"]
        a["travel"] += r["travel_time_avg"] or 0.0
        a["v2i"] += r["v2i_sent"]
        a["incomplete"] += r["vehicles"] - r["completed"]
    print("| scenario (seeds) | rows | mode | QPs | infeasible (share) | by constraint | first second / later | inside the safe set | violations controller + unavoidable | travel time (s) | V2I messages | not completed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (scenario, rows_name, mode), a in sorted(rows.items(), key=lambda kv: (kv[0][0], kv[0][1] != "paper", kv[0][2])):
        n = a["runs"]
        by_c = ", ".join(f"{k[2:]} {int(v)}" for k, v in sorted(a.items()) if k.startswith("c:"))
        print(
            f"| {scenario} ({len(seeds[scenario])}) | {rows_name} | {mode} | {int(a['qp'])} "
            f"| {int(a['infeasible'])} ({100 * a['infeasible'] / max(a['qp'], 1):.2f}%) | {by_c or '-'} "
            f"| {int(a['p:first_second'])} / {int(a['p:later'])} | {int(a['in_safe'])} "
            f"| {int(a['controller'])} + {int(a['unavoidable'])} | {a['travel'] / n:.2f} | {int(a['v2i'])} | {int(a['incomplete'])} |"
        )


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "runs/rows-table"))
