"""`invlight bench`: time against accuracy for every knob of a fit, against peers.

    invlight bench [--quick] --out DIR        (or: python benchmarks/fit_bench.py ...)

writes DIR/results.json ({"machine", "reference", "headline", "rows"}),
DIR/results.md (tables and the headline ratio) and DIR/tradeoff.png (seconds against
parameter error, log-log, one series per method, the Pareto front marked).  The files
are rewritten (atomically) after every row, so an interrupted run leaves valid output.

The reference scene is data_synth's "spot_sphere" (a spotlight over a sphere on a ground
plane; free: material ambient, diffuse, specular and shininess, the attenuation, cutoff
and exponent: 15 scalars), 8 views at 256x256 (--quick: 8 views at 128x128).  Two free sets:

- "all": the reference's own free list.  Only invlight fits it: the cutoff is a step
  (its derivative is zero almost everywhere), which invlight anneals and then searches.
- "no-cutoff": the same scene with the cutoff held at its true value (14 scalars).  The
  comparison with the peers, and the headline ratio, use this set for every method.

Peers run on one residual, built once as a jitted JAX function of the unconstrained
parameter vector u (fitters' own transforms), from invlight's start point:
scipy.optimize.least_squares(method="trf", x_scale="jac") with its default 2-point
finite-difference Jacobian and again with jac = a jitted jax.jacfwd; and gradient descent
with optax Adam on 0.5 mean(r^2), one jitted lax.scan, its learning rate chosen by a
sweep (the lowest final cost; every sweep row is reported).

Each row: `seconds` is the median of timed repeats after one warm-up run, and
`compile_seconds` the warm-up's excess over that median (`compile_event_seconds`: what
JAX itself reports as tracing, lowering and compiling during the warm-up).  `param_error`
is the largest relative error over the free parameters against the truth, `rmse` that of
the float64 residual over all covered pixels.  `peak_rss_mb` is the process's peak
resident memory during a timed run (VmHWM after resetting it through
/proc/self/clear_refs: the whole process, not the fit's increment; `rss_before_mb` is the
level before the run).  `forward_seconds` is one jitted evaluation of the same residual
(median), and `step_cost_in_forward_evals` the time per step in units of it.  invlight
rows take `solve_seconds` (time inside the solver loops), `step_seconds` (median jitted
step) and `steps` from the fit's own `result.stats`, of the median-timed run; the
benchmark only calls `fitters.fit`, and patches nothing.  `subsample` is a fraction of
the covered pixels or, for a coarse-to-fine row, fitters' ascending schedule of them
(shown as e.g. "0.0625,1").
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import importlib.metadata
import math
import os
import platform
import statistics
import sys
import time
import traceback
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["main", "run", "scaling"]

TARGET = 1e-4  # the parameter error the headline compares at
REFERENCE = dict(views=8, size=256)
QUICK = dict(views=8, size=128)
TINY = dict(views=1, size=32)
INVLIGHT_SOLVERS = ("lm", "dogleg", "gn", "bfgs", "adam")
TOLERANCES = (1e-4, 1e-6, 1e-8, 1e-10)
SUBSAMPLES = (1.0, 0.25, 0.05)
SCHEDULES = ((1 / 16, 1.0), (1 / 64, 1 / 8, 1.0))  # coarse to fine: fitters.fit(subsample=...)
NOISE = "gaussian:0.01"
ADAM_RATES = (1e-3, 3e-3, 1e-2, 3e-2, 1e-1)
NO_COMPILE_S = 0.005  # a warm-up with less JAX compile time than this compiled nothing

KNOBS = (
    "solver",
    "dtype",
    "free",
    "noise",
    "mode",
    "subsample",
    "rtol",
    "atol",
    "tol",
    "quality",
    "learning_rate",
    "max_steps",
    "jac",
    "x_scale",
    "lights",
    "views",
    "width",
    "height",
)

KEYS = (  # a row's fields, in order: the method, its knobs, then what was measured
    "sweep",
    "method",
    "peer",
    "library",
    *KNOBS,
    "n_free",
    "pixels",
    "n_residuals",
    "seconds",
    "compile_seconds",
    "compile_event_seconds",
    "repeats",
    "warm_up_timed",
    "times",
    "steps",
    "jacobians",
    "seconds_per_step",
    "solve_seconds",
    "step_seconds",
    "fit_seconds",
    "forward_seconds",
    "step_cost_in_forward_evals",
    "param_error",
    "worst_parameter",
    "rmse",
    "status",
    "peak_rss_mb",
    "rss_before_mb",
    "peak_rss_first_mb",
    "note",
    "error",
)


# --- measuring ------------------------------------------------------------------------------


def _status_kb(field: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1])
    except OSError:
        pass
    return None


class _Memory:
    """Peak resident memory of the process over a block, in MB."""

    def __init__(self):
        self.resettable = True
        self.before = self.peak = None

    def __enter__(self):
        try:
            Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
        except OSError:
            self.resettable = False
        self.before = (_status_kb("VmRSS") or 0.0) / 1024
        return self

    def __exit__(self, *exc):
        hwm = _status_kb("VmHWM")
        if hwm is None or not self.resettable:
            import resource

            hwm = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # the process's peak
        self.peak = hwm / 1024
        return False


class _CompileEvents:
    """Seconds JAX spends tracing, lowering and compiling while active."""

    NAMES = ("jaxpr_trace_duration", "jaxpr_to_mlir_module_duration", "backend_compile")
    _active: list = []
    _installed = False

    def __init__(self):
        self.seconds = 0.0
        if not _CompileEvents._installed:
            jax.monitoring.register_event_duration_secs_listener(_CompileEvents._listen)
            _CompileEvents._installed = True

    @staticmethod
    def _listen(name, seconds, **kwargs):
        if any(n in name for n in _CompileEvents.NAMES):
            for c in _CompileEvents._active:
                c.seconds += seconds

    def __enter__(self):
        _CompileEvents._active.append(self)
        return self

    def __exit__(self, *exc):
        _CompileEvents._active.remove(self)
        return False


def _measure(fn, repeats: int, budget_s: float, warm: bool = True):
    """Warm up `fn` once, then time it `repeats` times (fewer, but at least once, once the
    timed runs have used `budget_s`).  A warm-up in which JAX compiled nothing (an earlier
    row compiled it all) is itself the first timed run.  `warm=False`: `fn` is compiled
    already (by an earlier call of the same shapes); no warm-up.  Returns (the result of
    the median-timed run, timing dict); with no timed run (repeats=0), the warm-up's."""
    times, outs, peak, before = [], [], 0.0, math.inf
    first = compiled = peak0 = None
    if warm:
        with _Memory() as mem, _CompileEvents() as events:
            t0 = time.perf_counter()
            out = fn()
            first = time.perf_counter() - t0
        compiled, peak0 = events.seconds, round(mem.peak, 1)
        if compiled <= NO_COMPILE_S or not repeats:  # less JAX's compile time, if any
            times, outs, peak, before = [max(first - compiled, 0.0)], [out], mem.peak, mem.before
            if compiled <= NO_COMPILE_S:
                times = [first]
    wanted = max(repeats, 1) if times or not warm else repeats
    while len(times) < wanted and not (times and sum(times) >= budget_s):
        with _Memory() as mem:
            t0 = time.perf_counter()
            outs.append(fn())
            times.append(time.perf_counter() - t0)
        peak, before = max(peak, mem.peak), min(before, mem.before)
    median = statistics.median(times)
    middle = sorted(range(len(times)), key=times.__getitem__)[(len(times) - 1) // 2]
    if not warm:
        compile_s = 0.0
    elif not repeats or compiled <= NO_COMPILE_S:  # the warm-up is the measure
        compile_s = compiled
    else:
        compile_s = max(first - median, 0.0)
    return outs[middle], dict(
        seconds=median,
        compile_seconds=compile_s,
        compile_event_seconds=compiled or 0.0,
        repeats=len(times),
        warm_up_timed=bool(warm and (not repeats or compiled <= NO_COMPILE_S)),
        times=[round(t, 4) for t in times],
        peak_rss_mb=round(peak, 1),
        rss_before_mb=round(before, 1),
        peak_rss_first_mb=peak0,
    )


def _median_time(fn, budget_s: float = 0.5, at_least: int = 5) -> float:
    jax.block_until_ready(fn())
    times: list[float] = []
    while len(times) < at_least or (sum(times) < budget_s and len(times) < 200):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


_BLAS_PREFIXES = ("", "scipy_", "openblas_")
_BLAS_SUFFIXES = ("", "64_", "_64")


def _blas_libraries() -> list:
    """(set, get) thread-count functions of every OpenBLAS loaded in the process (numpy's
    and scipy's wheels each bundle one, with prefixed symbols), found as threadpoolctl
    does."""
    import ctypes

    paths = set()
    try:
        for line in Path("/proc/self/maps").read_text().splitlines():
            path = line.split()[-1] if len(line.split()) >= 6 else ""
            if "openblas" in path.lower() and ".so" in path:
                paths.add(path)
    except OSError:
        return []
    found = []
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for pre in _BLAS_PREFIXES:
            for suf in _BLAS_SUFFIXES:
                name = f"{pre}openblas_set_num_threads{suf}".replace(
                    "openblas_openblas", "openblas"
                )
                get = name.replace("set_num", "get_num")
                if hasattr(lib, name) and hasattr(lib, get):
                    found.append((getattr(lib, name), getattr(lib, get)))
    return found


@contextlib.contextmanager
def _blas_threads(n: int):
    """Limit OpenBLAS to `n` threads.  On a shared 2-core machine its threads fight
    everything else: scipy's SVD of a 2241 x 14 Jacobian took 170 ms with the default
    threads and 1.7 ms with one.  XLA does not use OpenBLAS; scipy and numpy do."""
    libs = _blas_libraries()
    saved = [get() for _, get in libs]
    for set_, _ in libs:
        set_(n)
    try:
        yield len(libs)
    finally:
        for (set_, _), k in zip(libs, saved):
            set_(k)


# --- fitters' internals the peers share (read, never patched) ---------------------------


def _internals():
    from fitters import _fit, _params, _problem

    return _fit, _params, _problem


# --- cases ------------------------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class Case:
    """One fitting problem: images, a start scene (one object for every fit of the case:
    fitters compile per scene object) and the truth of its free parameters."""

    label: str
    synth: object  # data_synth.SyntheticSet
    scene: object  # the start, with every group that is not free at its true value
    free: list[str]
    free_label: str
    gbufs: list
    params: list
    truth: np.ndarray
    noise: str
    mode: str
    lights: int

    @property
    def images(self):
        return self.synth.images

    @property
    def pixels(self) -> int:
        return int(sum(len(g.pixel) for g in self.gbufs))

    @property
    def describe(self) -> dict:
        v = self.scene.views[0]
        return dict(
            free=self.free_label,
            n_free=len(self.params),
            noise=self.noise,
            mode=self.mode,
            lights=self.lights,
            views=len(self.scene.views),
            width=v.width,
            height=v.height,
            pixels=self.pixels,
        )


def _set_group(scene, group: str, value):
    kind, *index, field = group.split(".")
    if kind == "lights":
        lights = list(scene.lights)
        i = int(index[0])
        lights[i] = eqx.tree_at(lambda r: getattr(r, field), lights[i], value)
        return scene.replace(lights=tuple(lights))
    record = getattr(scene, kind)
    return scene.replace(**{kind: eqx.tree_at(lambda r: getattr(r, field), record, value)})


def _lights_preset(n: int):
    """spot_sphere with `n` copies of its spotlight turned about the vertical axis (each
    1/n as bright); free: the material's ambient, diffuse, specular and shininess."""
    from data_synth import PRESETS, Preset

    base = PRESETS["spot_sphere"]

    def build(views, width, height):
        scene = base.build(views, width, height)
        light = scene.lights[0]
        lights = []
        for i in range(n):
            a = 2 * math.pi * i / n
            R = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
            p = np.asarray(light.position, np.float64)
            moved = eqx.tree_at(
                lambda r: (r.position, r.spot_direction, r.diffuse, r.specular, r.ambient),
                light,
                (
                    np.r_[R @ p[:3], p[3]],
                    R @ np.asarray(light.spot_direction, np.float64),
                    np.asarray(light.diffuse) / n,
                    np.asarray(light.specular) / n,
                    np.asarray(light.ambient) / n,
                ),
            )
            lights.append(moved)
        free = ("material.ambient", "material.diffuse", "material.specular", "material.shininess")
        return scene.replace(lights=tuple(lights), free=free)

    return Preset(f"spot_sphere_x{n}", base.purpose, base.gauge, build, base.views, base.size)


class Cases:
    """Builds and caches synthetic sets and the cases made of them."""

    def __init__(self, seed: int = 0):
        self.seed = seed
        self._sets: dict = {}
        self._cases: dict = {}

    def synth(self, views, size, noise="none", shading="fragment", lights=1):
        key = (views, size, noise, shading, lights)
        if key not in self._sets:
            import data_synth
            from invlight._render import gbuffers

            preset = "spot_sphere" if lights == 1 else _lights_preset(lights)
            s = data_synth.make(
                preset,
                views=views,
                size=(size, size),
                seed=self.seed,
                noise=noise,
                shading=shading,
            )
            self._sets[key] = (s, gbuffers(s.scene))
        return self._sets[key]

    def get(
        self, views, size, *, free="all", noise="none", mode="fragment", lights=1, groups=None
    ) -> Case:
        """`free`: "all" (the preset's own list), "no-cutoff", or a label for `groups`."""
        key = (views, size, free, noise, mode, lights, tuple(groups or ()))
        if key in self._cases:
            return self._cases[key]
        _, _params, _ = _internals()
        s, gbufs = self.synth(views, size, noise, mode, lights)
        if groups is None:
            groups = [g for g in s.scene.free if free != "no-cutoff" or "spot_cutoff" not in g]
        scene = s.scene
        for g in s.scene.free:
            if g not in groups:  # held at the truth
                scene = _set_group(scene, g, group_value_of(s.truth, g))
        scene = scene.replace(free=tuple(groups))
        params = _params.expand(scene, groups)
        truth = np.array([_scalar(s.truth, p) for p in params])
        case = Case(
            f"{views}x{size}",
            s,
            scene,
            list(groups),
            free,
            gbufs,
            params,
            truth,
            noise,
            mode,
            lights,
        )
        self._cases[key] = case
        return case


def group_value_of(scene, group):
    _, _params, _ = _internals()
    return _params.group_value(scene, group)


def _scalar(scene, p) -> float:
    v = group_value_of(scene, p.group)
    return float(v if p.index is None else v[p.index])


def _param_error(case: Case, values) -> tuple[float, str]:
    values = np.asarray(values, np.float64)
    scale = np.where(case.truth != 0, np.abs(case.truth), 1.0)
    err = np.abs(values - case.truth) / scale
    if not np.all(np.isfinite(err)):
        return math.inf, "non-finite"
    k = int(np.argmax(err))
    return float(err[k]), case.params[k].name


# --- the residual the peers share ----------------------------------------------------------------


@eqx.filter_jit
def _residuals(objective, u, args):
    return objective.residuals(u, args)


@eqx.filter_jit
def _jacobian(objective, u, args):
    return jax.jacfwd(objective.residuals)(u, args)


@functools.lru_cache(maxsize=64)
def _peer_problem(case: Case, dtype: str = "float64", mode=None, subsample: float = 1.0):
    """(objective, args, u_start): r(u) = objective.residuals(u, args), u in fitters'
    unconstrained coordinates (u0 = 0, unit scales), and invlight's start point."""
    _fit, _params, _problem = _internals()
    jd = jnp.dtype(dtype)
    problem = _problem.make_problem(
        case.scene, case.images, case.gbufs, mode=mode, dtype=jd, subsample=subsample
    )
    objective = _fit._Objective(case.scene, tuple(case.params), "linear", 0.05, False, False)
    n = len(case.params)
    args = (problem, jnp.zeros(n, jd), jnp.ones(n, jd), jnp.asarray(0.0, jd))
    start = np.array([_params.to_unconstrained(_fit._start(case.scene, p), p) for p in case.params])
    return objective, args, start


def _values(case: Case, u) -> np.ndarray:
    """Parameter values of u, (n,) or a batch (..., n)."""
    _, _params, _ = _internals()
    u = np.asarray(u, np.float64)
    cols = [
        np.asarray(_params.to_value(jnp.asarray(u[..., k]), p)) for k, p in enumerate(case.params)
    ]
    return np.stack(cols, axis=-1)


def forward_seconds(case: Case, dtype: str = "float64", mode=None, subsample: float = 1.0):
    """One jitted evaluation of the residual (median), at the start point."""
    mode = None if mode == case.scene.shading else mode  # (the same problem)
    return _forward_seconds(case, dtype, mode, float(subsample))


@functools.lru_cache(maxsize=64)
def _forward_seconds(case: Case, dtype: str, mode, subsample: float) -> float:
    objective, args, start = _peer_problem(case, dtype, mode, subsample)
    u = jnp.asarray(start, args[1].dtype)
    return _median_time(lambda: _residuals(objective, u, args))


def _rmse(case: Case, values) -> float:
    _, _params, _ = _internals()
    objective, args, _ = _peer_problem(case)
    u = [_u_of(v, p) for v, p in zip(values, case.params)]
    r = np.asarray(_residuals(objective, jnp.asarray(u, jnp.float64), args))
    return float(np.sqrt(np.mean(r * r)))


def _u_of(v, p) -> float:
    if p.lo == -math.inf:
        return float(v)
    if p.hi == math.inf:
        return math.sqrt((v - p.lo + 1) ** 2 - 1)
    return math.asin(min(max(2 * (v - p.lo) / (p.hi - p.lo) - 1, -1.0), 1.0))


# --- runners: each returns one row ------------------------------------------------------------


def _row(**values) -> dict:
    row = {k: values.pop(k, None) for k in KEYS}
    row.update(values)
    row["knobs"] = {k: row[k] for k in KNOBS if row[k] is not None}
    return row


def _failed(base: dict, e: BaseException) -> dict:
    return _row(**base, status="error", error=f"{type(e).__name__}: {e}"[:500])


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
    **fit_options,
) -> dict:
    """fitters.fit on `case`.  `subsample`: a fraction of the covered pixels, or an
    ascending tuple of them (fitters' coarse-to-fine schedule); `fit_options` go to
    fitters.fit.  The row's solve_seconds, step_seconds and steps are the fit's own
    (`result.stats`) from the median-timed run."""
    import fitters

    subsample = tuple(subsample) if np.ndim(subsample) else float(subsample)
    base = dict(
        sweep=sweep,
        method=f"invlight-{solver}",
        peer=False,
        library="invlight",
        solver=solver,
        dtype=dtype,
        subsample=subsample,
        rtol=rtol,
        atol=atol,
        quality=quality,
        learning_rate=learning_rate,
        max_steps=max_steps,
        note=note,
        **fit_options,
        **case.describe,
    )
    kwargs = dict(solver=solver, dtype=dtype, free=case.free, gbufs=case.gbufs, **fit_options)
    given = dict(rtol=rtol, atol=atol, learning_rate=learning_rate, max_steps=max_steps)
    kwargs.update({k: v for k, v in given.items() if v is not None})
    if case.mode != case.scene.shading:
        kwargs["mode"] = case.mode
    finest = subsample[-1] if isinstance(subsample, tuple) else subsample

    def once():
        return fitters.fit(case.scene, case.images, subsample=subsample, **kwargs)

    try:
        result, timing = _measure(once, repeats, budget_s)
        stats = result.stats
        values = [p["value"] for p in result.parameters]
        error, worst = _param_error(case, values)
        fwd = forward_seconds(case, dtype, case.mode, finest)
        steps, solve, step = stats["steps"], stats["solve_seconds"], stats["step_seconds"]
        per_step = solve / max(steps, 1)
        if timing["repeats"] == 1 and not repeats:  # one run, which compiled: the median step
            per_step = step
        return _row(
            **base,
            **timing,
            steps=steps,
            status=stats["status"],
            param_error=error,
            worst_parameter=worst,
            rmse=stats["rmse"],
            n_residuals=stats.get("n_residuals"),
            solve_seconds=solve,
            seconds_per_step=per_step,
            step_seconds=step,
            fit_seconds=stats.get("seconds"),
            forward_seconds=fwd,
            step_cost_in_forward_evals=None if per_step is None else per_step / fwd,
        )
    except Exception as e:  # a row that fails is reported, and the benchmark goes on
        traceback.print_exc(file=sys.stderr)
        return _failed(base, e)


