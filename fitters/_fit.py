"""`fit`: recover the free parameters of a scene from its images.

The fit works in z, where each free scalar's unconstrained value is u = u0 + d z and d is
chosen so that every column of the starting Jacobian has unit norm: the solver sees
parameters of one size (optimistix's Levenberg-Marquardt damps with the identity).

It runs as a Python loop of jitted optimistix steps, so it can show progress and stop
cleanly on Ctrl-C with the best point so far.  A free spot cutoff, whose derivative is
zero almost everywhere, is fitted by annealing: the cone's edge is a sigmoid whose width
shrinks over stages to GL's exact step (`SPOT_SCHEDULE`, degrees).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from invlight import InvlightError
from invlight._image import write_atomically
from invlight._render import gbuffers
from invlight._scene import Scene, load_images, load_scene, scene_to_dict

from ._analysis import Degeneracy, column_norms, covariance, find_gauges
from ._params import (
    COLOUR_FIELDS,
    Parameter,
    all_groups,
    dvalue_du,
    expand,
    group_value,
    jacobian_blocks,
    records,
    to_unconstrained,
    to_value,
)
from ._problem import LOSSES, make_problem, residuals
from ._solvers import SOLVERS, HessianForm, jacobian, make_solver

__all__ = ["FitResult", "fit", "SOLVERS", "QUALITIES"]

SPOT_SCHEDULE = (4.0, 1.0, 0.25, 0.0625, 0.0)
STALL = 10  # steps without progress that end a trust-region solve
SETTLED = 100  # an improving step that moves no value by more than SETTLED * rtol ends it
# Tolerances by working precision, and the user-facing speed/accuracy presets.
QUALITIES = {
    "fast": dict(dtype="float32", rtol=1e-4, atol=1e-7, subsample=(0.0625, 0.25)),
    "balanced": dict(dtype="float32", rtol=1e-6, atol=1e-9, subsample=1.0),
    "accurate": dict(dtype="float64", rtol=1e-10, atol=1e-14, subsample=1.0),
}


@dataclasses.dataclass
class FitResult:
    scene: Scene  # the fitted scene
    parameters: list[dict]  # one per free scalar: name, value, start, stderr, identifiable
    stats: dict
    warnings: list[str]
    correlation: np.ndarray | None = None
    result: object = None  # the optimistix RESULTS code of the last solve
    history: list[float] = dataclasses.field(default_factory=list)  # cost after each step

    @property
    def converged(self) -> bool:
        return self.stats["status"] == "converged"

    def value(self, name: str) -> float:
        return next(p["value"] for p in self.parameters if p["name"] == name)

    def to_json(self) -> dict:
        d = scene_to_dict(self.scene)
        out = {"format": "invlight.fit/1"}
        out.update({k: d[k] for k in ("material", "lights", "light_model")})
        out["parameters"] = self.parameters
        out["correlation"] = (
            None if self.correlation is None else np.round(self.correlation, 6).tolist()
        )
        out["stats"] = self.stats
        out["warnings"] = self.warnings
        return _finite_json(out)


def _finite_json(x):
    """Non-finite floats become null: FIT.json never holds NaN or Infinity."""
    if isinstance(x, dict):
        return {k: _finite_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_finite_json(v) for v in x]
    if isinstance(x, float | np.floating):
        return float(x) if math.isfinite(x) else None
    return x


class _Objective(eqx.Module):
    """z -> residuals (or half their squared norm, for minimisers)."""

    scene: Scene = eqx.field(static=True)
    params: tuple[Parameter, ...] = eqx.field(static=True)
    loss: str = eqx.field(static=True)
    loss_scale: float = eqx.field(static=True)
    spot: bool = eqx.field(static=True)  # whether to pass the annealed spot smoothing
    scalar: bool = eqx.field(static=True)
    # Which entries of u the solver moves (all when None); the others stay at u0, which is
    # an argument, so held values (a searched cutoff) change without recompiling.
    moving: tuple[int, ...] | None = eqx.field(static=True, default=None)

    @property
    def blocks(self):
        """The blocks `HessianForm` differentiates z by (indices into z)."""
        moving = range(len(self.params)) if self.moving is None else self.moving
        return tuple(
            tuple(j for j, k in enumerate(moving) if k in block)
            for block in jacobian_blocks(self.params)
            if any(k in block for k in moving)
        )

    def values(self, z, u0, d):
        """The parameters' values, one scalar each, from z (an array or a sequence)."""
        u = [u0[k] for k in range(len(self.params))]
        for j, k in enumerate(range(len(self.params)) if self.moving is None else self.moving):
            u[k] = u[k] + d[j] * z[j]
        return [to_value(u[k], p) for k, p in enumerate(self.params)]

    def residuals(self, z, args):
        problem, u0, d, smoothing = args
        m, ls, lm = records(self.scene, list(self.params), self.values(z, u0, d))
        return residuals(
            m,
            ls,
            lm,
            problem,
            spot_smoothing=smoothing if self.spot else None,
            loss=self.loss,
            loss_scale=self.loss_scale,
        )

    def __call__(self, z, args):
        r = self.residuals(z, args)
        return (0.5 * jnp.sum(r * r) if self.scalar else r), None


