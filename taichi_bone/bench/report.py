"""The one report of a benchmark run: ``bench.json`` (every row, the summaries, the targets) and ``bench.txt``
(a plain-text table, the notes, the targets and the hardware limit)."""
from __future__ import annotations

import json
import os
from pathlib import Path


def write_report(out: Path, report: dict) -> None:
    """bench.json and bench.txt, each replaced whole (written beside, then renamed)."""
    for name, text in (("bench.json", json.dumps(report, indent=1, default=float)),
                       ("bench.txt", format_report(report) + "\n")):
        tmp = out / (name + ".part")
        tmp.write_text(text)
        os.replace(tmp, out / name)


def fmt(x, digits=3) -> str:
    """A number for the table: 3 significant digits, exponent form outside [1e-3, 1e5); ``-`` for None."""
    if x is None:
        return "-"
    if isinstance(x, float):
        if x == 0:
            return "0"
        if abs(x) >= 1e5 or abs(x) < 1e-3:
            return f"{x:.{digits}e}"
        return f"{x:.{digits}g}"
    return str(x)


def format_report(report: dict) -> str:
    """The report as a plain-text table (one line per row), the targets and the FLOP analysis."""
    m = report["meta"]
    mach, rt = m["machine"], m["runtime"]
    lines = [(f"taichi-bone-bench{' (quick)' if m.get('quick') else ''}: commit {m['commit']}, "
              f"{mach['cpu_model']} ({mach['logical_cpus']} logical CPUs), arch {rt['arch']}, {rt['precision']}, "
              f"{rt['threads']} threads"
              f"{' pinned to CPUs ' + ','.join(map(str, rt['pinned_cpus'])) if rt.get('pinned_cpus') else ''}, "
              f"taichi {rt['taichi']}, total {m.get('total_s', 0):.1f} s"),
             f"load average at start {fmt(mach.get('loadavg_start'))}, end {fmt(mach.get('loadavg_end'))}"]
    if not m.get("complete", True):
        lines.append(f"PARTIAL: groups done {', '.join(m.get('done', []))} of {', '.join(m.get('groups', []))}")
    lines.append("")
    head = ("group", "case", "arch", "prec", "thr", "grid", "n_rve", "dt", "substeps", "compile_s", "run_s",
            "value", "unit", "metric")
    table = [head]
    for r in report["rows"]:
        table.append((r["group"], r["case"], r["arch"], r["precision"], str(r["threads"]),
                      fmt(r["spacing_mm"]), fmt(r["n_rve"]), fmt(r["dt_day"]), fmt(r["n_substeps"]),
                      fmt(r["compile_s"]), fmt(r["run_s"]), fmt(r["value"]), r["unit"], r["metric"]))
    widths = [max(len(row[i]) for row in table) for i in range(len(head))]
    for j, row in enumerate(table):
        lines.append("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip())
        if j == 0:
            lines.append("  ".join("-" * w for w in widths))
    notes = [f"  [{r['group']}] {r['case']}: {r['note']}" for r in report["rows"] if r.get("note")]
    if notes:
        lines += ["", "notes:"] + notes
    if report.get("targets"):
        lines += ["", "targets:"]
        for t in report["targets"]:
            state = ("MET" if t["met"] else "MISSED") if t.get("applies", True) else "n/a in quick mode"
            lines.append(f"  {t['target']}: {fmt(float(t['value']))} {t['unit']} -> {state}"
                         + (f" ({t['detail']})" if t.get("detail") else ""))
    pk = report["summary"].get("peak")
    if pk:
        lines += ["", "hardware limit:",
                  (f"  matmul peak {pk['matmul_gflops']:.1f} GFLOP/s, Taichi scalar peak "
                   f"{pk['taichi_scalar_gflops']:.2f} GFLOP/s")]
        for scheme, k in pk.get("kernels", {}).items():
            counts = pk["flops_per_ros4_step" if scheme == "ros4" else "flops_per_substep"]
            lines.append(f"  {scheme}: ops per {k['unit']} {counts} = {k['flops']} ({k['weighted_add_equivalents']:.0f} "
                         f"add-equivalents), throughput bound {k['predicted_ns']:.1f} ns"
                         + (f"; measured {k['measured_ns']:.1f} ns = {k['factor_vs_throughput_bound']:.2f}x the bound, "
                            f"{k['gflops']:.2f} GFLOP/s ({100 * k['fraction_of_matmul_peak']:.1f} % of matmul peak)"
                            if "measured_ns" in k else ""))
    return "\n".join(lines)
