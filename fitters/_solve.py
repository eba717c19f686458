"""The solve: the solver's stages from the start to the fitted point.

The solver works in z, where each active scalar's unconstrained value is u = u0 + d z and
d (from the start) gives every column of the starting Jacobian unit norm: the solver sees
parameters of one size.  It runs as a Python loop of compiled steps, so that it reports
progress and stops cleanly on Ctrl-C with the best point so far.

The least-squares solvers (`LeastSquares`) get each trial point's Gauss-Newton products
from `value_gram`, the one compiled function of the residuals' Jacobian in the
parameters' own values that the start and the analysis use too; the chain rule to z
(dv/du d, a diagonal) is applied on the host.  The minimisers (BFGS, Adam) run as
optimistix steps of the cost in z.

Stages: with no free spot cutoff, one solve per pixel level (coarse to fine).  A free
cutoff, whose derivative is zero almost everywhere, is fitted by annealing: the cone's
edge is a sigmoid whose width shrinks over stages (`SPOT_SCHEDULE`, degrees); then, on
GL's exact edge, a 1-D search places each cutoff and the rest is refitted with the
cutoffs held, twice.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from invlight.pytree import Record, field, filter_jit, is_array

from ._analysis import value_gram
from ._params import Parameter, records
from ._problem import Residuals, residuals, sum_of_squares
from ._programs import program
from ._result import Status
from ._solvers import LeastSquares, make_solver

__all__ = [
    "SPOT_SCHEDULE",
    "Settings",
    "Solution",
    "Space",
    "plan",
    "prepare_steps",
    "solve",
]

SPOT_SCHEDULE = (4.0, 1.0, 0.25, 0.0625, 0.0)
ANNEAL_STEPS = 25  # at most, per annealing stage
ANNEAL_TOLERANCES = (1e-4, 1e-8)  # each annealing stage only brings the next one close
STALL = 10  # steps without progress that end a trust-region solve
SETTLED = 100  # an improving step that moves no value by more than SETTLED * rtol ends it
CUTOFF_ROUNDS = 2  # search every cutoff, then refit the rest; this many times
BOUND_RESTARTS = 3  # at most, per stage: off a bound the cost falls away from (held_by_bounds)


@dataclasses.dataclass(frozen=True)
class Settings:
    """How to solve: the fit's options, checked."""

    solver: str
    dtype: str
    rtol: float
    atol: float
    max_steps: int
    loss: str
    loss_scale: float
    learning_rate: float
    levels: tuple[float, ...]  # pixel fractions, coarse to fine

    @property
    def jdtype(self):
        return jnp.float64 if self.dtype == "float64" else jnp.float32


@dataclasses.dataclass(frozen=True)
class Space:
    """The free scalars and which of them the solver moves.

    `params` are every free scalar, `values` their values (the held ones keep theirs);
    the solver's unknowns are the unconstrained values u of `params[active]`."""

    residuals: Residuals  # of every free scalar's value, with the fit's loss
    values: np.ndarray
    active: tuple[int, ...]

    @property
    def params(self) -> tuple[Parameter, ...]:
        return self.residuals.params

    @property
    def sub(self) -> tuple[Parameter, ...]:
        return tuple(self.params[i] for i in self.active)

    def values_at(self, u) -> np.ndarray:
        """Every free scalar's value with the active ones at unconstrained u."""
        v = np.array(self.values, np.float64)
        v[list(self.active)] = values_of(self.sub, u)
        return v

    def dvalue_du(self, u) -> np.ndarray:
        return np.array([p.dvalue_du(u[k]) for k, p in enumerate(self.sub)])

    def products_in(self, G, g, u, moving, d) -> tuple[np.ndarray, np.ndarray]:
        """The Gauss-Newton Hessian and gradient in z, from `value_gram`'s JᵀJ and Jᵀr in
        the values, at the active scalars' u: v = v(u), u = u0 + d z over the `moving`
        ones (indices into `active`), so J_z = J_v diag(dv/du d)."""
        scale = (self.dvalue_du(u) * d)[moving]
        rows = np.asarray(self.active)[moving]
        hessian = np.asarray(G, np.float64)[np.ix_(rows, rows)] * np.outer(scale, scale)
        return hessian, scale * np.asarray(g, np.float64)[rows]