def _cast_floats(tree, dtype):
    def cast(x):
        if eqx.is_inexact_array(x) and x.dtype != dtype:
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


def _cost(state):
    info = getattr(state, "f_info", None)
    if info is not None and hasattr(info, "residual"):
        return 0.5 * jnp.sum(info.residual**2)
    if info is not None and hasattr(info, "f"):
        return info.f
    return state.f


class _Progress:
    def __init__(self, enabled: bool, verbose: bool = False):
        self.enabled = enabled
        self.verbose = verbose

    def __call__(self, stage: str, step: int, cost: float, size: float):
        if self.enabled:
            sys.stderr.write(f"\r  {stage}step {step:4d}  cost {cost:.6e}  |dz| {size:.2e}   ")
            if self.verbose:
                sys.stderr.write("\n")
            sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


# By solver, objective and shapes: (the residuals' shape, whose tracing costs ~0.1 s, and
# the static parts of the solver's state).
_STATIC: dict = {}


@eqx.filter_jit
def _step(solver, objective, z, state, args):
    """One solver step; compiled once per (solver, objective, shapes), reused by every
    stage and every call."""
    options, tags = {}, frozenset()
    z, state, _ = solver.step(objective, z, args, options, state, tags)
    state = _cast_floats(state, z.dtype)
    done, result = solver.terminate(objective, z, args, options, state, tags)
    return z, state, done, result, _cost(state)


