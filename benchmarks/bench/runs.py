"""Runs and timing: each runner times one method on one case and returns a row.

`seconds` is the median of timed repeats after one warm-up run, `compile_seconds` the
warm-up's excess over that median (`compile_event_seconds`: what JAX itself reports, via
`jax.monitoring`, as tracing, lowering and compiling during the warm-up).  Memory is the
process's resident set, sampled by psutil during each run (`PeakMemory`); BLAS threads are
limited with threadpoolctl.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import statistics
import sys
import threading
import time
import traceback

import cpuinfo
import jax
import jax.numpy as jnp
import numpy as np
import psutil
import threadpoolctl

import fitters

from . import peers
from .cases import TARGET, Case, problem

NO_COMPILE_S = 0.005  # a warm-up with less JAX compile time than this compiled nothing

KNOBS = (
    "solver", "dtype", "free", "noise", "mode", "subsample", "rtol", "atol", "tol", "quality",
    "learning_rate", "max_steps", "jac", "x_scale", "lights", "views", "width", "height",
)  # fmt: skip

KEYS = (  # a row's fields, in order: the method, its knobs, then what was measured
    "sweep", "method", "peer", "library", "default", *KNOBS, "n_free", "pixels", "n_residuals",
    "seconds", "compile_seconds", "compile_event_seconds", "repeats", "warm_up_timed", "times",
    "steps", "jacobians", "seconds_per_step", "solve_seconds", "step_seconds", "fit_seconds",
    "forward_seconds", "step_cost_in_forward_evals", "param_error", "worst_parameter", "rmse",
    "status", "peak_rss_mb", "rss_before_mb", "peak_rss_first_mb", "note", "error",
)  # fmt: skip


# --- measuring ------------------------------------------------------------------------------


class PeakMemory:
    """The peak resident memory (MB) of a process (default: this one) over a block,
    sampled by psutil every `interval` seconds in a thread."""

    def __init__(self, pid: int | None = None, interval: float = 0.01):
        self.process = psutil.Process(pid)
        self.interval = interval
        self.before = self.peak = 0.0
        self._stop = threading.Event()

    def rss_mb(self) -> float:
        try:
            return self.process.memory_info().rss / 2**20
        except psutil.Error:  # the process has ended
            return 0.0

    def _sample(self):
        while not self._stop.wait(self.interval):
            self.peak = max(self.peak, self.rss_mb())

    def __enter__(self):
        self.before = self.peak = self.rss_mb()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self.rss_mb())
        return False


class CompileTime:
    """Seconds JAX reports tracing, lowering and compiling while active."""

    NAMES = ("jaxpr_trace_duration", "jaxpr_to_mlir_module_duration", "backend_compile")
    _active: list = []
    _installed = False

    def __init__(self):
        self.seconds = 0.0
        if not CompileTime._installed:
            jax.monitoring.register_event_duration_secs_listener(CompileTime._listen)
            CompileTime._installed = True

    @staticmethod
    def _listen(name, seconds, **kwargs):
        if any(n in name for n in CompileTime.NAMES):
            for c in CompileTime._active:
                c.seconds += seconds

    def __enter__(self):
        CompileTime._active.append(self)
        return self

    def __exit__(self, *exc):
        CompileTime._active.remove(self)
        return False


def measure(fn, repeats: int, budget_s: float, warm: bool = True):
    """Warm up `fn` once, then time it `repeats` times (fewer, but at least once, once the
    timed runs have used `budget_s`).  A warm-up in which JAX compiled nothing is itself
    the first timed run; with repeats=0 the warm-up, less JAX's compile time, is the
    measure.  `warm=False`: `fn` is compiled already; no warm-up.  Returns (the result of
    the median-timed run, timing dict)."""
    times, outs, peaks, befores = [], [], [], []
    compiled, first, first_peak = 0.0, None, None

    def timed():
        with PeakMemory() as mem:
            t0 = time.perf_counter()
            out = fn()
            seconds = time.perf_counter() - t0
        peaks.append(mem.peak)
        befores.append(mem.before)
        return out, seconds

    if warm:
        with CompileTime() as events:
            out, first = timed()
        compiled, first_peak = events.seconds, round(peaks[-1], 1)
        warm_up_timed = compiled <= NO_COMPILE_S or not repeats
        if warm_up_timed:
            times.append(first if compiled <= NO_COMPILE_S else max(first - compiled, 0.0))
            outs.append(out)
        else:
            peaks.clear()
            befores.clear()
    else:
        warm_up_timed = False
    while len(times) < max(repeats, 1) and not (times and sum(times) >= budget_s):
        out, seconds = timed()
        outs.append(out)
        times.append(seconds)
    median = statistics.median(times)
    middle = sorted(range(len(times)), key=times.__getitem__)[(len(times) - 1) // 2]
    if not warm:
        compile_s = 0.0
    elif warm_up_timed:
        compile_s = compiled
    else:
        compile_s = max(first - median, 0.0)
    return outs[middle], dict(
        seconds=median,
        compile_seconds=compile_s,
        compile_event_seconds=compiled,
        repeats=len(times),
        warm_up_timed=warm_up_timed,
        times=[round(t, 4) for t in times],
        peak_rss_mb=round(max(peaks), 1),
        rss_before_mb=round(min(befores), 1),
        peak_rss_first_mb=first_peak,
    )


def median_time(fn, budget_s: float = 0.5, at_least: int = 5) -> float:
    jax.block_until_ready(fn())
    times: list[float] = []
    while len(times) < at_least or (sum(times) < budget_s and len(times) < 200):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


_forward: dict = {}


def forward_seconds(case: Case, dtype: str = "float64", subsample: float = 1.0) -> float:
    """One jitted evaluation of the case's residual (median), at the start point."""
    key = (id(case), dtype, float(subsample))
    if key not in _forward:
        model, prob = problem(case, dtype, float(subsample))
        u = jnp.asarray(peers.start_u(case), dtype)
        _forward[key] = median_time(lambda: peers.residual_u(model, u, prob))
    return _forward[key]