@dataclasses.dataclass(frozen=True)
class Run:
    """A stage: the solver run from the current point, moving the active scalars
    `moving` (indices into `Space.active`)."""

    solver: object
    moving: tuple[int, ...]
    smoothed: bool  # whether the cone's edge is smoothed (by `width`)
    width: float  # the cone edge's smoothing, degrees (0: GL's exact edge)
    name: str
    level: int  # which pixel level's problem
    limit: float = math.inf  # steps at most


@dataclasses.dataclass(frozen=True)
class Search:
    """A stage: the grid search of active scalar k (a cutoff) on GL's exact edge."""

    k: int


@dataclasses.dataclass(frozen=True)
class Solution:
    u: np.ndarray  # the active scalars' unconstrained values at the end
    status: Status
    costs: tuple[float, ...]  # after each step
    step_seconds: tuple[float, ...]
    seconds: float  # in the solver's steps
    resolution: np.ndarray | None  # per active scalar: a searched cutoff's plateau width

    @property
    def steps(self) -> int:
        return len(self.costs)


def values_of(params, u) -> np.ndarray:
    """The parameters' values at unconstrained u, float64."""
    return np.array([float(p.to_value(u[k])) for k, p in enumerate(params)])


def plan(settings: Settings, space: Space) -> list[Run | Search]:
    """The stages that take the start to the fitted point, in order."""
    everything = tuple(range(len(space.active)))
    solver = make_solver(settings.solver, settings.rtol, settings.atol, settings.learning_rate)
    cutoffs = [k for k, p in enumerate(space.sub) if p.field == "spot_cutoff"]
    if not cutoffs:
        many = len(settings.levels) > 1
        return [
            Run(solver, everything, False, 0.0, f"{f:.4g} of the pixels" * many, i)
            for i, f in enumerate(settings.levels)
        ]
    coarse = make_solver(settings.solver, *ANNEAL_TOLERANCES, settings.learning_rate)
    stages: list[Run | Search] = [
        Run(coarse, everything, True, width, f"edge {width:g} deg", 0, ANNEAL_STEPS)
        for width in SPOT_SCHEDULE[:-1]
    ]
    rest = tuple(k for k in everything if k not in cutoffs)
    for _ in range(CUTOFF_ROUNDS):
        stages += [Search(k) for k in cutoffs]
        if rest:
            stages.append(Run(solver, rest, True, 0.0, "exact edge", len(settings.levels) - 1))
    return stages


def solve(settings: Settings, space: Space, stages, u, d, problems, report) -> Solution:
    """Run `stages` from unconstrained u (the active scalars) with scales d, on
    `problems` (one per pixel level).  `report(stage, step, cost, size)` after each step
    (step counted over all stages)."""
    u = np.array(u, np.float64)
    costs, times, seconds = [], [], 0.0
    status = Status.max_steps
    resolution = np.zeros(len(u))
    for stage in stages:
        if isinstance(stage, Search):
            try:
                u[stage.k], resolution[stage.k] = search_cutoff(
                    space, stage.k, u, problems[-1], settings.jdtype
                )
            except KeyboardInterrupt:
                status = Status.interrupted
                break
            continue
        for _ in range(1 + BOUND_RESTARTS):
            limit = int(min(stage.limit, settings.max_steps - len(costs)))
            run = run_stage(
                settings, space, stage, u, d, problems[stage.level], limit, report, len(costs)
            )
            u, status = run.u, run.status
            costs += run.costs
            times += run.step_seconds
            seconds += run.seconds
            if status is not Status.converged or not isinstance(stage.solver, LeastSquares):
                break
            stuck = held_by_bounds(space, stage, u, problems[stage.level], settings.jdtype)
            if not stuck:
                break
            # Off the bound (where the transform is flat and the solver cannot leave),
            # as a start is, and on from there.
            u = np.array(u)
            for k in stuck:
                p = space.sub[k]
                u[k] = p.to_unconstrained(p.to_value(u[k]))
        if status is Status.interrupted:
            break
    return Solution(u, status, tuple(costs), tuple(times), seconds, resolution)


