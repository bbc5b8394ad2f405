#!/usr/bin/env python3
"""The table of bench/cpu-bill.sh from its stage results (issue 19).

    python3 tools/cpu_bill_report.py OUT_DIR JSON_FILE

Reads OUT_DIR/<wait>-<tune>/round-<k>/process_set.json (latency-bench's stage
summaries, run with --observers) and gives, per configuration, the median over the
rounds (and the range) of each process's CPU (% of one core) and of rt-loop's and
plant-sim's deadline misses. Prints the table, writes JSON_FILE.
"""

import json
import pathlib
import statistics
import sys

PROCESSES = ["plant-sim", "rt-loop", "analyzer", "supervisor"]
CONFIGS = ["spin-no-tune", "spin-tune", "sleep-spin-no-tune", "sleep-spin-tune"]


def spread(values):
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "rounds": values}


def main():
    out, json_file = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
    configs = {}
    for name in CONFIGS:
        rounds = sorted((out / name).glob("round-*"), key=lambda p: int(p.name.split("-")[1]))
        if not rounds:
            continue
        cpu = {p: [] for p in PROCESSES}
        misses = {"rt_loop_late_commands": [], "plant_sim_tick_overruns": [], "plant_sim_commands_missing": []}
        for r in rounds:
            s = json.loads((r / "process_set.json").read_text())
            seen = {c["process"]: c["percent_of_core"] for c in s["cpu"]}
            for p in PROCESSES:
                if p not in seen:
                    sys.exit(f"{r}: no CPU figure for {p} (was the stage run with --observers?)")
                cpu[p].append(seen[p])
            for k in misses:
                misses[k].append(s["counters"][k])
        configs[name] = {
            "rounds": len(rounds),
            "cpu_percent": {p: spread(v) for p, v in cpu.items()},
            "total_percent": spread([sum(cpu[p][i] for p in PROCESSES) for i in range(len(rounds))]),
            "deadline_misses": {k: spread(v) for k, v in misses.items()},
        }
    if not configs:
        sys.exit(f"{out}: no stage results")
    print("CPU at 20 kHz, % of one core (median over the rounds [range])")
    print(f"{'configuration':<20}" + "".join(f"{p:>22}" for p in PROCESSES + ["total"]) + f"{'rt-loop late':>14}")
    for name, c in configs.items():
        cells = [c["cpu_percent"][p] for p in PROCESSES] + [c["total_percent"]]
        row = "".join(f"{x['median']:>9.1f} [{x['min']:5.1f}..{x['max']:5.1f}]" for x in cells)
        late = c["deadline_misses"]["rt_loop_late_commands"]["median"]
        print(f"{name:<20}{row}{late:>14.0f}")
    json_file.write_text(json.dumps({"configs": configs}, indent=2) + "\n")
    print(f"json: {json_file}")


if __name__ == "__main__":
    main()
