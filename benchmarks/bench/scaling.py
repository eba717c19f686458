"""The scaling study (full mode): time per step and peak memory against covered pixels,
lights and free parameters; LM, float64, on the no-cutoff set, each point in a fresh
process (`python -m bench --point SPEC`), so that its peak memory is that of one fit and
its data.  Then whether BIG (64 views at 512x512) fits in MEMORY_LIMIT_GB: run for two
steps when the pixel ladder predicts it fits in the memory available, else extrapolated,
and marked so."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil

from . import runs
from .cases import Cases

# (views, size): about 1e4 to 4.6e6 covered pixels (spot_sphere covers ~73% of each image).
PIXEL_LADDER = ((1, 128), (4, 128), (4, 256), (8, 256), (8, 512), (16, 512), (24, 512))
LIGHT_COUNTS = (1, 2, 4, 8)
GROUPS = (
    "material.diffuse", "material.ambient", "material.specular", "material.shininess",
    "lights.0.attenuation", "lights.0.spot_exponent",
)  # fmt: skip
FREE_LADDER = tuple(GROUPS[:k] for k in range(1, len(GROUPS) + 1))
SMALL = (4, 128)
BIG = (64, 512)  # the 24 GiB question
MEMORY_LIMIT_GB = 24.0
HERE = Path(__file__).resolve().parents[1]  # benchmarks/, which holds this package


def point(spec: dict) -> dict:
    """One scaling measurement, in this process (run by `python -m bench --point`)."""
    cases = Cases(spec.get("seed", 0))
    case = cases.get(
        spec["views"], spec["size"], free=spec.get("free", "no-cutoff"),
        lights=spec.get("lights", 1), groups=spec.get("groups"),
    )  # fmt: skip
    with runs.blas_threads(1):
        r = runs.run_invlight(
            case, repeats=spec.get("repeats", 1), budget_s=0.0, max_steps=spec.get("max_steps"),
            sweep=f"scaling-{spec['study']}", note=spec.get("note"),
        )  # fmt: skip
    r["study"] = spec["study"]
    return r


def run_point(spec: dict, timeout_s: float, memory_limit_mb: float) -> dict:
    """`point(spec)` in a child process, killed (and reported so) past `timeout_s` or once
    its resident memory passes `memory_limit_mb`."""
    path = os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, PYTHONPATH=path)
    proc = subprocess.Popen(
        [sys.executable, "-m", "bench", "--point", json.dumps(spec)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
    )  # fmt: skip
    t0, why = time.perf_counter(), None
    with runs.PeakMemory(proc.pid, interval=0.2) as mem:
        while proc.poll() is None and why is None:
            if mem.peak > memory_limit_mb:
                why = f"killed: resident memory passed {memory_limit_mb:.0f} MB"
            elif time.perf_counter() - t0 > timeout_s:
                why = f"killed: ran past {timeout_s:.0f} s"
            time.sleep(0.2)
        if why:
            proc.kill()
        out, _ = proc.communicate()
    lines = [ln for ln in (out or "").splitlines() if ln.startswith("@@")]
    if lines and not why:
        return dict(json.loads(lines[-1][2:]), process_peak_rss_mb=round(mem.peak, 1))
    base = {k: spec.get(k) for k in ("study", "views", "lights")}
    return runs.row(
        **base, width=spec["size"], height=spec["size"], sweep=f"scaling-{spec['study']}",
        status="error", error=why or f"child exited {proc.returncode}",
        process_peak_rss_mb=round(mem.peak, 1),
    )  # fmt: skip


def scaling(
    out_dir, emit, *, ladder=PIXEL_LADDER, light_counts=LIGHT_COUNTS, free_ladder=FREE_LADDER,
    small=SMALL, big=BIG, timeout_s=1800.0,
) -> list[dict]:  # fmt: skip
    """Every point of the study, each emitted as a "scaling" row; returns them."""
    available = psutil.virtual_memory().available / 2**20
    rows: list[dict] = []

    def measure(**spec):
        rows.append(run_point(spec, timeout_s, 0.85 * available))
        emit(rows[-1], "scaling")
        return rows[-1]

    for views, size in ladder:
        repeats = 1 if views * size * size * 0.73 <= 1.5e6 else 0
        measure(study="pixels", views=views, size=size, repeats=repeats)
    for n in light_counts:
        measure(study="lights", views=small[0], size=small[1], lights=n, free=f"material x{n}")
    for groups in free_ladder:
        measure(study="free", views=small[0], size=small[1], groups=list(groups),
                free=f"{len(groups)} groups")  # fmt: skip
    big_row = _big(rows, big, available, measure)
    if big_row not in rows:  # an extrapolation (a run was emitted by `measure`)
        rows.append(big_row)
        emit(big_row, "scaling")
    return rows


def _linear_fit(rows, key):
    pts = [(r["pixels"], r[key]) for r in rows if r.get(key) and r.get("status") != "error"]
    if len(pts) < 2:
        return None
    x, y = np.array(pts, np.float64).T
    return tuple(float(c) for c in np.polyfit(x, y, 1))


def _big(rows, big, available_mb, measure) -> dict:
    """Predict `big`'s peak memory and time per step from the pixel ladder (linear in
    pixels), and run it for two steps when the prediction fits in 70% of what is free."""
    ladder = [r for r in rows if r.get("study") == "pixels" and r.get("status") != "error"]
    cover = [r["pixels"] / (r["views"] * r["width"] * r["height"]) for r in ladder]
    pixels = int(big[0] * big[1] ** 2 * (float(np.mean(cover)) if cover else 0.73))
    mem, step = _linear_fit(ladder, "peak_rss_mb"), _linear_fit(ladder, "step_seconds")
    predicted_mb = mem[0] * pixels + mem[1] if mem else None
    prediction = dict(
        predicted_pixels=pixels,
        predicted_peak_rss_mb=None if predicted_mb is None else round(predicted_mb, 1),
        predicted_step_seconds=None if step is None else step[0] * pixels + step[1],
        memory_per_million_pixels_mb=None if mem is None else mem[0] * 1e6,
        memory_limit_gb=MEMORY_LIMIT_GB,
    )
    if predicted_mb is not None and predicted_mb < 0.7 * available_mb:
        note = "measured: 2 steps (memory and time per step), not a converged fit"
        r = measure(study="big", views=big[0], size=big[1], repeats=0, max_steps=2, note=note)
        r.update(prediction)
        if r.get("status") != "error":
            r["fits_in_limit"] = bool(r["process_peak_rss_mb"] < 1024 * MEMORY_LIMIT_GB)
            return r
        prediction["run_error"] = r.get("error")
    return runs.row(
        study="big", sweep="scaling-big", method="invlight-lm", dtype="float64", views=big[0],
        width=big[1], height=big[1], pixels=pixels, lights=1, free="no-cutoff",
        status="extrapolated",
        fits_in_limit=predicted_mb is not None and predicted_mb < 1024 * MEMORY_LIMIT_GB,
        peak_rss_mb=prediction["predicted_peak_rss_mb"],
        step_seconds=prediction["predicted_step_seconds"],
        note=f"EXTRAPOLATED linearly in pixels from the pixel ladder, not run "
        f"({available_mb / 1024:.1f} GB available)",
        **prediction,
    )  # fmt: skip