def _solve(solver, objective, z0, args, max_steps, progress, stage, on_cost, step_times):
    """Run `solver` from z0 as a loop of jitted steps, appending each step's seconds to
    `step_times`; `on_cost(z, cost)` after each step may end the solve (converged) by
    returning True.  Returns (z, steps, status, result)."""
    options, tags = {}, frozenset()
    # A new state carries a new linearisation jaxpr, which jit compares by identity: reuse
    # the first one's static parts, so that later stages and fits hit the compiled step.
    leaves, treedef = jax.tree_util.tree_flatten((z0, args))
    key = (
        solver,
        objective,
        treedef,
        tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves),
    )
    try:
        hash(key)
    except TypeError:  # a solver holding unhashable fields (GaussNewton's learning rate)
        key = (id(solver),) + key[1:]
    f_struct, static = _STATIC.get(key, (None, None))
    if f_struct is None:
        f_struct = jax.eval_shape(lambda: objective(z0, args)[0])
    state = solver.init(objective, z0, args, options, f_struct, None, tags)
    # optimistix makes some scalars of its state (the trust region's step size) in the
    # default float type; with x64 on they would turn a float32 solve into a mixed one.
    state = _cast_floats(state, z0.dtype)
    if static is None:
        static = eqx.filter(state, eqx.is_array, inverse=True)
        _STATIC[key] = (f_struct, static)
    state = eqx.combine(eqx.filter(state, eqx.is_array), static)

    z, steps, status, result = z0, 0, "max_steps", optx.RESULTS.successful
    # optax's Adam raises a float to its int32 step count, which strict promotion refuses.
    if isinstance(solver, optx.OptaxMinimiser):
        promotion = jax.numpy_dtype_promotion("standard")
    else:
        promotion = contextlib.nullcontext()
    # A trust-region solve that has not lowered its best cost by rtol in STALL steps is at
    # the cost's rounding floor (where a parameter at a range end, whose transform is
    # flat, can wander without changing anything): it has converged.
    best, since = math.inf, 0
    while steps < max_steps:
        t0 = time.perf_counter()
        with promotion:
            z_new, state, done, result, cost = _step(solver, objective, z, state, args)
        cost = float(cost)  # (waits for the step)
        step_times.append(time.perf_counter() - t0)
        steps += 1
        size = float(jnp.max(jnp.abs(z_new - z)))
        z = z_new
        settled = on_cost(z, cost)
        progress(stage, steps, cost, size)
        if bool(done):
            status = "converged" if result == optx.RESULTS.successful else "failed"
            break
        if settled and steps > 1:
            status = "converged"
            break
        since = 0 if cost < best * (1 - solver.rtol) else since + 1
        best = min(best, cost)
        if isinstance(solver, HessianForm) and since >= STALL:
            status = "converged"
            break
    return z, steps, status, result