def run_scipy(
    case: Case, *, jac="2-point", tol=None, repeats=3, budget_s=10.0, sweep="peer", x_scale="jac"
) -> dict:
    """scipy.optimize.least_squares(method="trf") on the shared jitted residual.
    `jac`: "2-point" (scipy's finite differences) or "jax" (jitted jax.jacfwd)."""
    from scipy.optimize import least_squares

    method = "scipy-trf-2point" if jac == "2-point" else "scipy-trf-jaxjac"
    base = dict(
        sweep=sweep,
        method=method,
        peer=True,
        library="scipy",
        solver="trf",
        dtype="float64",
        jac=jac,
        tol=tol,
        x_scale=x_scale,
        subsample=1.0,
        **case.describe,
    )
    try:
        objective, args, start = _peer_problem(case)

        def fun(u):
            return np.asarray(_residuals(objective, jnp.asarray(u), args))

        def jacobian(u):
            return np.asarray(_jacobian(objective, jnp.asarray(u), args))

        options = {} if tol is None else dict(ftol=tol, xtol=tol, gtol=tol)
        J = "2-point" if jac == "2-point" else jacobian

        def once():
            return least_squares(fun, start, jac=J, method="trf", x_scale=x_scale, **options)

        res, timing = _measure(once, repeats, budget_s)
        values = _values(case, res.x)
        error, worst = _param_error(case, values)
        fwd = forward_seconds(case)
        per_step = timing["seconds"] / max(res.nfev, 1)
        return _row(
            **base,
            **timing,
            steps=int(res.nfev),
            jacobians=int(res.njev),
            status="converged" if res.status > 0 else f"status {res.status}",
            param_error=error,
            worst_parameter=worst,
            rmse=float(np.sqrt(np.mean(res.fun**2))),
            n_residuals=int(res.fun.size),
            seconds_per_step=per_step,
            forward_seconds=fwd,
            step_cost_in_forward_evals=per_step / fwd,
            note="steps = trf iterations (nfev); jacobians = njev",
        )
    except Exception as e:
        traceback.print_exc(file=sys.stderr)
        return _failed(base, e)


