"""`invlight bench`: time against accuracy for every knob of a fit, against peers.

    invlight bench [--quick] --out DIR        (or: python benchmarks/fit_bench.py ...)

writes DIR/results.json ({"machine", "reference", "headline", "rows", "proposals"}),
DIR/results.md (tables and the headline ratio) and DIR/tradeoff.png (seconds against
parameter error, log-log, one series per method, the Pareto front marked).  The files
are rewritten (atomically) after every row, so an interrupted run leaves valid output.

The reference scene is data_synth's "spot_sphere" (a spotlight over a sphere on a ground
plane; free: material ambient, diffuse, specular and shininess, the attenuation, cutoff
and exponent: 15 scalars), 8 views at 256x256 (--quick: 4 views at 48x48).  Two free sets:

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
(median), and `step_cost_in_forward_evals` the time per step in units of it.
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
QUICK = dict(views=4, size=48)
TINY = dict(views=1, size=32)
INVLIGHT_SOLVERS = ("lm", "dogleg", "gn", "bfgs", "adam")
TOLERANCES = (1e-4, 1e-6, 1e-8, 1e-10)
SUBSAMPLES = (1.0, 0.25, 0.05)
NOISE = "gaussian:0.01"
ADAM_RATES = (1e-3, 3e-3, 1e-2, 3e-2, 1e-1)

KEYS = (
    "sweep",
    "method",
    "peer",
    "library",
    "solver",
    "dtype",
    "free",
    "n_free",
    "noise",
    "mode",
    "subsample",
    "schedule",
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
    "pixels",
    "n_residuals",
    "seconds",
    "compile_seconds",
    "compile_event_seconds",
    "repeats",
    "times",
    "steps",
    "jacobians",
    "seconds_per_step",
    "solve_seconds",
    "step_seconds",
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
KNOBS = (
    "solver",
    "dtype",
    "free",
    "noise",
    "mode",
    "subsample",
    "schedule",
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
    timed runs have used `budget_s`).  Returns (last result, timing dict).  `warm=False`:
    `fn` is compiled already (by an earlier call of the same shapes); no warm-up."""
    if not warm:
        out = None
        times, peak, before = [], 0.0, math.inf
        for _ in range(max(repeats, 1)):
            with _Memory() as mem:
                t0 = time.perf_counter()
                out = fn()
                times.append(time.perf_counter() - t0)
            peak, before = max(peak, mem.peak), min(before, mem.before)
            if sum(times) >= budget_s:
                break
        return out, dict(
            seconds=statistics.median(times),
            compile_seconds=0.0,
            compile_event_seconds=0.0,
            repeats=len(times),
            times=[round(t, 4) for t in times],
            peak_rss_mb=round(peak, 1),
            rss_before_mb=round(before, 1),
            peak_rss_first_mb=None,
        )
    with _Memory() as mem0, _CompileEvents() as events:
        t0 = time.perf_counter()
        out = fn()
        first = time.perf_counter() - t0
    times, peak, before = [], 0.0, None
    for _ in range(repeats):
        with _Memory() as mem:
            t0 = time.perf_counter()
            out = fn()
            times.append(time.perf_counter() - t0)
        peak = max(peak, mem.peak)
        before = mem.before if before is None else min(before, mem.before)
        if sum(times) >= budget_s:
            break
    single = not times
    if single:  # no timed repeat: the warm-up, less JAX's own compile time, is the measure
        times, peak, before = [max(first - events.seconds, 0.0)], mem0.peak, mem0.before
    median = statistics.median(times)
    return out, dict(
        seconds=median,
        compile_seconds=events.seconds if single else max(first - median, 0.0),
        compile_event_seconds=events.seconds,
        repeats=len(times),
        times=[round(t, 4) for t in times],
        peak_rss_mb=round(peak, 1),
        rss_before_mb=round(before, 1),
        peak_rss_first_mb=round(mem0.peak, 1),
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


# --- fitters' internals, and the work-arounds the benchmark needs -----------------------------


def _internals():
    from fitters import _fit, _params, _problem

    return _fit, _params, _problem


class _StaticKeys(dict):
    """fitters._fit._STATIC, but tolerant of an unhashable solver: optimistix's GaussNewton
    holds its LearningRate(1.0) as an array, and hashing the cache key fails
    (`TypeError: unhashable type`).  Such a solver is keyed by its structure and values."""

    @staticmethod
    def _key(key):
        try:
            hash(key)
            return key
        except TypeError:
            leaves, treedef = jax.tree_util.tree_flatten(key[0])
            values = tuple(np.asarray(x).tolist() for x in leaves)
            return (treedef, repr(values), *key[1:])

    def setdefault(self, key, default=None):
        return super().setdefault(self._key(key), default)

    def __getitem__(self, key):
        return super().__getitem__(self._key(key))

    def __contains__(self, key):
        return super().__contains__(self._key(key))


_SOLVER_FACTORIES: dict = {}  # fitters' _make_solver (or a proposal's) -> its memoised self
_STATIC_KEYS: list = []  # the one _StaticKeys that stands in for fitters._fit._STATIC


@contextlib.contextmanager
def _instrumented():
    """Patch fitters._fit for the benchmark, and time its solver loops and steps.

    - one solver object per (name, rtol, atol, learning rate): optax.adam(lr) builds new
      closures on every call, so without this every Adam fit recompiles its step;
    - _STATIC keyed as `_StaticKeys` does (else solver="gn" cannot run);
    - the time spent in `_solve` (solver loops, with their init) and in each `_step`.
    """
    _fit, _, _ = _internals()
    saved = (_fit._make_solver, _fit._solve, _fit._step, _fit._STATIC)
    clock = {"solve": 0.0, "steps": []}
    make_solver = _SOLVER_FACTORIES.setdefault(
        saved[0], functools.lru_cache(maxsize=None)(saved[0])
    )
    if not _STATIC_KEYS or _STATIC_KEYS[0][0] is not saved[3]:
        _STATIC_KEYS[:] = [(saved[3], _StaticKeys(saved[3]))]
    static = _STATIC_KEYS[0][1]

    def solve(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return saved[1](*args, **kwargs)
        finally:
            clock["solve"] += time.perf_counter() - t0

    def step(*args, **kwargs):
        t0 = time.perf_counter()
        out = jax.block_until_ready(saved[2](*args, **kwargs))
        clock["steps"].append(time.perf_counter() - t0)
        return out

    _fit._make_solver, _fit._solve, _fit._step, _fit._STATIC = make_solver, solve, step, static
    try:
        yield clock
    finally:
        _fit._make_solver, _fit._solve, _fit._step, _fit._STATIC = saved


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


@functools.lru_cache(maxsize=64)
def forward_seconds(case: Case, dtype: str = "float64", mode=None, subsample: float = 1.0):
    """One jitted evaluation of the residual (median), at the start point."""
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
    schedule=None,
    quality=None,
    learning_rate=None,
    max_steps=None,
    repeats=3,
    budget_s=10.0,
    sweep="solver",
    note=None,
    **fit_options,
) -> dict:
    """fitters.fit on `case`.  `schedule`, a tuple of subsample fractions, fits coarse to
    fine (each fit starting where the last ended); `fit_options` go to fitters.fit."""
    import fitters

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
        schedule=None if schedule is None else "->".join(f"{s:g}" for s in schedule),
        note=note,
        **fit_options,
        **case.describe,
    )
    kwargs = dict(solver=solver, dtype=dtype, free=case.free, gbufs=case.gbufs, **fit_options)
    given = dict(rtol=rtol, atol=atol, learning_rate=learning_rate, max_steps=max_steps)
    kwargs.update({k: v for k, v in given.items() if v is not None})
    if case.mode != case.scene.shading:
        kwargs["mode"] = case.mode
    stages = tuple(schedule) if schedule else (subsample,)
    starts: dict = {}  # one start scene per distinct start: fits compile per scene object

    def once(clock):
        solve0, step0 = clock["solve"], len(clock["steps"])
        scene, steps, results = case.scene, 0, []
        for k, frac in enumerate(stages):
            r = fitters.fit(scene, case.images, subsample=frac, **kwargs)
            steps += r.stats["steps"]
            results.append(r)
            if k + 1 < len(stages):
                key = (k, tuple(round(p["value"], 15) for p in r.parameters))
                scene = starts.setdefault(key, r.scene)
        return results[-1], steps, clock["solve"] - solve0, clock["steps"][step0:]

    try:
        with _instrumented() as clock:
            (last, steps, solve, step_times), timing = _measure(
                lambda: once(clock), repeats, budget_s
            )
        values = [p["value"] for p in last.parameters]
        error, worst = _param_error(case, values)
        fwd = forward_seconds(case, dtype, case.mode, stages[-1])
        per_step = solve / max(steps, 1)
        if repeats == 0:  # one run: its first step compiled; time the others
            step_times = step_times[1:] or step_times
            per_step = statistics.median(step_times) if step_times else None
        return _row(
            **base,
            **timing,
            steps=steps,
            status=last.stats["status"],
            param_error=error,
            worst_parameter=worst,
            rmse=last.stats["rmse"],
            n_residuals=last.stats.get("n_residuals"),
            solve_seconds=solve,
            seconds_per_step=per_step,
            step_seconds=statistics.median(step_times) if step_times else None,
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


def _adam_sweep(case, rates, steps, repeats, budget_s, emit) -> None:
    """The learning-rate sweep: one timed run per rate (one compile serves them all: the
    rate is an argument), then the rate of lowest final cost timed `repeats` times."""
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


# --- proposals: measured prototypes of faster defaults, not what invlight ships --------------


@contextlib.contextmanager
def _lm_linear_solver(solver):
    """fitters' "lm" with another lineax solver for its damped step."""
    import optimistix as optx

    _fit, _, _ = _internals()
    saved = _fit._make_solver

    def make(name, rtol, atol, learning_rate):
        if name == "lm":
            return optx.LevenbergMarquardt(rtol, atol, linear_solver=solver)
        return saved(name, rtol, atol, learning_rate)

    _fit._make_solver = make
    try:
        yield
    finally:
        _fit._make_solver = saved


def run_proposal_cholesky(case: Case, dtype="float64", repeats=3, budget_s=10.0) -> dict:
    import lineax as lx

    with _lm_linear_solver(lx.Normal(lx.Cholesky())):
        row = run_invlight(
            case, solver="lm", dtype=dtype, repeats=repeats, budget_s=budget_s, sweep="proposal"
        )
    row["method"] = "proposal: invlight-lm, linear_solver=lx.Normal(lx.Cholesky())"
    return row


@eqx.filter_jit
def _lm_normal(objective, u0, d, args, max_steps: int, rtol):
    """A whole Levenberg-Marquardt solve in one compiled loop: J by jax.jacfwd (one
    vectorised forward-mode pass), JᵀJ and Jᵀr formed directly, a Cholesky solve of the
    n x n damped system with Marquardt's diagonal damping (Nielsen's update).  In z,
    u = u0 + d z.  Stops when a step or the relative decrease of the cost is below rtol.
    Returns (u, steps, Jacobians)."""
    r_of = lambda z: objective.residuals(u0 + d * z, args)  # noqa: E731
    n = u0.shape[0]
    dt = u0.dtype

    def normal(z):
        r = r_of(z)
        J = jax.jacfwd(r_of)(z)
        return r @ r, J.T @ J, J.T @ r

    def cond(c):
        return (c["k"] < max_steps) & ~c["done"]

    def body(c):
        z, cost, A, g, lam = c["z"], c["cost"], c["A"], c["g"], c["lam"]
        D = jnp.diag(jnp.maximum(jnp.diag(A), jnp.finfo(dt).tiny))
        step = -jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(A + lam * D), g)
        z_new = z + step
        r_new = r_of(z_new)
        cost_new = r_new @ r_new
        predicted = -2 * (step @ g) - step @ (A @ step)
        rho = (cost - cost_new) / jnp.where(predicted > 0, predicted, 1)
        accept = (cost_new < cost) & jnp.isfinite(cost_new)
        # No new Jacobian after the last step: nothing would use it.
        keep = lambda _: (jnp.where(accept, cost_new, cost), A, g)  # noqa: E731
        cost2, A2, g2 = jax.lax.cond(accept & (c["k"] + 1 < max_steps), normal, keep, z_new)
        small = jnp.max(jnp.abs(step)) <= rtol * (1 + jnp.max(jnp.abs(z)))
        flat = accept & (cost - cost_new <= rtol * cost)
        grow = jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3).astype(dt)
        return dict(
            z=jnp.where(accept, z_new, z),
            cost=cost2,
            A=A2,
            g=g2,
            lam=jnp.where(accept, lam * grow, lam * c["nu"]),
            nu=jnp.where(accept, jnp.asarray(2, dt), c["nu"] * 2),
            k=c["k"] + 1,
            jacobians=c["jacobians"] + accept.astype(jnp.int32),
            done=small | flat,
        )

    z0 = jnp.zeros(n, dt)
    cost, A, g = normal(z0)
    carry = dict(
        z=z0,
        cost=cost,
        A=A,
        g=g,
        lam=jnp.asarray(1e-3, dt),
        nu=jnp.asarray(2, dt),
        k=jnp.asarray(0, jnp.int32),
        jacobians=jnp.asarray(1, jnp.int32),
        done=jnp.asarray(False),
    )
    out = jax.lax.while_loop(cond, body, carry)
    return u0 + d * out["z"], out["k"], out["jacobians"]


