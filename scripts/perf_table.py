"""Print the README's performance table and target list from a bench JSON file.

Usage: ``python scripts/perf_table.py [reports/bench/bench.json]``. The README's
"Performance" numbers are this script's output for the committed bench file, so that they
are never typed by hand.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

BOX = ["daqp-direct", "quadprog-direct", "proxqp-warm", "qp-daqp", "qp-quadprog", "qp-proxqp",
       "vprnn-bounded", "cvxpy-daqp", "cvxpy-proxqp"]
UNBOXED = ["vprnn", "znn", "nullspace", "mpc-rti", "mpc"]
TORQUE_AND_PEERS = ["tsid-qp", "hqp", "ddp-mpc-rti", "ddp-mpc", "pink"]


def _floors(e: dict) -> str:
    f = e.get("floor") or {}
    if "compiled_tick_us" in f:
        return f"compiled tick {f['compiled_tick_us']:.1f}"
    if "qp_data_us" in f and "solve_us" in f:
        return f"{f['qp_data_us']:.1f} + {f['solve_us']:.1f}"
    return ""


def _row(name: str, e: dict) -> str:
    if "median_us" not in e:
        return f"| `{name}` | {e.get('error', 'not run')} | | | | | | |"
    ovh = e.get("overhead_us")
    sit = e.get("solve_in_tick_us")
    return (f"| `{name}` | {e['median_us']:.1f} | {e['p99_us']:.1f} | {e['max_us']:.0f} | "
            f"{e['setup_s']:.3f} | {_floors(e)} | {'' if ovh is None else f'{ovh:.1f}'} | "
            f"{'' if sit is None else f'{sit:.1f}'} |")


def main(path: str = "reports/bench/bench.json") -> int:
    """Print the table, floors and targets of the bench file at ``path``."""
    b = json.loads(Path(path).read_text())
    m = b["methods"]
    commit = b["machine"].get("git_commit")
    at = f", commit `{commit[:7]}`" if commit else ""
    out = [f"(one run, {b['machine']['date']}{at}, {b['ticks']} ticks of `{b['problem']}` per "
           "method)",
           "",
           "| method | median [µs] | p99 [µs] | max [µs] | setup [s] | timing floors: QP data + solver [µs] "
           "| overhead [µs] | solver inside the ticks [µs] |",
           "|---|---|---|---|---|---|---|---|",
           "| *enforcing the joint-limit box Ω:* | | | | | | | |"]
    out += [_row(k, m[k]) for k in BOX if k in m]
    out.append("| *unbounded (no box; the paper's dynamics), and the null-space and NMPC methods:* "
               "| | | | | | | |")
    out += [_row(k, m[k]) for k in UNBOXED if k in m]
    out.append("| *torque level (dynamic regime; the tick without the plant's physics), and the peer "
               "`pink`:* | | | | | | | |")
    out += [_row(k, m[k]) for k in TORQUE_AND_PEERS if k in m]
    bat = b.get("batched", {}).get("vprnn", {})
    for key, label in (("1000", "one core"), ("openmp_1000", "OpenMP, 2 cores")):
        if "us_per_run_tick" in bat.get(key, {}):
            out.append(f"| batched `vprnn`, N = 1000, per run-tick (CasADi `map`, {label}) | "
                       f"{bat[key]['us_per_run_tick']:.2f} | | | | | | |")
    ref = b.get("reference", {})
    if "t_wall_total" in ref:
        out.append(f"| offline trajectory reference, {ref['duration']:g} s at "
                   f"{1 / ref['grid_dt']:g} Hz (IPOPT, {ref['iterations']} iterations, exact "
                   f"Hessian) | {ref['t_wall_total']:.2f} s | | | | | | |")
    fl = b["floor"]
    out += ["", f"Timing floors: one fused kinematics call {fl['fused_kinematics_fast_us']:.2f} µs, one "
            f"empty compiled call {fl['empty_call_fast_us']:.2f} µs (CasADi VM: "
            f"{fl['fused_kinematics_vm_us']:.1f} / {fl['empty_call_vm_us']:.1f} µs)."]
    dyn = b.get("dynamic", {}).get("vprnn", {})
    if "real_time_factor" in dyn:
        out[-1] += (f" Dynamic regime: {b['dynamic']['simulated_s']:g} s at 1 kHz with VPRNN "
                    f"runs {dyn['real_time_factor']:.2f}x faster than real time.")
    out += ["", "Targets, as the bench checks them (`targets` in the JSON):", ""]
    for t in b["targets"]:
        val = t["measured"]
        v = "n/a" if val is None else (f"{val:.4g}")
        out.append(f"- {t['target']}: {v} — " + ("**met**" if t["met"] else t["note"]))
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
