"""Whole-process rows: `invlight fit SET --out FIT.json` (no other flag: the default fit)
against `python benchmarks/scipy_fit.py SET` (scipy's trf with the JAX Jacobian), each a
fresh process timed from start to exit; first with an empty JAX compilation cache
(a new folder per method and run: `cache_env`), then again with the cache the first run
left.  Each is run RUNS_EACH times, the two methods interleaved (this machine's speed
drifts within minutes), and the row gives the median.  The set: spot_sphere in vertex
shading, its cutoff held at the truth."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import data_synth
import fitters
import invlight

from . import runs
from .cases import Case, held_at_truth, no_cutoff, param_error

SCRIPT = Path(__file__).resolve().parents[1] / "scipy_fit.py"
RUNS = ("first", "repeat")
RUNS_EACH = 3  # processes per method and run, interleaved; the rows give the median


def invlight_command() -> str:
    """The `invlight` console script of this interpreter (else the one on PATH)."""
    beside = Path(sys.executable).parent / "invlight"
    return str(beside) if beside.exists() else shutil.which("invlight") or "invlight"


def write_set(folder: Path, views: int, size: int, seed: int = 0) -> Case:
    """Write the set and return it as a case (the in-memory images are those written)."""
    s = data_synth.make("spot_sphere", views=views, size=(size, size), seed=seed, shading="vertex")
    scene = held_at_truth(s.scene, s.truth, no_cutoff(s.scene.free))
    s = dataclasses.replace(s, scene=scene)
    s.write(folder)
    params = fitters.free_parameters(scene)
    truth = np.array([p.get(s.truth) for p in params])
    gbufs = invlight.gbuffers(scene)
    return Case("process", s, scene, "no-cutoff", gbufs, params, truth, "none", "vertex", 1)


def cache_env(cache: Path) -> dict:
    """The environment with JAX's persistent compilation cache in `cache`, storing every
    compile, for both methods: `invlight fit` turns the cache on in $INVLIGHT_CACHE_DIR
    (that is, every compile stored); the script gets the same through JAX's own variables."""
    return dict(
        os.environ,
        INVLIGHT_CACHE_DIR=str(cache),
        JAX_COMPILATION_CACHE_DIR=str(cache),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
        JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0",
    )


def _timed_process(cmd: list[str], env: dict, timeout_s: float) -> dict:
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    with runs.PeakMemory(proc.pid, interval=0.05) as mem:
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, err = proc.communicate()
    return dict(
        seconds=time.perf_counter() - t0,
        returncode=proc.returncode,
        peak_rss_mb=round(mem.peak, 1),
        output=(out + err)[-400:],
    )


def process_rows(folder: Path, views: int, size: int, emit, *, seed=0, timeout_s=600.0):
    """Write the set into `folder`, then run each method there: first, then repeat."""
    folder = Path(folder)
    case = write_set(folder / "set", views, size, seed)
    names = [p.name for p in case.params]
    fwd = runs.forward_seconds(case)
    where = str(folder / "set")
    commands = {  # each: out -> the command line
        "invlight-fit": lambda out: [invlight_command(), "fit", where, "--out", str(out)],
        "scipy-script": lambda out: [sys.executable, str(SCRIPT), where, "--out", str(out)],
    }
    shown = {  # the commands as the table shows them
        "invlight-fit": "invlight fit SET --out ",
        "scipy-script": "python benchmarks/scipy_fit.py SET --out ",
    }
    found: dict = {}
    for run in RUNS:
        timed: dict = {method: [] for method in commands}
        for i in range(RUNS_EACH):
            for method, command in commands.items():
                # A first run gets an empty cache of its own; a repeat the first one's.
                cache = folder / f"cache-{method}-{i if run == 'first' else 0}"
                out = folder / f"{method}-{run}.json"  # (each run's replaces the last's)
                out.unlink(missing_ok=True)
                p = _timed_process(command(out), cache_env(cache), timeout_s)
                timed[method].append(dict(p, wrote=out.exists()))
        for method, processes in timed.items():
            out = folder / f"{method}-{run}.json"
            base = dict(
                sweep="process", method=method, peer=method != "invlight-fit",
                library="scipy" if method != "invlight-fit" else "invlight",
                default=method == "invlight-fit", solver="lm" if method == "invlight-fit" else
                "trf", dtype="float64", subsample=1.0, run=run,
                command=shown[method] + f"{method}-{run}.json", **case.describe,
            )  # fmt: skip
            failed = [p for p in processes if p["returncode"] != 0 or not p["wrote"]]
            if failed:
                p = failed[0]
                emit(runs.row(**base, status="error", seconds=p["seconds"],
                              error=f"exit {p['returncode']}: {p['output']}"))  # fmt: skip
                continue
            p = processes[-1]
            result = json.loads(out.read_text())
            values = {q["name"]: q["value"] for q in result["parameters"]}
            if method == "invlight-fit":  # the step: the fit's median (compiled) step
                st = result["stats"]
                steps, solve, status = st["steps"], st["solve_seconds"], st["status"]
                rmse, jacobians, per_step = st["rmse"], None, st["step_seconds"]
                cost = per_step / fwd
            else:  # the step: solve seconds / nfev, its compiles included (no step cost)
                steps, solve, rmse = result["nfev"], result["solve_seconds"], result["rmse"]
                status = "converged" if result["status"] > 0 else f"status {result['status']}"
                jacobians, per_step, cost = result["njev"], solve / max(steps, 1), None
            found[(method, run)] = values
            error, worst = param_error(case.truth, names, [values[n] for n in names])
            seconds = [q["seconds"] for q in processes]
            emit(runs.row(
                **base, seconds=float(np.median(seconds)), repeats=len(seconds),
                seconds_all=[round(x, 3) for x in seconds], steps=steps, jacobians=jacobians,
                solve_seconds=solve, seconds_per_step=per_step, forward_seconds=fwd,
                step_cost_in_forward_evals=cost, param_error=error,
                worst_parameter=worst, rmse=rmse, status=status,
                peak_rss_mb=max(q["peak_rss_mb"] for q in processes),
                returncode=p["returncode"], agreement=_agreement(found, run, names),
                note=f"whole process, wall seconds from start to exit: median of {len(seconds)}",
            ))  # fmt: skip


def _agreement(found: dict, run: str, names) -> float | None:
    """The largest relative difference between invlight's and scipy's fitted values."""
    a, b = found.get(("invlight-fit", run)), found.get(("scipy-script", run))
    if a is None or b is None:
        return None
    return param_error([a[n] for n in names], names, [b[n] for n in names])[0]