def held_by_bounds(space: Space, stage: Run, u, problem, dtype) -> list[int]:
    """The moving scalars that sit on a bound of their range although the cost falls
    into it (the value-space gradient points inside): a transform is flat at its bounds,
    so a solve that reaches one cannot leave it by itself."""
    at_bound = {k: side for k in stage.moving if (side := space.sub[k].at_bound(u[k])) is not None}
    if not at_bound:
        return []
    values = np.asarray(space.values_at(u), dtype)
    smoothing = np.asarray(stage.width if stage.smoothed else 0.0, dtype)
    _, g, _ = value_gram(space.residuals, values, problem, smoothing)
    g = np.asarray(g, np.float64)[np.asarray(space.active)]
    # d cost / d value < 0 at the lower bound: the cost falls inside; > 0 at the upper.
    return [k for k, side in at_bound.items() if (g[k] < 0 if side < 0 else g[k] > 0)]


def run_stage(
    settings: Settings, space: Space, stage: Run, u, d, problem, limit, report, before=0
) -> Solution:
    """One solver run from u: a Solution of this stage alone (no resolution)."""
    moving = list(stage.moving)
    steps = _least_squares_steps if isinstance(stage.solver, LeastSquares) else _minimiser_steps
    costs, times = [], []
    status = Status.max_steps
    at = u  # where the stage is now
    # The best point of the stage, and whether it has settled: an improving step that
    # moves no value by more than SETTLED * rtol of itself ends the solve (in z it may
    # still move far: near a range end the transforms are flat, and there the solve would
    # creep on for hundreds of steps).
    best_cost, best_u, best_values = math.inf, u, None
    # A trust-region solve that has not lowered its lowest cost by rtol in STALL steps is
    # at the cost's rounding floor (where a parameter at a range end, whose transform is
    # flat, can wander without changing anything): it has converged.
    lowest, since = math.inf, 0
    t0 = time.perf_counter()
    try:
        for z, cost, size, done, ok, seconds in steps(settings, space, stage, u, d, problem, limit):
            costs.append(cost)
            times.append(seconds)
            at = _moved(u, moving, d, z)
            settled = False
            if cost < best_cost:
                values = values_of(space.sub, at)
                if best_values is not None:
                    settled = _settled(best_values, values, SETTLED * settings.rtol)
                best_cost, best_u, best_values = cost, at, values
            report(stage.name, before + len(costs), cost, size)
            if done:
                status = Status.converged if ok else Status.failed
                break
            if settled and len(costs) > 1:
                status = Status.converged
                break
            since = 0 if cost < lowest * (1 - stage.solver.rtol) else since + 1
            lowest = min(lowest, cost)
            if isinstance(stage.solver, LeastSquares) and since >= STALL:
                status = Status.converged
                break
    except KeyboardInterrupt:
        at, status = best_u, Status.interrupted
    seconds = time.perf_counter() - t0
    return Solution(at, status, tuple(costs), tuple(times), seconds, None)


def refine(settings: Settings, space: Space, u, problem) -> np.ndarray:
    """A float32 solve's end u, moved by one float64 Gauss-Newton step on `problem` (every
    pixel, float64: the analysis') where that step would move some value by more than
    rtol of itself, and kept if it lowers the float64 cost.  float32's resolution of the
    cost can stop a solve short of what its float64 products resolve: under k2 = 50, k0
    and k1 ended 1.2e-3 and 2.6e-3 off on an AVX-512 machine, their standard errors
    4e-5 (on an AVX2 one the same solve ended within 1e-3).  On GL's exact edge, the
    cutoffs (found by their search) held; the linear loss only (the products are its).
    The analysis asks for the same two products (`value_gram` keeps them): at most one
    evaluation more than without it, and none where the solve had settled."""
    moving = [k for k, p in enumerate(space.sub) if p.field != "spot_cutoff"]
    if not moving:
        return u
    edge = np.asarray(0.0)
    here = space.values_at(u)
    G, g, r = value_gram(space.residuals, here, problem, edge)
    unit = np.ones(len(u))  # (z = u - u0)
    hessian, grad = space.products_in(G, g, u, moving, unit)
    moved = _moved(u, moving, unit, np.linalg.lstsq(hessian, -grad, rcond=None)[0])
    there = space.values_at(moved)
    if _settled(here, there, settings.rtol) or not np.all(np.isfinite(there)):
        return u
    _, _, r_there = value_gram(space.residuals, there, problem, edge)
    return moved if sum_of_squares(r_there) < sum_of_squares(r) else u