def run_proposal_fused(
    case: Case,
    dtype="float64",
    repeats=3,
    budget_s=10.0,
    rtol=None,
    subsample=1.0,
    schedule=None,
    final_steps=100,
) -> dict:
    """The prototype `_lm_normal`, with fitters' column scaling (unit columns of J at the
    start, of the first stage's problem) inside the timed run.  `schedule`: subsample
    fractions, coarse to fine, each stage but the last at rtol 1e-4; the last stage takes
    at most `final_steps` steps (1: one Gauss-Newton step at full resolution, kept if it
    lowers the cost)."""
    rtol = (1e-10 if dtype == "float64" else 1e-6) if rtol is None else rtol
    stages = tuple(schedule) if schedule else (subsample,)
    name = "fused LM (JᵀJ + Cholesky, one compiled loop)"
    if schedule and final_steps == 1:
        name += ", then 1 full-resolution step"
    base = dict(
        sweep="proposal",
        method=f"proposal: {name}",
        peer=False,
        library="invlight (prototype)",
        solver="lm-normal",
        dtype=dtype,
        rtol=rtol,
        subsample=stages[-1],
        max_steps=100,
        schedule=None if schedule is None else "->".join(f"{f:g}" for f in schedule),
        **case.describe,
    )
    try:
        problems = [_peer_problem(case, dtype, None, f) for f in stages]
        jd = problems[0][1][1].dtype
        u_start = jnp.asarray(problems[0][2], jd)
        tols = [jnp.asarray(1e-4 if k + 1 < len(stages) else rtol, jd) for k in range(len(stages))]

        def once():
            objective, args, _ = problems[0]
            norms = jnp.linalg.norm(_jacobian(objective, u_start, args), axis=0)
            d = jnp.where(norms > 0, 1 / jnp.where(norms > 0, norms, 1), 1)
            u, steps, jacobians = u_start, 0, 0
            for i, ((objective, args, _), tol) in enumerate(zip(problems, tols)):
                limit = final_steps if i + 1 == len(stages) else 100
                u, k, j = _lm_normal(objective, u, d, args, limit, tol)
                steps, jacobians = steps + int(k), jacobians + int(j)
            return np.asarray(u), steps, jacobians

        (u, steps, jacobians), timing = _measure(once, repeats, budget_s)
        values = _values(case, u)
        error, worst = _param_error(case, values)
        fwd = forward_seconds(case, dtype)
        per_step = timing["seconds"] / max(steps, 1)
        return _row(
            **base,
            **timing,
            steps=steps,
            jacobians=jacobians + 1,
            status="converged" if steps < 100 * len(stages) or final_steps < 100 else "max_steps",
            param_error=error,
            worst_parameter=worst,
            rmse=_rmse(case, values),
            seconds_per_step=per_step,
            forward_seconds=fwd,
            step_cost_in_forward_evals=per_step / fwd,
            note="fwd = one full-resolution forward evaluation",
        )
    except Exception as e:
        traceback.print_exc(file=sys.stderr)
        return _failed(base, e)


