"""A whole benchmark run: the plan's jobs in order, each row written out as it comes."""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import jax

from . import plan, report, runs
from .cases import Cases


def run(out_dir, kind: str = "quick", *, seed: int = 0, log=sys.stderr) -> dict:
    """Run the plan `kind` ("tiny", "quick" or "full") and write the outputs into out_dir."""
    jax.config.update("jax_enable_x64", True)
    out = Path(out_dir)
    t_start = time.perf_counter()
    cases = Cases(seed)
    record = dict(
        format="invlight.bench/2", quick=kind != "full", kind=kind, machine=runs.machine(),
        rows=[], scaling=[],
    )  # fmt: skip
    scratch = tempfile.TemporaryDirectory(prefix="invlight-bench-")
    jobs, ref = plan.plan(kind, cases, None if kind == "tiny" else Path(scratch.name))
    c = cases.get(ref["views"], ref["size"], free="all")
    record["reference"] = dict(
        preset="spot_sphere", views=ref["views"], width=ref["size"], height=ref["size"],
        pixels=c.pixels, free_all=c.free, free_no_cutoff=[g for g in c.free if "cutoff" not in g],
        description=(
            f"data_synth 'spot_sphere' (spotlight over a sphere on a ground plane, HDR, "
            f"local viewer), {ref['views']} views at {ref['size']}x{ref['size']}, "
            f"{c.pixels} covered pixels, seed {seed}; free 'all' = {', '.join(c.free)} "
            f"({len(c.params)} scalars); 'no-cutoff' = the same with lights.0.spot_cutoff "
            f"held at its true value."
        ),
    )  # fmt: skip

    def emit(row, where="rows"):
        row["load_average_1min"] = round(os.getloadavg()[0], 2)
        record[where].append(row)
        record["load_average_end"] = list(os.getloadavg())
        record["wall_seconds"] = time.perf_counter() - t_start
        report.write_outputs(out, record)
        log.write(
            f"[{record['wall_seconds']:7.1f} s] {row.get('sweep') or '':>10} "
            f"{row.get('method') or '':<18} {row.get('dtype') or '':<8} "
            f"{row.get('run') or report.knob_text(row):<28} {report.fmt(row.get('seconds'))} s  "
            f"err {report.fmt(row.get('param_error'))}  {row.get('status')}\n"
        )
        log.flush()

    with scratch, runs.blas_threads(1):
        record["machine"]["blas_threads"] = 1
        for job in jobs:
            late = time.perf_counter() - t_start > plan.QUICK_DEADLINE_S
            if job.optional and kind == "quick" and late:
                record.setdefault("skipped", []).append(job.describe())
                continue
            if job.emits:
                job.fn(emit=emit)
            else:
                emit(job.fn())
    record["wall_seconds"] = time.perf_counter() - t_start
    report.write_outputs(out, record)
    return record


def main(out_dir, kind: str = "quick") -> dict:
    """`invlight bench`: the benchmark `kind` into out_dir; prints where and the headline."""
    record = run(out_dir, kind)
    print(
        f"wrote {Path(out_dir) / 'results.json'}, results.md, tradeoff.png "
        f"({len(record['rows'])} rows, {record['wall_seconds']:.0f} s)"
    )
    print("\n".join(line for line in report.headline_lines(record["headline"]) if "**" in line))
    return record
