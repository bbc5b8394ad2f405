#!/usr/bin/env python3
"""The table of bench/rate-scan.sh from its stage results (issue 19).

    python3 tools/rate_scan_report.py OUT_DIR JSON_FILE

Reads OUT_DIR/<rate>/round-<k>/set/process_set.json and .../bare/bare_pacing.json
(latency-bench's stage summaries), and for each rate gives the median over the rounds
(and the range) of: the I/O process's tick lateness p50/p99/p99.9 and its ratio to the
bare pacing loop's (1 µs floor on the denominator; the bare loop runs beside a busy RT
core, as the set's I/O process runs beside rt-loop), rt-loop's period p99, its deadline
misses (count, per cent of its cycles), sample→command p50/p99/p99.9, and the CPU of
each process. Prints the table, writes JSON_FILE.

rt-loop's lateness is how long after its event its thread ran on it: the sample's
reception minus its publication (rt-loop's `transport` histogram). It is the like of the
bare loop's lateness, its wake-up minus its deadline: rt-loop is not paced, it reacts to
each sample, so its event is the sample's publication, not a grid deadline. Its ratio to
the bare loop's (the same 1 µs floor) is the issue's "rt-loop's lateness p99 within 1.2×
the bare loop's", judged per rate (`rt_loop_lateness_target_met`).
"""

import json
import pathlib
import statistics
import sys

FLOOR_NS = 1000.0
TARGET_RATIO = 1.2


def load(path):
    return json.loads(path.read_text())


def spread(values):
    return {"median": statistics.median(values), "min": min(values), "max": max(values), "rounds": values}


def main():
    out, json_file = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
    refused = (out / "refused.txt").read_text().splitlines() if (out / "refused.txt").exists() else []
    rates = []
    for rate_dir in sorted((p for p in out.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name)):
        rate = int(rate_dir.name)
        rounds = sorted(rate_dir.glob("round-*"), key=lambda p: int(p.name.split("-")[1]))
        row = {"rate_hz": rate, "period_us": 1e6 / rate, "rounds": len(rounds)}
        per = {}
        for r in rounds:
            s = load(r / "set" / "process_set.json")
            b = load(r / "bare" / "bare_pacing.json")
            tick, bare = s["histograms"]["tick_lateness"], b["histograms"]["lateness"]
            s2c = s["histograms"]["rt_loop.sample_to_command"]
            rt_late = s["histograms"]["rt_loop.transport"]
            cycles = max(s["counters"].get("rt_loop_cycles", 0), 1)
            misses = s["counters"].get("rt_loop_late_commands", 0)
            values = {
                "tick_lateness_p50_us": tick["p50_ns"] / 1e3,
                "tick_lateness_p99_us": tick["p99_ns"] / 1e3,
                "tick_lateness_p999_us": tick["p999_ns"] / 1e3,
                "bare_lateness_p50_us": bare["p50_ns"] / 1e3,
                "bare_lateness_p99_us": bare["p99_ns"] / 1e3,
                "bare_lateness_p999_us": bare["p999_ns"] / 1e3,
                "ratio_p50": tick["p50_ns"] / max(bare["p50_ns"], FLOOR_NS),
                "ratio_p99": tick["p99_ns"] / max(bare["p99_ns"], FLOOR_NS),
                "ratio_p999": tick["p999_ns"] / max(bare["p999_ns"], FLOOR_NS),
                "rt_loop_period_p99_us": s["histograms"]["rt_loop.period"]["p99_ns"] / 1e3,
                "rt_loop_lateness_p50_us": rt_late["p50_ns"] / 1e3,
                "rt_loop_lateness_p99_us": rt_late["p99_ns"] / 1e3,
                "rt_loop_lateness_p999_us": rt_late["p999_ns"] / 1e3,
                "rt_loop_lateness_ratio_p99": rt_late["p99_ns"] / max(bare["p99_ns"], FLOOR_NS),
                "misses": misses,
                "misses_percent": 100.0 * misses / cycles,
                "sample_to_command_p50_us": s2c["p50_ns"] / 1e3,
                "sample_to_command_p99_us": s2c["p99_ns"] / 1e3,
                "sample_to_command_p999_us": s2c["p999_ns"] / 1e3,
            }
            for c in s["cpu"]:
                values[f"cpu_percent[{c['process']}]"] = c["percent_of_core"]
            for c in b["cpu"]:
                name = "bare loop's busy core" if c["process"] == "busy core" else "bare pacing loop"
                values[f"cpu_percent[{name}]"] = c["percent_of_core"]
            for k, v in values.items():
                per.setdefault(k, []).append(v)
        # rt-loop's period p99 against the bare loop's lateness p99 + the period is not
        # like with like; the ratio kept is its jitter: |p99 - period| against the bare
        # loop's lateness p99 (1 µs floor).
        per["rt_loop_period_jitter_ratio"] = [
            abs(p99 - row["period_us"]) / max(bare, FLOOR_NS / 1e3)
            for p99, bare in zip(per["rt_loop_period_p99_us"], per["bare_lateness_p99_us"])
        ]
        row.update({k: spread(v) for k, v in per.items()})
        row["rt_loop_lateness_target_met"] = row["rt_loop_lateness_ratio_p99"]["median"] <= TARGET_RATIO
        rates.append(row)
    report = {"refused": refused, "rates": rates}
    json_file.write_text(json.dumps(report, indent=1))
    print("rate   tick lateness p50/p99/p99.9 (us)   ratio to bare p50/p99/p99.9   rt-loop lateness p99 (us), / bare"
          "   rt-loop misses (%)   s->c p50/p99/p99.9 (us)")
    for r in rates:
        m = lambda k: r[k]["median"]
        print(f"{r['rate_hz'] / 1e3:5.0f} kHz  {m('tick_lateness_p50_us'):6.2f} {m('tick_lateness_p99_us'):7.2f} "
              f"{m('tick_lateness_p999_us'):8.2f}   {m('ratio_p50'):5.2f} {m('ratio_p99'):5.2f} {m('ratio_p999'):5.2f}"
              f"   {m('rt_loop_lateness_p99_us'):7.2f}, {m('rt_loop_lateness_ratio_p99'):5.2f}"
              f"{' (met)' if r['rt_loop_lateness_target_met'] else ' (missed)'}"
              f"   {m('misses'):8.0f} ({m('misses_percent'):.3f} %)   {m('sample_to_command_p50_us'):6.2f} "
              f"{m('sample_to_command_p99_us'):7.2f} {m('sample_to_command_p999_us'):8.2f}")
    for line in refused:
        print(line)
    print("written", json_file)


if __name__ == "__main__":
    main()