def fit(
    scene,
    images=None,
    *,
    solver: str = "lm",
    dtype: str = "float64",
    free=None,
    max_steps: int = 400,
    rtol: float | None = None,
    atol: float | None = None,
    mode: str | None = None,
    weights=None,
    loss: str = "linear",
    loss_scale: float = 0.05,
    subsample: float | tuple[float, ...] = 1.0,
    learning_rate: float = 0.02,
    progress: bool = False,
    gbufs=None,
    hold=(),
) -> FitResult:
    """Fit the free parameters of `scene` (a Scene or a path to scene.json) to `images`
    (linear float (H, W, 3) arrays, one per view; read from the scene's files if None).

    `free` overrides the scene's free list; "auto" frees every parameter the images
    determine.  `solver` is one of SOLVERS; `dtype` "float32" or "float64" is the working
    precision (the final analysis is always float64).  `hold` names single scalars of the
    free groups to keep at their scene values (e.g. "lights.0.attenuation[2]").  Bad input
    raises InvlightError.
    """
    t_start = time.perf_counter()
    if not isinstance(scene, Scene):
        scene = load_scene(scene)
    if images is None:
        images = load_images(scene)
    if dtype not in ("float32", "float64"):
        raise InvlightError(f"dtype: must be float32 or float64; got {dtype!r}")
    if loss not in LOSSES:
        raise InvlightError(f"loss: must be one of {', '.join(LOSSES)}; got {loss!r}")
    levels = _levels(subsample)
    if not jax.config.jax_enable_x64:  # the analysis is float64 whatever the working dtype
        jax.config.update("jax_enable_x64", True)
    jdtype = jnp.float64 if dtype == "float64" else jnp.float32
    rtol = (1e-10 if dtype == "float64" else 1e-6) if rtol is None else rtol
    atol = (1e-14 if dtype == "float64" else 1e-9) if atol is None else atol
    auto = free == "auto" or free == ["auto"]
    groups = all_groups(scene) if auto else (scene.free if free is None else list(free))
    if not groups:
        raise InvlightError("free: no parameter is free; name some with --free or in scene.json")
    params = [p for p in expand(scene, groups) if p.name not in set(hold)]
    if not params:
        raise InvlightError("free: every free parameter is held; nothing to fit")
    gbufs = gbuffers(scene) if gbufs is None else gbufs
    u_start = np.array([to_unconstrained(_start(scene, p), p) for p in params])
    spot = any(p.field == "spot_cutoff" for p in params)
    smoothing0 = SPOT_SCHEDULE[-2] if spot else 0.0

    # The Jacobian at the start, in float64, on the first level's pixels: column scales,
    # gauges and the colours' start.
    at = _ValueResiduals(scene, tuple(params))
    v_start = jnp.asarray(_values(params, u_start))
    dv_du = np.array([dvalue_du(u_start[k], p) for k, p in enumerate(params)])
    problem64 = make_problem(scene, images, gbufs, mode=mode, dtype=jnp.float64, weights=weights)
    start64 = problem64
    if levels[0] < 1:
        start64 = make_problem(
            scene, images, gbufs, mode=mode, dtype=jnp.float64, weights=weights, subsample=levels[0]
        )
        # Compiled now, so that an interrupted fit can be analysed within a moment.
        _value_gram.lower(at, v_start, problem64, jnp.asarray(0.0)).compile()
    Gv, gv, rss0, _ = _value_gram(at, v_start, start64, jnp.asarray(SPOT_SCHEDULE[0]))
    G0 = np.asarray(Gv) * np.outer(dv_du, dv_du)  # in u
    warnings: list[str] = []
    names = [p.name for p in params]
    gauges = find_gauges(G0, names)
    held = {i for g in gauges for i in g.held}
    undetermined = {i for g in gauges for i in g.members}
    for g in gauges:
        warnings.append(_gauge_warning(g, names, scene, params))
    active = [i for i in range(len(params)) if i not in held]
    if not active:
        raise InvlightError("free: the images determine none of the free parameters")
    # The colours enter the shading linearly: with everything else at its start, one
    # linear least-squares solve gives the best colours for it, so a start far off in
    # colour costs nothing.  Kept only where it lowers the cost (clamping and censoring
    # make the model only piecewise linear).
    colours = [i for i in active if params[i].field in COLOUR_FIELDS]
    if colours:
        v_try = _best_colours(np.asarray(Gv), np.asarray(gv), np.asarray(v_start), colours, params)
        if float(_value_rss(at, jnp.asarray(v_try), start64)) < float(rss0):
            u_start[colours] = [to_unconstrained(v_try[i], params[i]) for i in colours]
            # (The colours' columns do not depend on the colours; the others' scales are
            # still close enough to condition the solve.)
            dv_du = np.array([dvalue_du(u_start[k], p) for k, p in enumerate(params)])
            G0 = np.asarray(Gv) * np.outer(dv_du, dv_du)
    norms = column_norms(G0)[active]
    d = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 1.0)

    sub = [params[i] for i in active]
    problems = [
        make_problem(scene, images, gbufs, mode=mode, dtype=jdtype, weights=weights, subsample=f)
        for f in levels
    ]
    scalar = solver in ("bfgs", "adam")
    opt = make_solver(solver, rtol, atol, learning_rate)
    cast = lambda x: jnp.asarray(x, jdtype)  # noqa: E731
    history: list[float] = []
    best = {"cost": math.inf, "u": u_start[active]}

    bar = _Progress(bool(progress), progress == "verbose")
    steps, status, result = 0, "max_steps", None
    resolution = np.zeros(len(params))
    u = u_start[active].copy()

    clock = {"solve": 0.0, "steps": []}

    def run(solver_, objective, moving, width, limit, stage, problem):
        """One solve from u over the entries `moving`; updates u."""
        best["cost"] = math.inf  # each stage has its own objective

        def on_cost(z, cost):
            """Records the step; True when an improving step moved no value by more than
            rtol of itself (in z it may still move far: near a range end the transforms
            are flat, and there the solve would creep on for hundreds of steps)."""
            nonlocal steps
            steps += 1  # counted here, so that an interrupted stage's steps count too
            history.append(cost)
            if not cost < best["cost"]:
                return False
            before = best.get("values") if math.isfinite(best["cost"]) else None
            best.update(cost=cost, u=_moved(u, moving, d, z))
            best["values"] = _values(sub, best["u"])
            if before is None:
                return False
            change = np.abs(best["values"] - before)
            return bool(np.all(change <= SETTLED * rtol * np.maximum(np.abs(before), 1e-3)))

        args = (problem, cast(u), cast(d[list(moving)]), cast(width))
        t0 = time.perf_counter()
        try:
            z, _, status_, result_ = _solve(
                solver_,
                objective,
                cast(np.zeros(len(moving))),
                args,
                limit,
                bar,
                stage,
                on_cost,
                clock["steps"],
            )
        finally:
            clock["solve"] += time.perf_counter() - t0
        u[:] = _moved(u, moving, d, z)
        return status_, result_

    everything = tuple(range(len(sub)))
    try:
        if spot:
            # Anneal the cone's edge with loose tolerances: each stage only brings the next
            # one close.  Then GL's exact edge, where the cutoff's derivative is zero: a 1-D
            # search places each cutoff, and the rest is refitted with the cutoffs held.
            coarse = make_solver(solver, 1e-4, 1e-8, learning_rate)
            smooth = _Objective(scene, tuple(sub), loss, loss_scale, True, scalar, everything)
            for width in SPOT_SCHEDULE[:-1]:
                limit = min(25, max_steps - steps)
                stage = f"edge {width:g} deg  "
                status, result = run(coarse, smooth, everything, width, limit, stage, problems[0])
            cutoffs = [k for k, p in enumerate(sub) if p.field == "spot_cutoff"]
            rest = tuple(k for k in everything if k not in cutoffs)
            exact = _Objective(scene, tuple(sub), loss, loss_scale, True, scalar, rest)
            for _ in range(2):
                for k in cutoffs:
                    u[k], resolution[active[k]] = _search_cutoff(
                        exact, k, sub[k], u, d[list(rest)], problems[-1], cast
                    )
                if rest:
                    limit, stage = max_steps - steps, "exact edge  "
                    status, result = run(opt, exact, rest, 0.0, limit, stage, problems[-1])
        else:
            objective = _Objective(scene, tuple(sub), loss, loss_scale, False, scalar, everything)
            for f, problem in zip(levels, problems):
                stage = f"{f:.4g} of the pixels  " if len(levels) > 1 else ""
                status, result = run(
                    opt, objective, everything, 0.0, max_steps - steps, stage, problem
                )
    except KeyboardInterrupt:
        status = "interrupted"
        u[:] = best["u"]
    finally:
        bar.close()
    values = np.array([_start(scene, p) for p in params])
    values[active] = _values(sub, u)

    # The analysis is in the parameters' own units (not the transformed ones, whose
    # derivative vanishes on a bound), in float64, on every covered pixel.
    v = jnp.asarray(values)
    # The Jacobian at the narrowest smoothed edge: at GL's exact edge the cutoff's column
    # is zero, though the images do determine it (to about a pixel).  The residuals are
    # GL's exact ones.
    G, _, rss, m = _value_gram(at, v, problem64, jnp.asarray(smoothing0))
    G = np.asarray(G)
    if spot:
        # Everything but the cutoffs on GL's exact edge: the smoothed edge's tails light
        # pixels that no light reaches, and would make a colour seen nowhere look measured.
        G_exact = np.array(_value_gram(at, v, problem64, jnp.asarray(0.0))[0])
        cut = [k for k, p in enumerate(params) if p.field == "spot_cutoff"]
        G_exact[cut, :], G_exact[:, cut] = G[cut, :], G[:, cut]
        G = G_exact
    G, rss = G[np.ix_(active, active)], float(rss)
    # Parameters that become undetermined only at the solution (e.g. a highlight fitted away).
    for g in find_gauges(G, [names[i] for i in active]):
        g = Degeneracy(tuple(active[i] for i in g.members), tuple(active[i] for i in g.held))
        undetermined |= set(g.members)
        warnings.append(_gauge_warning(g, names, scene, params, held_now=False))
    cov, sigma2 = covariance(G, rss, m)
    stderr = np.full(len(params), np.nan)
    stderr[active] = np.sqrt(np.maximum(np.diag(cov), 0))
    # A cutoff is known no better than the plateau of its search (uniform: width / sqrt 12).
    stderr = np.maximum(stderr, resolution / math.sqrt(12))
    sd = np.sqrt(np.maximum(np.diag(cov), 0))
    corr = cov / np.outer(np.where(sd > 0, sd, 1), np.where(sd > 0, sd, 1))

    fitted = _with_values(scene, params, values)
    table = [
        {
            "name": p.name,
            "value": float(values[k]),
            "start": float(_start(scene, p)),
            "stderr": None if k in undetermined or not np.isfinite(stderr[k]) else float(stderr[k]),
            "identifiable": k not in undetermined,
            "held": k in held,
        }
        for k, p in enumerate(params)
    ]
    n = len(active)
    stats = {
        "status": status,
        "solver": solver,
        "dtype": dtype,
        "steps": steps,
        "seconds": time.perf_counter() - t_start,
        "rmse": math.sqrt(rss / max(m, 1)),
        "chi2": rss,
        "reduced_chi2": sigma2,
        "n_residuals": m,
        "n_free": n,
        "aic": m * math.log(max(rss, 1e-300) / m) + 2 * n,
        "bic": m * math.log(max(rss, 1e-300) / m) + n * math.log(m),
        "loss": loss,
        "subsample": levels[0] if len(levels) == 1 else list(levels),
        "solve_seconds": clock["solve"],
        "step_seconds": float(np.median(clock["steps"])) if clock["steps"] else None,
        "mode": mode or scene.shading,
        "free": list(groups),
    }
    if status != "converged":
        warnings.append(f"the solver stopped before converging ({status}) after {steps} steps")
    corr_full = np.full((len(params), len(params)), np.nan)
    corr_full[np.ix_(active, active)] = corr
    return FitResult(fitted, table, stats, warnings, corr_full, result, history)