def blas_threads(n: int):
    """Limit the BLAS libraries (numpy's and scipy's OpenBLAS; XLA uses neither) to `n`
    threads.  On a shared 2-core machine their threads fight everything else: scipy's SVD
    of a 2241 x 14 Jacobian took 170 ms with the default threads and 1.7 ms with one."""
    return threadpoolctl.threadpool_limits(limits=n, user_api="blas")


def processor() -> str:
    """The processor's name and its widest vector instructions: XLA:CPU compiles for the
    host's, and the kernel's throughput differs by several times between machines."""
    info = cpuinfo.get_cpu_info()
    flags = set(info.get("flags", ()))
    vector = next((f for f in ("avx512f", "avx2", "avx", "asimd", "neon") if f in flags), "none")
    return f"{info.get('brand_raw') or info.get('arch', '?')} ({vector})"


def machine() -> dict:
    def version(name):
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None

    mem = psutil.virtual_memory()
    blas = [i for i in threadpoolctl.threadpool_info() if i.get("user_api") == "blas"]
    return dict(
        processor=processor(),
        cpu_count=os.cpu_count(),
        usable_cores=len(psutil.Process().cpu_affinity() or []) or os.cpu_count(),
        load_average=list(os.getloadavg()),
        memory_total_gb=round(mem.total / 2**30, 1),
        memory_available_gb=round(mem.available / 2**30, 1),
        platform=platform.platform(),
        python=platform.python_version(),
        devices=[str(d) for d in jax.devices()],
        blas=[f"{i.get('internal_api')} {i.get('version')} ({i.get('prefix')})" for i in blas],
        **{p: version(p) for p in ("jax", "jaxlib", "optimistix", "lineax", "optax", "scipy")},
    )


# --- rows ---------------------------------------------------------------------------------------


def row(**values) -> dict:
    r = {k: values.pop(k, None) for k in KEYS}
    r.update(values)
    r["knobs"] = {k: r[k] for k in KNOBS if r[k] is not None}
    return r


def _failed(base: dict, e: BaseException) -> dict:
    traceback.print_exc(file=sys.stderr)
    return row(**base, status="error", error=f"{type(e).__name__}: {e}"[:500])


def _cost(per_step: float | None, fwd: float) -> dict:
    return dict(
        seconds_per_step=per_step,
        forward_seconds=fwd,
        step_cost_in_forward_evals=None if per_step is None else per_step / fwd,
    )