def _settled(before, after, rtol: float) -> bool:
    """Whether a move from values `before` to `after` changes none by more than rtol of
    itself (of 1e-3 for values near 0)."""
    tol = rtol * np.maximum(np.abs(before), 1e-3)
    return bool(np.all(np.abs(after - before) <= tol))


def _moved(u, moving, d, z) -> np.ndarray:
    out = np.array(u, np.float64)
    out[moving] += d[moving] * np.asarray(z, np.float64)
    return out


# --- the least-squares solvers: products from value_gram, steps from LeastSquares --------


@program
def _first_state(solver: LeastSquares, y):
    """The solver's state before its first trial, which is y itself: `_flat`.  Only its
    shapes are read (`Program.output_shapes`, nothing compiled): `_advance` starts from it
    itself."""
    return _flat(solver.form().init(y), y.dtype)


@program(small=True)
def _advance(solver: LeastSquares, state, f, grad, hessian, fresh):
    """The step after the products (f, grad, hessian) at the trial point of `state` (the
    arrays of a state, as `_advance` gives them), or, where `fresh`, of the state before
    the first trial z = 0 (`state` then only has its shapes): `_flat`."""
    import equinox as eqx  # (tracing only, as optimistix)

    form = solver.form()
    first = _cast_floats(form.init(jnp.zeros_like(grad)), grad.dtype)  # (as `_flat` gives it)
    dynamic, static = eqx.partition(first, eqx.is_array)
    given = jax.tree.unflatten(jax.tree.structure(dynamic), state)
    dynamic = jax.tree.map(lambda a, b: jnp.where(fresh, a, b), dynamic, given)
    state = eqx.combine(dynamic, static)
    return _flat(form.advance(state, f, grad, hessian), grad.dtype)


def _flat(state, dtype):
    """(the arrays of optimistix's `state`, and what the host reads of it: (the accepted
    point y, the next trial, the accepted cost, whether to stop, whether optimistix's
    result is success)).  The host holds a state as its arrays alone, so that a fit whose
    programs are kept runs its steps without importing optimistix."""
    import equinox as eqx  # (tracing only)
    import optimistix as optx

    state = _cast_floats(state, dtype)
    read = state.y, state.y_eval, state.f_info.f, state.terminate
    ok = state.result == optx.RESULTS.successful
    return jax.tree.leaves(eqx.filter(state, eqx.is_array)), (*read, ok)


def prepare_steps(settings: Settings, space: Space) -> None:
    """Trace the least-squares stages' steps for `space` now and compile them on a worker
    thread: a first fit compiles them while its products compile (`Program.prepare`)."""
    dtype = settings.jdtype
    for stage in plan(settings, space):
        if isinstance(stage, Run) and isinstance(stage.solver, LeastSquares):
            n = len(stage.moving)
            zeros = np.zeros((), dtype), np.zeros(n, dtype), np.zeros((n, n), dtype)
            blank = _blank_state(stage.solver, n, dtype)
            _advance.prepare(stage.solver, blank, *zeros, np.asarray(True))


def _blank_state(solver: LeastSquares, n: int, dtype) -> list[np.ndarray]:
    """Zero arrays of the shapes of `solver`'s state for n unknowns: what `_advance` takes
    with `fresh`."""
    shapes, _ = _first_state.output_shapes(solver, np.zeros(n, dtype))
    return [np.zeros(x.shape, x.dtype) for x in shapes]