def _levels(subsample) -> tuple[float, ...]:
    """The pixel fractions the solve runs at, in turn: one, or a coarse-to-fine schedule."""
    levels = (subsample,) if np.ndim(subsample) == 0 else tuple(subsample)
    try:
        levels = tuple(float(f) for f in levels)
    except (TypeError, ValueError):
        levels = ()
    if not levels or not all(0 < f <= 1 for f in levels) or list(levels) != sorted(levels):
        raise InvlightError(
            f"subsample: must be a fraction in (0, 1] or an ascending list of them; "
            f"got {subsample!r}"
        )
    return levels


def _values(params, u) -> np.ndarray:
    return np.array([float(to_value(u[k], p)) for k, p in enumerate(params)])


def _u_exact(v: float, p: Parameter) -> float:
    """The unconstrained value of v, without the nudge off the bounds that starts use."""
    if p.lo == -math.inf:
        return v
    if p.hi == math.inf:
        return math.sqrt((v - p.lo + 1) ** 2 - 1)
    return math.asin(min(max(2 * (v - p.lo) / (p.hi - p.lo) - 1, -1.0), 1.0))


def _with_values(scene, params, values):
    """`scene` with the given parameters set, concretely (NumPy)."""
    material, lights, light_model = records(scene, params, jnp.asarray(values, jnp.float64))
    to_np = lambda t: jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64), t)  # noqa: E731
    return scene.replace(
        material=to_np(material),
        lights=tuple(to_np(li) for li in lights),
        light_model=to_np(light_model),
    )