# --- configurations -------------------------------------------------------------------------------


@dataclasses.dataclass
class Job:
    """One entry of a plan: `fn(**extra)` returns a row, or emits rows itself (`emits`).
    `optional` jobs are skipped once a quick run has used QUICK_DEADLINE_S."""

    fn: object
    where: str = "rows"
    optional: bool = False
    emits: bool = False


QUICK_DEADLINE_S = 120.0  # quick mode: optional rows start only before this much wall time
QUICK_MAX_STEPS = 150  # quick mode: solver steps at most (recorded in each row)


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
        return dict(max_steps=200) if solver == "adam" and not quick else {}

    sci = functools.partial(run_scipy, repeats=reps, budget_s=budget)
    if kind == "tiny":
        add(inv, fixed, solver="bfgs", dtype="float64")
        add(sci, fixed, jac="2-point")
        add(run_adam_peer, fixed, rate=0.03, steps=20, repeats=1, budget_s=0.0)
        return plan, ref

    # The comparison: every solver in both dtypes, both scipy peers, Adam; one free set.
    # (Quick mode: what a loaded machine may skip, to stay within its time, comes last.)
    for solver in ("lm", "bfgs"):
        for dtype in ("float64", "float32"):
            add(inv, fixed, solver=solver, dtype=dtype)
    add(sci, fixed, jac="2-point")
    add(sci, fixed, jac="jax")
    for tol in (1e-4, 1e-6) if quick else TOLERANCES:
        add(sci, fixed, jac="2-point", tol=tol, sweep="tolerance")
        add(sci, fixed, jac="jax", tol=tol, sweep="tolerance")
    for solver in ("dogleg", "gn", "adam"):
        add(inv, fixed, solver=solver, dtype="float64", **adam_steps(solver))
    rates = ADAM_RATES[2:]
    sweep = functools.partial(_adam_sweep, fixed, rates, 600 if quick else 300, reps, budget)
    plan.append(Job(sweep, emits=True))
    # The presets of `invlight fit --quality`.  Quick: on the no-cutoff set, where balanced
    # and accurate reuse the compiled lm steps above; full: on the reference's own list too.
    for case in (fixed,):
        for name, q in fitters.QUALITIES.items():
            q = dict(q)
            add(
                inv,
                case,
                solver=q.pop("solver", "lm"),
                quality=name,
                sweep="quality",
                optional=quick and name == "fast",
                **q,
            )
    for solver in ("dogleg", "gn", "adam"):
        add(inv, fixed, solver=solver, dtype="float32", optional=True, **adam_steps(solver))
    # Proposals: measured prototypes of a faster default, kept out of `rows`.
    add(run_proposal_fused, fixed, "float64", reps, budget, where="proposals", optional=True)
    for dtype in ("float64", "float32"):
        add(
            run_proposal_fused,
            fixed,
            dtype,
            reps,
            budget,
            schedule=(0.05, 1.0),
            final_steps=1,
            where="proposals",
            optional=True,
        )
    if quick:
        return plan, ref
    add(run_proposal_fused, fixed, "float32", reps, budget, where="proposals")
    add(run_proposal_cholesky, fixed, "float64", reps, budget, where="proposals")
    for frac in SUBSAMPLES[1:]:
        add(run_proposal_fused, fixed, "float64", reps, budget, subsample=frac, where="proposals")
    plan.append(Job(scaling, where="scaling"))
    # Full mode, after the scaling study: the knob sweeps, with LM (the default).
    for frac in SUBSAMPLES[1:]:
        for dtype in ("float64", "float32"):
            add(inv, fixed, solver="lm", dtype=dtype, subsample=frac, sweep="subsample")
    for dtype in ("float64", "float32"):
        add(inv, fixed, solver="lm", dtype=dtype, schedule=(0.05, 1.0), sweep="subsample")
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
            and r["schedule"] is None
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
        "schedule",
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
    if record.get("proposals"):
        lines += [
            "",
            "## Proposals (measured prototypes; not what `invlight fit` runs, not in `rows`)",
            "",
        ]
        lines += _table(record["proposals"])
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
    "and long rows stop early once the timed runs pass a budget: at least one); compile s: "
    "the warm-up's excess over that median.",
    "invlight's seconds are the whole of `fitters.fit` (the start and end Jacobians, "
    "gauges and uncertainties included); s/step is the time inside its solver loops per "
    "step; step / fwd is that in units of one jitted forward evaluation (fwd ms) of the "
    "same residual.",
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
    "The benchmark patches fitters._fit while it runs (see fitters/bench.py, _instrumented): "
    "one solver object per configuration (Adam would recompile on every fit), a _STATIC "
    "cache that accepts GaussNewton (else solver='gn' raises TypeError), and timers.",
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
    plot(out / "tradeoff.png", record["rows"] + record.get("proposals", []))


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
        proposals=[],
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
            proposals=[],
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