def run_invlight(
    case: Case,
    *,
    solver="lm",
    dtype="float64",
    rtol=None,
    atol=None,
    subsample=1.0,
    quality=None,
    learning_rate=None,
    max_steps=None,
    repeats=3,
    budget_s=10.0,
    sweep="solver",
    note=None,
) -> dict:
    """fitters.fit on `case`.  `subsample`: a fraction of the covered pixels, or an
    ascending tuple of them (coarse to fine).  The row's solve_seconds, step_seconds and
    steps are the fit's own (`result.stats`), of the median-timed run.  `default`: the
    fit `invlight fit` runs with no flags."""
    subsample = tuple(subsample) if np.ndim(subsample) else float(subsample)
    given = dict(rtol=rtol, atol=atol, learning_rate=learning_rate, max_steps=max_steps)
    given = {k: v for k, v in given.items() if v is not None}
    default = solver == "lm" and dtype == "float64" and subsample == 1.0
    base = dict(
        sweep=sweep, method=f"invlight-{solver}", peer=False, library="invlight",
        default=default and not given and quality is None, solver=solver, dtype=dtype,
        subsample=subsample, quality=quality, note=note, **given, **case.describe,
    )  # fmt: skip
    finest = subsample[-1] if isinstance(subsample, tuple) else subsample

    def once():
        return fitters.fit(
            case.scene, case.images, solver=solver, dtype=dtype, free=case.free,
            gbufs=case.gbufs, subsample=subsample, **given,
        )  # fmt: skip

    try:
        result, timing = measure(once, repeats, budget_s)
        stats = result.stats
        per_step = stats.solve_seconds / max(stats.steps, 1)
        if timing["repeats"] == 1 and not repeats:  # one run, which compiled: the median step
            per_step = stats.step_seconds
        error, worst = case.param_error([p["value"] for p in result.parameters])
        return row(
            **base, **timing, steps=stats.steps, status=stats.status.name, param_error=error,
            worst_parameter=worst, rmse=stats.rmse, n_residuals=stats.n_residuals,
            solve_seconds=stats.solve_seconds, step_seconds=stats.step_seconds,
            fit_seconds=stats.seconds, **_cost(per_step, forward_seconds(case, dtype, finest)),
        )  # fmt: skip
    except Exception as e:  # a row that fails is reported, and the benchmark goes on
        return _failed(base, e)


def interleaved(case: Case, rounds: int, emit) -> None:
    """The headline's three contenders timed in alternation, `rounds` times (each already
    warm from its own row): scipy trf 2-point, the default fit and the fastest preset,
    their order rotated from round to round.  A shared machine drifts by tens of percent
    over the minutes between rows; within a round, each invlight fit is timed beside the
    peer, so the per-round ratios (scipy / invlight) measure the engine, not the drift.
    Emits one row per contender (sweep "interleaved"): seconds, the median over the
    rounds; `ratios` (the invlight rows), scipy's time over its own in each round."""
    fast = fitters.QUALITIES["fast"]

    def fit(**options):
        return fitters.fit(case.scene, case.images, free=case.free, gbufs=case.gbufs, **options)

    def fitted(result):  # (values, status) of a fit
        return [p["value"] for p in result.parameters], result.stats.status.name

    def solved(outcome):  # (values, status) of scipy's solve
        return peers.values_of(case, outcome.u), outcome.status

    invlight = dict(peer=False, library="invlight", quality=None)
    contenders = [  # (the row's fields, the run, what it found)
        (dict(method="scipy-trf-2point", peer=True, library="scipy", quality=None,
              dtype="float64", default=False), peers.trf_solver(case, jac="2-point"), solved),
        (dict(invlight, method="invlight-lm", dtype="float64", default=True), fit, fitted),
        (dict(invlight, method="invlight-lm", dtype=fast["dtype"], default=False,
              quality="fast"), lambda: fit(**fast), fitted),
    ]  # fmt: skip
    times, last = [[] for _ in contenders], [None] * len(contenders)
    for i in range(rounds):
        for k in np.roll(np.arange(len(contenders)), -i):
            t0 = time.perf_counter()
            last[k] = contenders[k][1]()
            times[k].append(time.perf_counter() - t0)
    for (fields, _, read), seconds, out in zip(contenders, times, last):
        values, status = read(out)
        error, worst = case.param_error(values)
        ratios = None if fields["peer"] else [p / t for p, t in zip(times[0], seconds)]
        emit(row(
            sweep="interleaved", **fields, seconds=statistics.median(seconds), repeats=rounds,
            times=seconds, param_error=error, worst_parameter=worst, ratios=ratios,
            status=status, **case.describe,
        ))  # fmt: skip