def _least_squares_steps(settings, space: Space, stage: Run, u, d, problem, limit):
    """Up to `limit` steps of a LeastSquares solver from z = 0, yielding after each (z, the
    accepted point's cost, the largest change of z, done, whether optimistix's result is
    success, seconds)."""
    moving = list(stage.moving)
    dtype = settings.jdtype
    smoothing = np.asarray(stage.width if stage.smoothed else 0.0, dtype)
    state, fresh = _blank_state(stage.solver, len(moving), dtype), np.asarray(True)
    y_eval = z = np.zeros(len(moving))
    for _ in range(limit):
        t0 = time.perf_counter()
        trial = np.asarray(y_eval, np.float64)
        at = _moved(u, moving, d, trial)
        here = space.values_at(at)
        G, g, r = value_gram(space.residuals, np.asarray(here, dtype), problem, smoothing)
        hessian, grad = space.products_in(G, g, at, moving, d)
        cast = lambda x: np.asarray(x, dtype)  # noqa: E731
        f = 0.5 * sum_of_squares(r)
        state, (y, y_eval, cost, done, ok) = _advance(
            stage.solver, state, cast(f), cast(grad), cast(hessian), fresh
        )
        fresh = np.asarray(False)
        cost = float(cost)  # (waits for the step)
        z_new = np.asarray(y, np.float64)
        done, ok = bool(done), bool(ok)
        if not done and np.array_equal(z_new, trial):
            # The trial point is accepted; where the Gauss-Newton step from it would move
            # no value by more than rtol of itself, it is the solution: the step that
            # would only confirm it is not taken.
            step = np.linalg.lstsq(hessian, -grad, rcond=None)[0]
            past = _moved(u, moving, d, trial + step)
            done = ok = _settled(here, space.values_at(past), settings.rtol)
        seconds = time.perf_counter() - t0
        size = float(np.max(np.abs(z_new - z))) if len(z) else 0.0
        z = z_new
        yield z, cost, size, done, ok, seconds


# --- the minimisers (BFGS, Adam): optimistix steps of the cost in z -----------------------


class Objective(Record):
    """z -> half the sum of squared residuals, for the minimisers."""

    scene: object = field(static=True)
    params: tuple[Parameter, ...] = field(static=True)  # the active scalars
    loss: str = field(static=True)
    loss_scale: float = field(static=True)
    spot: bool = field(static=True)  # whether to pass the annealed spot smoothing
    # Which entries of u the solver moves; the others stay at u0, which is an argument, so
    # held values (a searched cutoff) change without recompiling.
    moving: tuple[int, ...] = field(static=True)

    def values(self, z, u0, d):
        """The parameters' values, one scalar each, from z (an array or a sequence)."""
        u = [u0[k] for k in range(len(self.params))]
        for j, k in enumerate(self.moving):
            u[k] = u[k] + d[j] * z[j]
        return [p.to_value(u[k]) for k, p in enumerate(self.params)]

    def __call__(self, z, args):
        problem, u0, d, smoothing = args
        m, ls, lm = records(self.scene, list(self.params), self.values(z, u0, d))
        r = residuals(
            m,
            ls,
            lm,
            problem,
            spot_smoothing=smoothing if self.spot else None,
            loss=self.loss,
            loss_scale=self.loss_scale,
        )
        return 0.5 * jnp.sum(r * r), None


def _minimiser_steps(settings, space: Space, stage: Run, u, d, problem, limit):
    """As `_least_squares_steps`, for an optimistix minimiser of the cost in z."""
    res = space.residuals  # (the held scalars keep their scene values: constants here)
    objective = Objective(
        res.scene, space.sub, res.loss, res.loss_scale, stage.smoothed, stage.moving
    )
    cast = lambda x: jnp.asarray(x, settings.jdtype)  # noqa: E731
    moving = list(stage.moving)
    args = (problem, cast(u), cast(d[moving]), cast(stage.width))
    yield from _optimistix_steps(stage.solver, objective, cast(np.zeros(len(moving))), args, limit)


def _cast_floats(tree, dtype):
    def cast(x):
        if is_array(x) and jnp.issubdtype(x.dtype, jnp.inexact) and x.dtype != dtype:
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


@filter_jit
def _step(solver, objective, z, state, args):
    """One minimiser step; compiled once per (solver, objective, shapes)."""
    import optimistix as optx

    options, tags = {}, frozenset()
    z, state, _ = solver.step(objective, z, args, options, state, tags)
    state = _cast_floats(state, z.dtype)
    done, result = solver.terminate(objective, z, args, options, state, tags)
    ok = result == optx.RESULTS.successful
    return z, state, done, ok, state.f_info.f if hasattr(state, "f_info") else state.f


