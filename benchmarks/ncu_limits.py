"""What limits a kernel, from Nsight Compute's CSV (``ncu --csv --page details`` with the
SpeedOfLight, Occupancy, LaunchStats, WarpStateStats and SchedulerStats sections and the
per-reason stall metrics of ``STALL_METRICS``):

    ncu -k regex:photometric_backward --csv --page details --section SpeedOfLight ... \
        --metrics "$(python -m benchmarks.ncu_limits --metrics)" python -m benchmarks.profile_photometric > ncu.csv
    python -m benchmarks.ncu_limits ncu.csv > limits.md

Per kernel: time, SM and memory throughput against peak, registers per thread and the
occupancy they allow against the achieved one, issue-slot use, and the stall reasons
ranked by warps stalled per issued instruction (the cycles an instruction waits on each).
"""
import argparse
import csv
import io
import sys
from collections import OrderedDict
from typing import Dict, List

REASONS = ("long_scoreboard", "short_scoreboard", "wait", "barrier", "math_pipe_throttle", "mio_throttle",
           "lg_throttle", "tex_throttle", "not_selected", "selected", "no_instruction", "dispatch_stall", "membar",
           "branch_resolving", "drain", "imc_miss", "misc", "sleeping")
STALL_METRICS = [f"smsp__average_warps_issue_stalled_{r}_per_issue_active.ratio" for r in REASONS]

# Details-page rows worth a line, by their names in ncu's sections.
SUMMARY = ("Duration", "Compute (SM) Throughput", "Memory Throughput", "DRAM Throughput", "Registers Per Thread",
           "Theoretical Occupancy", "Achieved Occupancy", "Block Limit Registers", "Block Limit Shared Mem",
           "Block Limit Warps", "Issue Slots Busy", "Issued Warp Per Scheduler", "No Eligible",
           "Eligible Warps Per Scheduler", "Active Warps Per Scheduler", "Warp Cycles Per Issued Instruction")


def read(text: str) -> Dict[str, Dict[str, str]]:
    """Kernel (``ID: name``) -> metric name -> "value unit"; lines outside the CSV are skipped."""
    rows = [line for line in text.splitlines() if line.startswith('"')]
    kernels: Dict[str, Dict[str, str]] = OrderedDict()
    for r in csv.DictReader(io.StringIO("\n".join(rows))):
        name = r.get("Kernel Name", "")
        key = f'{r.get("ID", "?")}: {name.split("(")[0].replace("void ", "")}'
        unit = r.get("Metric Unit", "")
        kernels.setdefault(key, OrderedDict())[r["Metric Name"]] = f'{r["Metric Value"]} {unit}'.strip()
    return kernels


def _number(v: str) -> float:
    try:
        return float(v.split()[0].replace(",", ""))
    except (ValueError, IndexError):
        return float("nan")


def report(kernels: Dict[str, Dict[str, str]]) -> str:
    out: List[str] = []
    for k, m in kernels.items():
        out += [f"### {k}", "", "| metric | value |", "|---|---|"]
        out += [f"| {name} | {m[name]} |" for name in SUMMARY if name in m]
        stalls = sorted(((_number(m[s]), r) for s, r in zip(STALL_METRICS, REASONS) if s in m), reverse=True)
        total = sum(v for v, _ in stalls if v == v)
        if stalls:
            out += ["", "| stall reason | warps stalled per issued instruction | share |", "|---|---|---|"]
            out += [f"| {r} | {v:.2f} | {v / total:.0%} |" for v, r in stalls if v == v and v > 0.005 * total]
        out.append("")
    return "\n".join(out)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("csv", nargs="?", help="ncu's --csv --page details output")
    p.add_argument("--metrics", action="store_true", help="print the stall metrics for ncu --metrics and exit")
    a = p.parse_args(argv)
    if a.metrics:
        print(",".join(STALL_METRICS))
        return
    if not a.csv:
        p.error("give the CSV file (or --metrics)")
    with open(a.csv) as f:
        kernels = read(f.read())
    if not kernels:
        sys.exit(f"{a.csv}: no ncu CSV rows")
    print(report(kernels))


if __name__ == "__main__":
    main()