@eqx.filter_jit
def _adam(objective, u0, args, rate, steps: int):
    """`steps` optax Adam steps on 0.5 mean(r^2) from u0; returns every iterate."""
    import optax

    opt = optax.adam(rate)
    loss = lambda u: 0.5 * jnp.mean(objective.residuals(u, args) ** 2)  # noqa: E731

    def body(carry, _):
        u, state = carry
        g = jax.grad(loss)(u)
        with jax.numpy_dtype_promotion("standard"):  # optax mixes its int32 count in
            update, state = opt.update(g, state, u)
            u = optax.apply_updates(u, update)
        return (u, state), u

    with jax.numpy_dtype_promotion("standard"):
        state = opt.init(u0)
    _, path = jax.lax.scan(body, (u0, state), None, length=steps)
    return path


def run_adam_peer(
    case: Case,
    *,
    rate,
    steps,
    dtype="float64",
    repeats=3,
    budget_s=10.0,
    sweep="peer",
    tuned=False,
    warm=True,
) -> dict:
    base = dict(
        sweep=sweep,
        method="optax-adam",
        peer=True,
        library="optax",
        solver="adam",
        dtype=dtype,
        learning_rate=rate,
        max_steps=steps,
        subsample=1.0,
        note=("tuned learning rate" if tuned else None),
        **case.describe,
    )
    try:
        objective, args, start = _peer_problem(case, dtype)
        u0 = jnp.asarray(start, args[1].dtype)
        r = jnp.asarray(rate, args[1].dtype)

        def once():
            return np.asarray(_adam(objective, u0, args, r, steps))

        path, timing = _measure(once, repeats, budget_s, warm)
        values = _values(case, path[-1])
        error, worst = _param_error(case, values)
        # When along the path the target was first reached (the trajectory is exact).
        every = max(steps // 200, 1)
        along = _values(case, path[::every])
        scale = np.where(case.truth != 0, np.abs(case.truth), 1.0)
        reached = np.flatnonzero(np.max(np.abs(along - case.truth) / scale, axis=1) <= TARGET)
        fwd = forward_seconds(case, dtype)
        per_step = timing["seconds"] / steps
        return _row(
            **base,
            **timing,
            steps=steps,
            status="max_steps",
            param_error=error,
            worst_parameter=worst,
            rmse=_rmse(case, values),
            seconds_per_step=per_step,
            forward_seconds=fwd,
            step_cost_in_forward_evals=per_step / fwd,
            steps_to_target=int(reached[0] * every + 1) if reached.size else None,
        )
    except Exception as e:
        traceback.print_exc(file=sys.stderr)
        return _failed(base, e)


def _adam_sweep(case, rates, steps, repeats, budget_s, emit, rerun=True) -> None:
    """The learning-rate sweep: one timed run per rate (one compile serves them all: the
    rate is an argument), then the rate of lowest final cost timed `repeats` times (with
    rerun=False, its sweep row again, as the tuned peer)."""
    rows = []
    for k, r in enumerate(rates):
        rows.append(
            run_adam_peer(
                case, rate=r, steps=steps, repeats=1, budget_s=0.0, sweep="adam-lr", warm=k == 0
            )
        )
        emit(rows[-1])
    ok = [r for r in rows if r["rmse"] is not None and math.isfinite(r["rmse"])]
    if ok:
        best = min(ok, key=lambda r: r["rmse"])
        if not rerun:
            row = dict(best, sweep="peer", note="tuned learning rate (the sweep's run)")
            row["knobs"] = dict(best["knobs"])
            emit(row)
            return
        row = run_adam_peer(
            case,
            rate=best["learning_rate"],
            steps=steps,
            repeats=repeats,
            budget_s=budget_s,
            tuned=True,
            warm=False,
        )
        row["compile_seconds"] = rows[0]["compile_seconds"]
        row["compile_event_seconds"] = rows[0]["compile_event_seconds"]
        emit(row)


# --- configurations -------------------------------------------------------------------------------


@dataclasses.dataclass
class Job:
    """One entry of a plan: `fn(**extra)` returns a row, or emits rows itself (`emits`).
    `optional` jobs are skipped once a quick run has used QUICK_DEADLINE_S."""

    fn: object
    where: str = "rows"
    optional: bool = False
    emits: bool = False


# Quick mode: optional rows start only before this much wall time (one that compiles can
# take 30 s on a loaded 2-core machine; the whole run is meant to take under ~150 s).
QUICK_DEADLINE_S = 110.0
QUICK_MAX_STEPS = 150  # quick mode: solver steps at most (recorded in each row)
QUICK_ADAM_STEPS = 60  # quick mode, invlight's Adam (far from converged either way)


def _plan(kind: str, cases: Cases) -> tuple[list[Job], dict]:
    """The jobs of a run, the most important first, and the reference size."""
    import fitters

    quick = kind != "full"
    ref = TINY if kind == "tiny" else QUICK if quick else REFERENCE
    v, s = ref["views"], ref["size"]
    fixed = cases.get(v, s, free="no-cutoff")
    full = cases.get(v, s, free="all")
    reps, budget = (3, 1.5) if quick else (3, 20.0)
    steps = QUICK_MAX_STEPS if quick else None
    plan: list[Job] = []

    def add(fn, *args, where="rows", optional=False, **kwargs):
        plan.append(Job(functools.partial(fn, *args, **kwargs), where, optional))

    inv = functools.partial(run_invlight, repeats=reps, budget_s=budget, max_steps=steps)

    def adam_steps(solver):  # full mode: Adam's 400 default steps cost ~4 min a run
        if solver != "adam":
            return {}
        return dict(max_steps=QUICK_ADAM_STEPS if quick else 200)

    sci = functools.partial(run_scipy, repeats=reps, budget_s=budget)
    if kind == "tiny":  # the machinery, on every kind of row, in seconds per row
        tiny = functools.partial(inv, fixed, repeats=1, budget_s=0.0)
        for solver in INVLIGHT_SOLVERS:
            limit = 20 if solver == "adam" else QUICK_MAX_STEPS
            add(tiny, solver=solver, dtype="float64", max_steps=limit)
        add(tiny, solver="lm", dtype="float32", subsample=SCHEDULES[0], sweep="subsample")
        add(sci, fixed, jac="2-point", repeats=1, budget_s=0.0)
        add(sci, fixed, jac="jax", repeats=1, budget_s=0.0)
        add(run_adam_peer, fixed, rate=0.03, steps=20, repeats=1, budget_s=0.0)
        return plan, ref

    # The comparison, one free set: the default (lm) in both dtypes, both scipy peers,
    # every other solver, Adam, coarse to fine.  Quick mode: the optional jobs after these
    # start only while the run is within QUICK_DEADLINE_S, the most telling first.
    for dtype in ("float64", "float32"):
        add(inv, fixed, solver="lm", dtype=dtype)
    add(sci, fixed, jac="2-point")
    add(sci, fixed, jac="jax")
    for solver in ("bfgs", "dogleg", "gn", "adam"):
        add(inv, fixed, solver=solver, dtype="float64", **adam_steps(solver))
    rates = ADAM_RATES[2:]
    sweep = functools.partial(_adam_sweep, fixed, rates, 300, reps, budget, rerun=not quick)
    plan.append(Job(sweep, emits=True))
    # Coarse to fine (fitters' subsample schedules): the first in float32 is likely the
    # fastest to the target.
    add(inv, fixed, solver="lm", dtype="float32", subsample=SCHEDULES[0], sweep="subsample")
    # The presets of `invlight fit --quality`.  Quick: on the no-cutoff set, where balanced
    # and accurate reuse the compiled lm steps above; full: on the reference's own list too.
    # (Quick mode: those that compile nothing new, full-resolution presets, always; the
    # rest are optional, the cheap first.)
    presets = {name: dict(q) for name, q in fitters.QUALITIES.items()}
    for name in [n for n in presets if presets[n].get("subsample", 1.0) == 1.0]:
        q = presets.pop(name)
        solver = q.pop("solver", "lm")
        add(inv, fixed, solver=solver, quality=name, sweep="quality", **q)
    for tol in (1e-4, 1e-6) if quick else TOLERANCES:
        add(sci, fixed, jac="2-point", tol=tol, sweep="tolerance", optional=quick)
        add(sci, fixed, jac="jax", tol=tol, sweep="tolerance", optional=quick)
    for name, q in presets.items():
        solver = q.pop("solver", "lm")
        add(inv, fixed, solver=solver, quality=name, sweep="quality", optional=quick, **q)
    for schedule in SCHEDULES:
        for dtype in ("float32", "float64"):
            if (schedule, dtype) != (SCHEDULES[0], "float32"):
                sub = dict(subsample=schedule, sweep="subsample", optional=quick)
                add(inv, fixed, solver="lm", dtype=dtype, **sub)
    add(inv, fixed, solver="bfgs", dtype="float32", optional=quick)
    for solver in ("dogleg", "gn", "adam"):
        add(inv, fixed, solver=solver, dtype="float32", optional=True, **adam_steps(solver))
    if quick:
        return plan, ref
    plan.append(Job(scaling, where="scaling"))
    # Full mode, after the scaling study: the knob sweeps, with LM (the default).
    for frac in SUBSAMPLES[1:]:
        for dtype in ("float64", "float32"):
            add(inv, fixed, solver="lm", dtype=dtype, subsample=frac, sweep="subsample")
    for tol in TOLERANCES:
        for dtype in ("float64", "float32"):
            add(inv, fixed, solver="lm", dtype=dtype, rtol=tol, atol=tol * 1e-4, sweep="tolerance")
    vertex = cases.get(v, s, free="no-cutoff", mode="vertex")
    for dtype in ("float64", "float32"):
        add(inv, vertex, solver="lm", dtype=dtype, sweep="mode")
    add(sci, vertex, jac="2-point", sweep="mode")
    noisy = cases.get(v, s, free="no-cutoff", noise=NOISE)
    for dtype in ("float64", "float32"):
        add(inv, noisy, solver="lm", dtype=dtype, sweep="noise")
    add(sci, noisy, jac="2-point", sweep="noise")
    add(sci, noisy, jac="jax", sweep="noise")
    # The reference's own free list (cutoff annealed and searched): the presets, and noise.
    for name, q in fitters.QUALITIES.items():
        q = dict(q)
        add(inv, full, solver=q.pop("solver", "lm"), quality=name, sweep="quality", **q)
    add(inv, cases.get(v, s, free="all", noise=NOISE), solver="lm", sweep="noise")
    return plan, ref


# --- output -----------------------------------------------------------------------------------


def machine() -> dict:
    def version(name):
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None

    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:
        cores = os.cpu_count()
    mem = _meminfo()
    return dict(
        cpu_count=os.cpu_count(),
        usable_cores=cores,
        load_average=list(os.getloadavg()),
        memory_total_gb=round(mem.get("MemTotal", 0) / 2**20, 1),
        memory_available_gb=round(mem.get("MemAvailable", 0) / 2**20, 1),
        platform=platform.platform(),
        python=platform.python_version(),
        devices=[str(d) for d in jax.devices()],
        **{p: version(p) for p in ("jax", "jaxlib", "optimistix", "lineax", "optax", "scipy")},
    )


def _meminfo() -> dict:
    out = {}
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            k, v = line.split(":", 1)
            out[k] = float(v.split()[0])  # kB
    except (OSError, ValueError):
        pass
    return out


def _reached(rows, target=TARGET):
    return [
        r
        for r in rows
        if r.get("param_error") is not None
        and r["param_error"] <= target
        and r.get("status") != "error"
        and r.get("noise") == "none"
        and r.get("free") == "no-cutoff"
        and r.get("mode") == "fragment"
    ]


def headline(rows) -> dict:
    """Fastest time to param_error <= TARGET, by method family, on the no-cutoff free set."""
    ok = _reached(rows)

    def fastest(pred):
        hits = [r for r in ok if pred(r)]
        return min(hits, key=lambda r: r["seconds"]) if hits else None

    inv = fastest(lambda r: not r["peer"])
    default = fastest(
        lambda r: (
            r["method"] == "invlight-lm"
            and r["dtype"] == "float64"
            and r["rtol"] is None
            and r["subsample"] == 1.0
            and r["sweep"] == "solver"
        )
    )
    two = fastest(lambda r: r["method"] == "scipy-trf-2point")
    exact = fastest(lambda r: r["method"] == "scipy-trf-jaxjac")
    adam = fastest(lambda r: r["method"] == "optax-adam")

    def ratio(a, b):
        return a["seconds"] / b["seconds"] if a and b else None

    def brief(r):
        if r is None:
            return None
        return {k: r[k] for k in ("method", "dtype", "sweep", "seconds", "param_error", "steps")}

    return dict(
        target=TARGET,
        free="no-cutoff",
        invlight_fastest=brief(inv),
        invlight_default=brief(default),
        scipy_2point_fastest=brief(two),
        scipy_jaxjac_fastest=brief(exact),
        adam_fastest=brief(adam),
        scipy_2point_over_invlight=ratio(two, inv),
        scipy_jaxjac_over_invlight=ratio(exact, inv),
        scipy_2point_over_default=ratio(two, default),
        scipy_jaxjac_over_default=ratio(exact, default),
        goal=10.0,
    )


def _fmt(x, spec=".3g"):
    if x is None:
        return ""
    if isinstance(x, bool):
        return "yes" if x else ""
    if isinstance(x, float):
        return "inf" if math.isinf(x) else format(x, spec)
    if isinstance(x, list | tuple):  # a coarse-to-fine subsample schedule
        return ",".join(f"{v:g}" for v in x)
    return str(x)


_TABLE = (
    ("sweep", "sweep"),
    ("method", "method"),
    ("peer", "peer"),
    ("free", "free"),
    ("dtype", "dtype"),
    ("knobs", None),
    ("pixels", "pixels"),
    ("s", "seconds"),
    ("compile s", "compile_seconds"),
    ("runs", "repeats"),
    ("steps", "steps"),
    ("s/step", "seconds_per_step"),
    ("step / fwd", "step_cost_in_forward_evals"),
    ("fwd ms", None),
    ("param err", "param_error"),
    ("worst", "worst_parameter"),
    ("rmse", "rmse"),
    ("peak MB", "peak_rss_mb"),
    ("status", "status"),
)


def _knob_text(r) -> str:
    parts = []
    for k in (
        "subsample",
        "rtol",
        "tol",
        "mode",
        "noise",
        "quality",
        "learning_rate",
        "jac",
        "lights",
    ):
        v = r.get(k)
        if v is None or (k == "subsample" and v == 1.0) or (k == "mode" and v == "fragment"):
            continue
        if (k == "noise" and v == "none") or (k == "lights" and v == 1) or k == "jac":
            continue
        parts.append(f"{k}={_fmt(v)}")
    return " ".join(parts)


def _table(rows) -> list[str]:
    lines = ["| " + " | ".join(h for h, _ in _TABLE) + " |", "|" + "---|" * len(_TABLE)]
    for r in rows:
        cells = []
        for h, k in _TABLE:
            if h == "knobs":
                cells.append(_knob_text(r))
            elif h == "fwd ms":
                f = r.get("forward_seconds")
                cells.append("" if f is None else f"{1e3 * f:.2f}")
            elif k == "status" and r.get("error"):
                cells.append(f"error: {r['error'][:80]}")
            else:
                cells.append(_fmt(r.get(k)))
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    return lines


def write_markdown(path: Path, record: dict) -> None:
    from invlight._image import write_atomically

    m, h, ref = record["machine"], record["headline"], record["reference"]
    lines = [
        "# invlight bench" + (" (quick)" if record.get("quick") else ""),
        "",
        f"Machine: {m['usable_cores']} usable cores (os.cpu_count() {m['cpu_count']}), "
        f"load average at start {_loads(m['load_average'])}, at end "
        f"{_loads(record.get('load_average_end', []))}; {m['memory_total_gb']} GB; "
        f"jax {m['jax']}, optimistix {m['optimistix']}, scipy {m['scipy']}; {m['platform']}.",
        "",
        f"Reference: {ref['description']}",
        "",
        "## Headline",
        "",
    ]
    lines += _headline_lines(h)
    lines += ["", "## Rows", ""] + _table(record["rows"])
    if record.get("scaling"):
        lines += ["", "## Scaling", ""] + _scaling_lines(record["scaling"])
    lines += ["", "## Notes", ""] + [f"- {n}" for n in NOTES]
    write_atomically(path, lambda tmp: tmp.write_text("\n".join(lines) + "\n"))


def _loads(x) -> str:
    return ", ".join(f"{v:.2f}" for v in x) if x else "?"


def _headline_lines(h) -> list[str]:
    def s(r):
        if r is None:
            return f"did not reach {TARGET:g}"
        return f"{r['seconds']:.3g} s ({r['method']}, {r['dtype']}, {r['steps']} steps)"

    def x(v):
        return "n/a" if v is None else f"{v:.2f}×"

    return [
        f"Free set: {h['free']} (the same 14 scalars, start and residual for every method); "
        f"target param_error <= {h['target']:g}.",
        "",
        f"- invlight fastest: {s(h['invlight_fastest'])}",
        f"- invlight default fit (lm, float64): {s(h['invlight_default'])}",
        f"- scipy trf 2-point fastest: {s(h['scipy_2point_fastest'])}",
        f"- scipy trf with the JAX Jacobian fastest: {s(h['scipy_jaxjac_fastest'])}",
        f"- optax Adam fastest: {s(h['adam_fastest'])}",
        "",
        f"**scipy trf 2-point fastest to 1e-4 / invlight fastest to 1e-4 = "
        f"{x(h['scipy_2point_over_invlight'])}** (goal: {h['goal']:g}× or more); "
        f"scipy trf JAX Jacobian / invlight fastest = {x(h['scipy_jaxjac_over_invlight'])}; "
        f"against the default fit: 2-point {x(h['scipy_2point_over_default'])}, JAX Jacobian "
        f"{x(h['scipy_jaxjac_over_default'])}.",
    ]


def _scaling_lines(rows) -> list[str]:
    cols = (
        ("study", "study"),
        ("free", "n_free"),
        ("lights", "lights"),
        ("views", "views"),
        ("size", "width"),
        ("pixels", "pixels"),
        ("fit s", "seconds"),
        ("steps", "steps"),
        ("s/step", "seconds_per_step"),
        ("step s", "step_seconds"),
        ("fwd ms", None),
        ("param err", "param_error"),
        ("peak MB", "peak_rss_mb"),
        ("status", "status"),
        ("note", "note"),
    )
    out = ["| " + " | ".join(c for c, _ in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c, k in cols:
            if c == "fwd ms":
                f = r.get("forward_seconds")
                cells.append("" if f is None else f"{1e3 * f:.2f}")
            elif c == "status" and r.get("error"):
                cells.append(f"error: {r['error'][:80]}")
            else:
                cells.append(_fmt(r.get(k)))
        out.append("| " + " | ".join(cells) + " |")
    return out


NOTES = (
    "seconds: median of the timed runs after one warm-up run (`runs` of them; quick mode "
    "and long rows stop early once the timed runs pass a budget: at least one; a warm-up "
    "in which JAX compiled nothing counts as the first); compile s: the warm-up's excess "
    "over that median.",
    "invlight's seconds are the whole of `fitters.fit` (the start and end Jacobians, "
    "gauges and uncertainties included); s/step is the time inside its solver loops per "
    "step (`result.stats` solve_seconds / steps, of the median-timed run; step_seconds in "
    "results.json: its median jitted step); step / fwd is that in units of one jitted "
    "forward evaluation (fwd ms) of the same residual at full resolution.",
    "subsample=0.0625,1 (and the like): fitters' coarse-to-fine schedule, one fit that "
    "solves on 1/16 of the covered pixels, then refines on all of them.",
    "scipy: least_squares(method='trf', x_scale='jac') on u (fitters' unconstrained "
    "coordinates), residual float64 and jitted; steps = nfev; its Jacobians cost 14 "
    "forward evaluations each (2-point) or one jitted jax.jacfwd.",
    "optax-adam: Adam on 0.5 mean(r^2) in u, one jitted lax.scan; the learning rate is the "
    "sweep's lowest final cost (sweep adam-lr).",
    "param err: the largest relative error over the free parameters against the truth; "
    "worst: which parameter.  peak MB: the process's peak resident memory during a timed run "
    "(all of the process, not the fit's increment).",
    "free 'all' rows fit the cutoff too (invlight only: annealed, then searched), 'no-cutoff' "
    "rows hold it at its true value; the headline uses 'no-cutoff' rows only.",
)


def plot(path: Path, rows) -> None:
    """Seconds against parameter error, log-log, one series per method; Pareto front."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from invlight._image import write_atomically

    pts = [
        r
        for r in rows
        if r.get("seconds")
        and r.get("param_error") is not None
        and math.isfinite(r["param_error"])
        and r.get("status") != "error"
    ]
    fig, ax = plt.subplots(figsize=(8, 5.5), dpi=110)
    methods = sorted({r["method"] for r in pts})
    cmap = plt.get_cmap("tab10")
    for i, m in enumerate(methods):
        for free, marker in (("no-cutoff", "o"), ("all", "s")):
            sel = [r for r in pts if r["method"] == m and r["free"] == free]
            if not sel:
                continue
            ax.scatter(
                [max(r["param_error"], 1e-16) for r in sel],
                [r["seconds"] for r in sel],
                color=cmap(i % 10),
                marker=marker,
                facecolors=cmap(i % 10) if free == "no-cutoff" else "none",
                label=m if free == "no-cutoff" else f"{m} (free: all)",
                s=36,
            )
    front = _pareto([r for r in pts if r["free"] == "no-cutoff" and r.get("noise") == "none"])
    if front:
        ax.step(
            [max(r["param_error"], 1e-16) for r in front],
            [r["seconds"] for r in front],
            where="post",
            color="k",
            ls="--",
            lw=1,
            label="Pareto front (no-cutoff)",
        )
        ax.scatter(
            [max(r["param_error"], 1e-16) for r in front],
            [r["seconds"] for r in front],
            s=120,
            facecolors="none",
            edgecolors="k",
        )
    ax.axvline(TARGET, color="grey", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("param_error (largest relative error over the free parameters)")
    ax.set_ylabel("seconds (median, after compilation)")
    ax.set_title("invlight bench: time against accuracy")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="best")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    write_atomically(path, lambda tmp: fig.savefig(tmp, format="png"))
    plt.close(fig)


def _pareto(rows):
    """Rows no other row beats in both seconds and param_error, by increasing error."""
    front, best = [], math.inf
    for r in sorted(rows, key=lambda r: (r["param_error"], r["seconds"])):
        if r["seconds"] < best:
            front.append(r)
            best = r["seconds"]
    return front


def write_outputs(out: Path, record: dict) -> None:
    import fitters

    out.mkdir(parents=True, exist_ok=True)
    record["headline"] = headline(record["rows"])
    fitters.write_json(out / "results.json", _json_safe(record))
    write_markdown(out / "results.md", record)
    plot(out / "tradeoff.png", record["rows"])


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


# --- the run ----------------------------------------------------------------------------------


def run(out_dir, kind: str = "quick", *, seed: int = 0, log=sys.stderr) -> dict:
    """Run the plan `kind` ("tiny", "quick" or "full") and write the outputs into out_dir."""
    jax.config.update("jax_enable_x64", True)
    out = Path(out_dir)
    t_start = time.perf_counter()
    cases = Cases(seed)
    record = dict(
        format="invlight.bench/1",
        quick=kind != "full",
        kind=kind,
        machine=machine(),
        rows=[],
    )
    plan, ref = _plan(kind, cases)
    ref_case = cases.get(ref["views"], ref["size"], free="all")
    record["reference"] = dict(
        preset="spot_sphere",
        views=ref["views"],
        width=ref["size"],
        height=ref["size"],
        pixels=ref_case.pixels,
        free_all=list(ref_case.free),
        free_no_cutoff=[g for g in ref_case.free if "spot_cutoff" not in g],
        description=(
            f"data_synth 'spot_sphere' (spotlight over a sphere on a ground plane, HDR, "
            f"local viewer), {ref['views']} views at {ref['size']}x{ref['size']}, "
            f"{ref_case.pixels} covered pixels, seed {seed}; free 'all' = "
            f"{', '.join(ref_case.free)} ({len(ref_case.params)} scalars); 'no-cutoff' = the "
            f"same with lights.0.spot_cutoff held at its true value."
        ),
    )

    def emit(row, where="rows"):
        row["load_average_1min"] = round(os.getloadavg()[0], 2)
        record[where].append(row)
        record["load_average_end"] = list(os.getloadavg())
        record["wall_seconds"] = time.perf_counter() - t_start
        write_outputs(out, record)
        e = row.get("param_error")
        log.write(
            f"[{time.perf_counter() - t_start:7.1f} s] {row['sweep']:>10} {row['method']:<28} "
            f"{row.get('dtype') or '':<8} {_knob_text(row):<28} "
            f"{_fmt(row.get('seconds'))} s  err {_fmt(e)}  {row.get('status')}\n"
        )
        log.flush()

    with _blas_threads(1) as n_blas:
        record["machine"]["blas_threads"] = 1 if n_blas else "unchanged (OpenBLAS not found)"
        for job in plan:
            late = time.perf_counter() - t_start > QUICK_DEADLINE_S
            if job.optional and kind == "quick" and late:
                record.setdefault("skipped", []).append(_describe_job(job))
                continue
            if job.where == "scaling":
                job.fn(out, record=record, log=log)
                continue
            result = job.fn(emit=emit) if job.emits else job.fn()
            if result is not None:
                emit(result, job.where)
    record["wall_seconds"] = time.perf_counter() - t_start
    write_outputs(out, record)
    return record


def _describe_job(job: Job) -> str:
    fn = job.fn
    kwargs = ", ".join(
        f"{k}={v}" for k, v in fn.keywords.items() if k not in ("repeats", "budget_s")
    )
    return f"{fn.func.__name__}({kwargs})"


def main(out_dir, quick: bool = False) -> dict:
    """`invlight bench`: the quick or the full benchmark into out_dir."""
    record = run(out_dir, "quick" if quick else "full")
    h = record["headline"]
    print(
        f"wrote {Path(out_dir) / 'results.json'}, results.md, tradeoff.png "
        f"({len(record['rows'])} rows, {record['wall_seconds']:.0f} s)"
    )
    print("\n".join(_headline_lines(h)[-1:]))
    return record


# --- scaling (full mode) ----------------------------------------------------------------------

# (views, size): about 1e4 to 4.6e6 covered pixels (spot_sphere covers ~73% of each image).
PIXEL_LADDER = ((1, 128), (4, 128), (4, 256), (8, 256), (8, 512), (16, 512), (24, 512))
LIGHT_COUNTS = (1, 2, 4, 8)
FREE_LADDER = (
    ("material.diffuse",),
    ("material.diffuse", "material.ambient"),
    ("material.diffuse", "material.ambient", "material.specular"),
    ("material.diffuse", "material.ambient", "material.specular", "material.shininess"),
    (
        "material.diffuse",
        "material.ambient",
        "material.specular",
        "material.shininess",
        "lights.0.attenuation",
    ),
    (
        "material.diffuse",
        "material.ambient",
        "material.specular",
        "material.shininess",
        "lights.0.attenuation",
        "lights.0.spot_exponent",
    ),
)
BIG = (64, 512)  # the 24 GiB question
MEMORY_LIMIT_GB = 24.0


def _scaling_point(spec: dict) -> dict:
    """One scaling measurement (run in a fresh process, so that its peak memory is that of
    one fit with its data, nothing else): LM in spec["dtype"] on the no-cutoff set."""
    jax.config.update("jax_enable_x64", True)
    cases = Cases(spec.get("seed", 0))
    case = cases.get(
        spec["views"],
        spec["size"],
        free=spec.get("free", "no-cutoff"),
        lights=spec.get("lights", 1),
        groups=spec.get("groups"),
    )
    with _blas_threads(1):
        row = run_invlight(
            case,
            solver="lm",
            dtype=spec.get("dtype", "float64"),
            repeats=spec.get("repeats", 1),
            budget_s=0.0,
            max_steps=spec.get("max_steps"),
            sweep=f"scaling-{spec['study']}",
            note=spec.get("note"),
        )
    row["study"] = spec["study"]
    row["process_peak_rss_mb"] = round(_process_peak_mb(), 1)
    return row


def _process_peak_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _run_point(spec: dict, timeout_s: float, memory_limit_mb: float) -> dict:
    """`_scaling_point(spec)` in a child process, killed (and reported so) past
    `timeout_s` or once its resident memory passes `memory_limit_mb`."""
    import json
    import subprocess

    code = (
        "import json, sys; from fitters.bench import _scaling_point, _json_safe; "
        "print('@@' + json.dumps(_json_safe(_scaling_point(json.loads(sys.argv[1])))))"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, json.dumps(spec)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    t0, peak, why = time.perf_counter(), 0.0, None
    while proc.poll() is None:
        rss = _child_rss_mb(proc.pid)
        peak = max(peak, rss)
        if rss > memory_limit_mb:
            why = f"killed: resident memory passed {memory_limit_mb:.0f} MB"
        elif time.perf_counter() - t0 > timeout_s:
            why = f"killed: ran past {timeout_s:.0f} s"
        if why:
            proc.kill()
            break
        time.sleep(0.2)
    out, _ = proc.communicate()
    lines = [ln for ln in (out or "").splitlines() if ln.startswith("@@")]
    if lines and not why:
        row = json.loads(lines[-1][2:])
        row["child_peak_rss_sampled_mb"] = round(peak, 1)
        return row
    base = {k: spec.get(k) for k in ("study", "views", "lights", "dtype")}
    base.update(width=spec["size"], height=spec["size"], sweep=f"scaling-{spec['study']}")
    return _row(
        **base,
        status="error",
        error=why or f"child exited {proc.returncode}",
        child_peak_rss_sampled_mb=round(peak, 1),
    )


def _child_rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def scaling(
    out_dir,
    *,
    record=None,
    log=sys.stderr,
    ladder=PIXEL_LADDER,
    light_counts=LIGHT_COUNTS,
    free_ladder=FREE_LADDER,
    small=(4, 128),
    big=BIG,
    timeout_s=1800.0,
) -> list[dict]:
    """Time per step and fit time against covered pixels, lights and free parameters, and
    peak memory against pixels: LM, float64, each point in a fresh process (a warm-up run
    and one timed run; points above 1.5e6 pixels: one run, JAX's compile time
    subtracted).  Then whether `big` (64 views at 512x512) fits in MEMORY_LIMIT_GB: run
    for two steps when the pixel ladder predicts it fits in the memory available (and
    killed if it passes that), else extrapolated, and marked so."""
    out = Path(out_dir)
    if record is None:
        record = dict(
            format="invlight.bench/1",
            quick=False,
            kind="scaling",
            machine=machine(),
            rows=[],
            reference=dict(description="scaling only"),
        )
    record.setdefault("scaling", [])
    t_start = time.perf_counter()
    available = _meminfo().get("MemAvailable", 8 * 2**20) / 1024

    def point(**spec):
        row = _run_point(spec, timeout_s, 0.85 * available)
        record["scaling"].append(row)
        record["load_average_end"] = list(os.getloadavg())
        write_outputs(out, record)
        log.write(
            f"[scaling {time.perf_counter() - t_start:7.1f} s] {spec['study']:>7} "
            f"{row.get('pixels')} px, {row.get('n_free')} free, {row.get('lights')} lights: "
            f"{_fmt(row.get('seconds'))} s, {_fmt(row.get('step_seconds'))} s/step, "
            f"{_fmt(row.get('peak_rss_mb'))} MB {row.get('status')} {row.get('error') or ''}\n"
        )
        log.flush()
        return row

    for views, size in ladder:
        repeats = 1 if views * size * size * 0.73 <= 1.5e6 else 0
        point(study="pixels", views=views, size=size, repeats=repeats)
    for n in light_counts:
        point(study="lights", views=small[0], size=small[1], lights=n, free=f"material x{n} lights")
    for groups in free_ladder:
        point(
            study="free",
            views=small[0],
            size=small[1],
            groups=list(groups),
            free=f"{len(groups)} groups",
        )
    row = _big_check(record["scaling"], big, available, point)
    if row not in record["scaling"]:  # an extrapolation (a run was added by `point`)
        record["scaling"].append(row)
    write_outputs(out, record)
    return record["scaling"]


def _linear_fit(rows, key):
    pts = [(r["pixels"], r[key]) for r in rows if r.get(key) and r.get("status") != "error"]
    if len(pts) < 2:
        return None
    x, y = np.array(pts, np.float64).T
    slope, intercept = np.polyfit(x, y, 1)
    return float(slope), float(intercept)


def _big_check(rows, big, available_mb, point) -> dict:
    """`big` (views, size): predict its peak memory and time per step from the pixel
    ladder (linear in pixels), and run it for two steps when the prediction fits in 70%
    of the memory available."""
    ladder = [r for r in rows if r.get("study") == "pixels" and r.get("status") != "error"]
    pixels = int(big[0] * big[1] ** 2 * _coverage(ladder))
    mem = _linear_fit(ladder, "peak_rss_mb")
    step = _linear_fit(ladder, "step_seconds")
    predicted_mb = mem[0] * pixels + mem[1] if mem else None
    prediction = dict(
        predicted_pixels=pixels,
        predicted_peak_rss_mb=None if predicted_mb is None else round(predicted_mb, 1),
        predicted_step_seconds=None if step is None else step[0] * pixels + step[1],
        memory_per_million_pixels_mb=None if mem is None else mem[0] * 1e6,
        memory_limit_gb=MEMORY_LIMIT_GB,
    )
    if predicted_mb is not None and predicted_mb < 0.7 * available_mb:
        row = point(
            study="big",
            views=big[0],
            size=big[1],
            repeats=0,
            max_steps=2,
            note="measured: 2 steps (memory and time per step), not a converged fit",
        )
        row.update(prediction)
        if row.get("status") != "error":
            row["fits_in_limit"] = bool(row["process_peak_rss_mb"] < 1024 * MEMORY_LIMIT_GB)
            return row
        prediction["run_error"] = row.get("error")
    fits = predicted_mb is not None and predicted_mb < 1024 * MEMORY_LIMIT_GB
    return _row(
        study="big",
        sweep="scaling-big",
        method="invlight-lm",
        dtype="float64",
        views=big[0],
        width=big[1],
        height=big[1],
        pixels=pixels,
        lights=1,
        n_free=14,
        free="no-cutoff",
        status="extrapolated",
        fits_in_limit=fits,
        peak_rss_mb=prediction["predicted_peak_rss_mb"],
        step_seconds=prediction["predicted_step_seconds"],
        note=(
            f"EXTRAPOLATED linearly in pixels from the pixel ladder, not run "
            f"({available_mb / 1024:.1f} GB available)"
        ),
        **prediction,
    )


def _coverage(ladder) -> float:
    fr = [r["pixels"] / (r["views"] * r["width"] * r["height"]) for r in ladder if r.get("pixels")]
    return float(np.mean(fr)) if fr else 0.73