def run_scipy(
    case: Case, *, jac="2-point", tol=None, repeats=3, budget_s=10.0, sweep="peer", x_scale="jac"
) -> dict:
    """scipy's least_squares(method="trf"); `jac` "2-point" or "jax" (peers.trf_solver)."""
    base = dict(
        sweep=sweep, method="scipy-trf-2point" if jac == "2-point" else "scipy-trf-jaxjac",
        peer=True, library="scipy", solver="trf", dtype="float64", jac=jac, tol=tol,
        x_scale=x_scale, subsample=1.0, **case.describe,
    )  # fmt: skip
    try:
        out, timing = measure(peers.trf_solver(case, jac=jac, tol=tol, x_scale=x_scale), repeats,
                              budget_s)  # fmt: skip
        error, worst = case.param_error(peers.values_of(case, out.u))
        return row(
            **base, **timing, steps=out.steps, jacobians=out.jacobians, status=out.status,
            param_error=error, worst_parameter=worst, rmse=out.rmse, n_residuals=out.n_residuals,
            **_cost(timing["seconds"] / max(out.steps, 1), forward_seconds(case)),
            note="steps = trf iterations (nfev); jacobians = njev",
        )  # fmt: skip
    except Exception as e:
        return _failed(base, e)


def run_adam(
    case: Case, *, rate, steps, dtype="float64", repeats=3, budget_s=10.0, sweep="peer",
    tuned=False, warm=True,
) -> dict:  # fmt: skip
    base = dict(
        sweep=sweep, method="optax-adam", peer=True, library="optax", solver="adam",
        dtype=dtype, learning_rate=rate, max_steps=steps, subsample=1.0,
        note="tuned learning rate" if tuned else None, **case.describe,
    )  # fmt: skip
    try:
        once = peers.adam_solver(case, rate=rate, steps=steps, dtype=dtype)
        out, timing = measure(once, repeats, budget_s, warm)
        error, worst = case.param_error(peers.values_of(case, out.u))
        # When along the path the target was first reached (the trajectory is exact).
        every = max(steps // 200, 1)
        along = peers.values_of(case, out.path[::every])
        scale = np.where(case.truth != 0, np.abs(case.truth), 1.0)
        reached = np.flatnonzero(np.max(np.abs(along - case.truth) / scale, axis=1) <= TARGET)
        return row(
            **base, **timing, steps=steps, status=out.status, param_error=error,
            worst_parameter=worst, rmse=peers.rmse(case, out.u),
            **_cost(timing["seconds"] / steps, forward_seconds(case, dtype)),
            steps_to_target=int(reached[0] * every + 1) if reached.size else None,
        )  # fmt: skip
    except Exception as e:
        return _failed(base, e)


def adam_sweep(case, rates, steps, repeats, budget_s, emit, rerun=True) -> None:
    """The learning-rate sweep: one timed run per rate (one compile serves them all), then
    the rate of lowest final cost timed `repeats` times (rerun=False: its sweep row again,
    as the tuned peer)."""
    rows = []
    for k, r in enumerate(rates):
        rows.append(
            run_adam(
                case, rate=r, steps=steps, repeats=1, budget_s=0.0, sweep="adam-lr", warm=k == 0
            )  # fmt: skip
        )
        emit(rows[-1])
    ok = [r for r in rows if r["rmse"] is not None and np.isfinite(r["rmse"])]
    if not ok:
        return
    best = min(ok, key=lambda r: r["rmse"])
    if not rerun:
        emit(dict(best, sweep="peer", note="tuned learning rate (the sweep's run)"))
        return
    tuned = run_adam(
        case, rate=best["learning_rate"], steps=steps, repeats=repeats, budget_s=budget_s,
        tuned=True, warm=False,
    )  # fmt: skip
    tuned["compile_seconds"] = rows[0]["compile_seconds"]
    tuned["compile_event_seconds"] = rows[0]["compile_event_seconds"]
    emit(tuned)