def _moved(u, moving, d, z) -> np.ndarray:
    out = np.array(u, np.float64)
    out[list(moving)] += d[list(moving)] * np.asarray(z, np.float64)
    return out


@eqx.filter_jit
def _costs(objective, u_rows, args):
    """The exact cost at each row of u (one forward evaluation each, in sequence)."""
    problem, d, smoothing = args

    def one(u):
        r = objective.residuals(jnp.zeros_like(d), (problem, u, d, smoothing))
        return jnp.sum(r * r)

    return jax.lax.map(one, u_rows)


def _search_cutoff(objective, k, p: Parameter, u, d, problem, cast, span=0.5, n=41, rounds=4):
    """The cutoff minimising the exact (step-edged) cost, by a nested grid search, as
    (u of the cutoff, the width of the plateau it sits in, in degrees).

    The cost is piecewise constant in the cutoff (it changes only as pixels or vertices
    cross the cone's edge), so the search keeps the middle of the best plateau; its width
    is the resolution the images give the cutoff.
    """
    value = float(to_value(u[k], p))
    for _ in range(rounds):
        grid = np.clip(value + np.linspace(-span, span, n), p.lo, p.hi)
        rows = np.tile(u, (n, 1))
        rows[:, k] = [_u_exact(c, p) for c in grid]
        cost = np.asarray(_costs(objective, cast(rows), (problem, cast(d), cast(0.0))))
        best = np.flatnonzero(cost <= cost.min() * (1 + 1e-12) + 1e-300)
        lo, hi = grid[max(best[0] - 1, 0)], grid[min(best[-1] + 1, n - 1)]
        value = float(0.5 * (grid[best[0]] + grid[best[-1]]))
        span = (hi - lo) / 2
    return _u_exact(value, p), float(hi - lo)


