"""What a run does: its jobs, the most important first, for "tiny", "quick" or "full"."""

from __future__ import annotations

import dataclasses
import functools

import fitters

from . import process, runs, scaling
from .cases import NOISE, QUICK, REFERENCE, TINY, Cases

INVLIGHT_SOLVERS = ("lm", "dogleg", "gn", "bfgs", "adam")
TOLERANCES = (1e-4, 1e-6, 1e-8, 1e-10)
SUBSAMPLES = (1.0, 0.25, 0.05)
SCHEDULES = ((1 / 16, 1.0), (1 / 64, 1 / 8, 1.0))  # coarse to fine: fitters.fit(subsample=...)
ADAM_RATES = (1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
# The whole-process rows' set (views, size): spot_sphere, vertex shading, cutoff held.
PROCESS = dict(full=(6, 192), quick=(4, 96))

# Rounds of `runs.interleaved` (scipy 2-point, the default fit, the fastest preset).
INTERLEAVED_ROUNDS = dict(quick=5, full=9)
# Quick mode: optional jobs start only before this much wall time (one that compiles can
# take 30 s on a loaded 2-core machine; the whole run is meant to take ~3 minutes).
QUICK_DEADLINE_S = 120.0
QUICK_MAX_STEPS = 150  # quick mode: solver steps at most for the non-default rows
QUICK_ADAM_STEPS = 60  # quick mode, invlight's Adam (far from converged either way)


@dataclasses.dataclass
class Job:
    """`fn(emit=...)` emits rows itself (`emits`), else `fn()` returns one.  `optional`
    jobs are skipped once a quick run has used QUICK_DEADLINE_S."""

    fn: functools.partial
    optional: bool = False
    emits: bool = False

    def describe(self) -> str:
        kwargs = ", ".join(
            f"{k}={v}" for k, v in self.fn.keywords.items() if k not in ("repeats", "budget_s")
        )
        return f"{self.fn.func.__name__}({kwargs})"


def plan(kind: str, cases: Cases, out=None) -> tuple[list[Job], dict]:
    """The jobs of a run and the reference size.  `out`: the output folder (the
    whole-process rows write their set and fits below it)."""
    quick = kind != "full"
    ref = TINY if kind == "tiny" else QUICK if quick else REFERENCE
    v, s = ref["views"], ref["size"]
    fixed = cases.get(v, s, free="no-cutoff")
    reps, budget = (3, 1.5) if quick else (3, 20.0)
    steps = QUICK_MAX_STEPS if quick else None
    jobs: list[Job] = []

    def add(fn, *args, optional=False, emits=False, **kwargs):
        jobs.append(Job(functools.partial(fn, *args, **kwargs), optional, emits))

    inv = functools.partial(runs.run_invlight, repeats=reps, budget_s=budget)
    sci = functools.partial(runs.run_scipy, repeats=reps, budget_s=budget)

    def limit(solver):  # full mode: Adam's 400 default steps cost ~4 min a run
        if solver == "adam":
            return dict(max_steps=QUICK_ADAM_STEPS if quick else 200)
        return dict(max_steps=steps)

    if kind == "tiny":  # the machinery, on every kind of row, in seconds per row
        tiny = functools.partial(inv, repeats=1, budget_s=0.0)
        add(tiny, fixed)  # the default fit
        for solver in INVLIGHT_SOLVERS[1:]:
            add(tiny, fixed, solver=solver, max_steps=20 if solver == "adam" else QUICK_MAX_STEPS)
        add(tiny, fixed, dtype="float32", subsample=SCHEDULES[0], sweep="subsample")
        add(tiny, cases.get(v, s, free="no-cutoff", mode="vertex"), sweep="mode")
        add(sci, fixed, jac="2-point", repeats=1, budget_s=0.0)
        add(sci, fixed, jac="jax", repeats=1, budget_s=0.0)
        add(runs.run_adam, fixed, rate=0.03, steps=20, repeats=1, budget_s=0.0)
        return jobs, ref

    # The comparison, one free set: the default fit (lm, float64, no other option) and
    # float32, both scipy peers, the whole-process rows (vertex shading), the default fit
    # in vertex shading, every other solver, Adam, coarse to fine.
    # The headline's rows (the default fit, the fastest preset, both scipy peers) are
    # medians of more runs: in quick mode the run budget left the default fit two, and
    # one slow run moved its ratio by a quarter.
    head = dict(repeats=5, budget_s=6.0) if quick else {}
    add(inv, fixed, **head)
    add(inv, fixed, dtype="float32")
    add(sci, fixed, jac="2-point", **head)
    add(sci, fixed, jac="jax", **head)
    if out is not None:
        views, size = PROCESS["quick" if quick else "full"]
        add(process.process_rows, out / "process", views, size, emits=True)
    # The default fit in vertex shading, in process: the headline's step cost in that mode
    # is its step over a forward evaluation timed in the same process (the whole-process
    # rows' steps run in processes of their own).
    vertex = cases.get(v, s, free="no-cutoff", mode="vertex")
    add(inv, vertex, sweep="mode")
    for solver in ("bfgs", "dogleg", "gn", "adam"):
        add(inv, fixed, solver=solver, **limit(solver))
    rates = ADAM_RATES[2:]
    add(runs.adam_sweep, fixed, rates, 300, reps, budget, rerun=not quick, emits=True)
    # Coarse to fine: the first in float32 is likely the fastest to the target.
    add(inv, fixed, dtype="float32", subsample=SCHEDULES[0], sweep="subsample")
    # The presets of `invlight fit --quality`, "fast" (likely the fastest to the target)
    # first; those at full resolution reuse compiled steps of the rows above.
    for name, q in fitters.QUALITIES.items():
        add(inv, fixed, quality=name, sweep="quality", **(head if name == "fast" else {}), **q)
    # The headline's ratios again, its contenders timed in alternation (each warm now).
    add(runs.interleaved, fixed, INTERLEAVED_ROUNDS["quick" if quick else "full"], emits=True)
    for tol in (1e-4, 1e-6) if quick else TOLERANCES:
        add(sci, fixed, jac="2-point", tol=tol, sweep="tolerance", optional=quick)
        add(sci, fixed, jac="jax", tol=tol, sweep="tolerance", optional=quick)
    for schedule in SCHEDULES:
        for dtype in ("float32", "float64"):
            if (schedule, dtype) != (SCHEDULES[0], "float32"):
                sub = dict(subsample=schedule, sweep="subsample", optional=quick)
                add(inv, fixed, dtype=dtype, **sub)
    add(inv, fixed, solver="bfgs", dtype="float32", optional=quick, **limit("bfgs"))
    for solver in ("dogleg", "gn", "adam"):
        add(inv, fixed, solver=solver, dtype="float32", optional=True, **limit(solver))
    if quick:
        return jobs, ref
    if out is not None:
        add(scaling.scaling, out, emits=True)
    # Full mode, after the scaling study: the knob sweeps, with LM (the default).
    for frac in SUBSAMPLES[1:]:
        for dtype in ("float64", "float32"):
            add(inv, fixed, dtype=dtype, subsample=frac, sweep="subsample")
    for tol in TOLERANCES:
        for dtype in ("float64", "float32"):
            add(inv, fixed, dtype=dtype, rtol=tol, atol=tol * 1e-4, sweep="tolerance")
    add(inv, vertex, dtype="float32", sweep="mode")
    add(sci, vertex, jac="2-point", sweep="mode")
    add(sci, vertex, jac="jax", sweep="mode")
    noisy = cases.get(v, s, free="no-cutoff", noise=NOISE)
    for dtype in ("float64", "float32"):
        add(inv, noisy, dtype=dtype, sweep="noise")
    add(sci, noisy, jac="2-point", sweep="noise")
    add(sci, noisy, jac="jax", sweep="noise")
    # The reference's own free list (cutoff annealed and searched): the presets, and noise.
    full = cases.get(v, s, free="all")
    for name, q in fitters.QUALITIES.items():
        add(inv, full, quality=name, sweep="quality", **q)
    add(inv, cases.get(v, s, free="all", noise=NOISE), sweep="noise")
    return jobs, ref