# By solver, objective and shapes: the cost's shape and the static parts of the
# minimiser's state.  Bounded: the oldest entries go first.
_STATIC: collections.OrderedDict = collections.OrderedDict()
_STATIC_SIZE = 64


def _optimistix_init(solver, objective, z0, args):
    """The minimiser's first state.  A new state carries a new linearisation jaxpr, which
    jit compares by identity: the first one's static parts are reused, so that later
    stages and fits hit the compiled step."""
    import equinox as eqx  # (as optimistix: the minimisers trace their steps)

    options, tags = {}, frozenset()
    leaves, treedef = jax.tree_util.tree_flatten((z0, args))
    key = (
        solver,
        objective,
        treedef,
        tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves),
    )
    f_struct, static = _STATIC.get(key, (None, None))
    if f_struct is None:
        f_struct = jax.eval_shape(lambda: objective(z0, args)[0])
    state = solver.init(objective, z0, args, options, f_struct, None, tags)
    # optimistix makes some scalars of its state in the default float type; with x64 on
    # they would turn a float32 solve into a mixed one.
    state = _cast_floats(state, z0.dtype)
    if static is None:
        static = eqx.filter(state, eqx.is_array, inverse=True)
        _STATIC[key] = (f_struct, static)
        while len(_STATIC) > _STATIC_SIZE:
            _STATIC.popitem(last=False)
    _STATIC.move_to_end(key)
    return eqx.combine(eqx.filter(state, eqx.is_array), static)


def _optimistix_steps(solver, objective, z0, args, limit):
    import optimistix as optx

    state = _optimistix_init(solver, objective, z0, args)
    # optax's Adam raises a float to its int32 step count, which strict promotion refuses.
    if isinstance(solver, optx.OptaxMinimiser):
        promotion = jax.numpy_dtype_promotion("standard")
    else:
        promotion = contextlib.nullcontext()
    z = z0
    for _ in range(limit):
        t0 = time.perf_counter()
        with promotion:
            z_new, state, done, ok, cost = _step(solver, objective, z, state, args)
        cost = float(cost)  # (waits for the step)
        seconds = time.perf_counter() - t0
        size = float(np.max(np.abs(np.asarray(z_new) - np.asarray(z))))
        z = z_new
        yield z, cost, size, bool(done), bool(ok), seconds


# --- the cutoff's search ------------------------------------------------------------------


@program
def _costs(residuals, value_rows, problem):
    """The exact cost at each row of values (one forward evaluation each, in sequence): a
    kept program, as the products are (a repeat fit traces nothing)."""

    def one(v):
        r = residuals(v, problem, None)
        return jnp.sum(r * r)

    return jax.lax.map(one, value_rows)


def search_cutoff(space: Space, k, u, problem, dtype, span=0.5, n=41, rounds=4):
    """The cutoff (active scalar k) minimising the exact (step-edged) cost, by a nested
    grid search, as (its unconstrained value, the width of the plateau it sits in, in
    degrees).

    The cost is piecewise constant in the cutoff (it changes only as pixels or vertices
    cross the cone's edge), so the search keeps the middle of the best plateau; its width
    is the resolution the images give the cutoff.
    """
    p = space.sub[k]
    value = float(p.to_value(u[k]))
    for _ in range(rounds):
        grid = np.clip(value + np.linspace(-span, span, n), p.lo, p.hi)
        rows = np.tile(u, (n, 1))
        rows[:, k] = [p.to_unconstrained(c, nudge=False) for c in grid]
        values = np.stack([space.values_at(row) for row in rows])
        cost = np.asarray(_costs(space.residuals, np.asarray(values, dtype), problem))
        best = np.flatnonzero(cost <= cost.min() * (1 + 1e-12) + 1e-300)
        lo, hi = grid[max(best[0] - 1, 0)], grid[min(best[-1] + 1, n - 1)]
        value = float(0.5 * (grid[best[0]] + grid[best[-1]]))
        span = (hi - lo) / 2
    return p.to_unconstrained(value, nudge=False), float(hi - lo)