def _start(scene, p: Parameter) -> float:
    v = group_value(scene, p.group)
    return float(v if p.index is None else v[p.index])


class _ValueResiduals(eqx.Module):
    """The (linear-loss) residuals as a function of the free parameters' values."""

    scene: Scene = eqx.field(static=True)
    params: tuple[Parameter, ...] = eqx.field(static=True)

    def __call__(self, values, problem, smoothing):
        m, ls, lm = records(self.scene, list(self.params), values)
        return residuals(m, ls, lm, problem, spot_smoothing=smoothing)


@eqx.filter_jit
def _value_gram(at, values, problem, smoothing):
    """(JᵀJ and Jᵀr at `smoothing`, the exact edge's sum of squared residuals, their
    number)."""
    rs, J = jacobian(lambda v: at(v, problem, smoothing), values, jacobian_blocks(at.params))
    r = at(values, problem, jnp.zeros_like(smoothing))
    return J.T @ J, J.T @ rs, r @ r, r.size


@eqx.filter_jit
def _value_rss(at, values, problem):
    r = at(values, problem, None)
    return r @ r


def _best_colours(G, g, v, colours, params) -> np.ndarray:
    """v with the entries `colours` moved towards the minimum of the linear model (G = JᵀJ,
    g = Jᵀr at v, in values)."""
    c = np.asarray(colours)
    scale = np.sqrt(np.maximum(np.diag(G)[c], 1e-300))
    A = G[np.ix_(c, c)] / np.outer(scale, scale)
    step = -(np.linalg.pinv(A, rcond=1e-10, hermitian=True) @ (g[c] / scale)) / scale
    # Never onto a bound, where the transforms are flat and a solver could not leave:
    # at most three quarters of the way from the start to either end.
    out = np.array(v, np.float64)
    for i, s in zip(c, step):
        lo, hi = params[i].lo, params[i].hi
        out[i] = min(max(v[i] + s, v[i] - 0.75 * (v[i] - lo)), v[i] + 0.75 * (hi - v[i]))
    return out


def _gauge_warning(g, names, scene, params, held_now=True) -> str:
    members = ", ".join(names[i] for i in g.members)
    if len(g.members) == len(g.held):
        what = f"{members}: no effect on the images"
    else:
        k = len(g.members) - len(g.held)
        what = f"{members}: the images determine only {k} combination{'s' * (k > 1)} of these"
    if not held_now:
        return f"{what} (at the solution); their values are not measured"
    held = ", ".join(f"{names[i]} = {_start(scene, params[i]):g}" for i in g.held)
    return f"{what}; held at their scene values: {held}"


def write_json(path, data) -> None:
    """Write JSON atomically: a complete file or none."""
    write_atomically(Path(path), lambda tmp: tmp.write_text(json.dumps(data, indent=2) + "\n"))
