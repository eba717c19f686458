"""`fit`: recover the free parameters of a scene from its images.

An outline of named steps, each in the module named for it: the parameters (`_params`),
the residual problems (`_problem`), the start (`_start`), the solver's stages (`_solve`),
the analysis (`_analysis`) and the result (`_result`).  docs/fitting.md tells the method.
"""

from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from invlight import InvlightError, Scene, gbuffers, load_images, load_scene

from ._analysis import analyse, gram_blocks, information_criteria
from ._params import Parameter, all_groups, free_parameters, with_values
from ._problem import LOSSES, Residuals, in_precision, make_problem
from ._programs import warm_up
from ._quality import Assessment, assess_problem
from ._result import FitResult, Progress, Stats, Status
from ._solve import SPOT_SCHEDULE, Settings, Space, plan, prepare_steps, refine, solve
from ._solvers import MINIMISERS, SOLVERS
from ._start import start

__all__ = ["QUALITIES", "TOLERANCES", "fit"]

# (rtol, atol) by working precision: the defaults.
TOLERANCES = {"float64": (1e-10, 1e-14), "float32": (1e-6, 1e-9)}
# The user-facing speed/accuracy presets (each a row of the benchmark).
QUALITIES = {
    "fast": dict(dtype="float32", rtol=1e-4, atol=1e-7, subsample=(0.0625, 0.25)),
    "balanced": dict(dtype="float32"),
    "accurate": dict(dtype="float64"),
}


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
    callback=None,
    gbufs=None,
    hold=(),
) -> FitResult:
    """Fit the free parameters of `scene` (a Scene or a path to scene.json) to `images`
    (linear float (H, W, 3) arrays, one per view; read from the scene's files if None).

    `free` overrides the scene's free list; "auto" frees every parameter the images
    determine.  `solver` is one of SOLVERS; `dtype` "float32" or "float64" is the working
    precision (the analysis is always float64).  `subsample` is a fraction of the covered
    pixels, or an ascending coarse-to-fine schedule of them.  `hold` names single scalars
    of the free groups to keep at their scene values (e.g. "lights.0.attenuation[2]").
    `callback(Progress)` is called after each solver step.  Bad input raises
    InvlightError.
    """
    t0 = time.perf_counter()
    scene = scene if isinstance(scene, Scene) else load_scene(scene)
    images = load_images(scene) if images is None else images
    settings = _settings(
        solver, dtype, max_steps, rtol, atol, loss, loss_scale, learning_rate, subsample
    )
    auto = free == "auto" or free == ["auto"]
    groups = all_groups(scene) if auto else list(scene.free if free is None else free)
    if not groups:
        raise InvlightError("free: no parameter is free; name some with --free or in scene.json")
    params = free_parameters(scene, groups, hold)
    if not params:
        raise InvlightError("free: every free parameter is held; nothing to fit")
    with jax.enable_x64(True):  # the start and the analysis are float64
        gbufs = gbuffers(scene) if gbufs is None else gbufs
        whole = make_problem(scene, images, gbufs, mode=mode, dtype=jnp.float64, weights=weights)

        @functools.cache
        def problem(f, dtype):
            """The problem on a fraction f of the pixels (`whole` is all of them).  The
            float64 problems the fit needs anyway (the start's level, the whole one) are
            converted to another precision rather than built again (`make_problem` would
            build them in float64 and convert too); other levels are not kept in float64."""
            if dtype != jnp.float64 and f in (1, settings.levels[0]):
                return in_precision(problem(f, jnp.float64), dtype)
            if f == 1 and dtype == jnp.float64:
                return whole
            return make_problem(
                scene, images, gbufs, mode=mode, dtype=dtype, weights=weights, subsample=f
            )

        residuals = Residuals(scene, tuple(params))
        spot = any(p.field == "spot_cutoff" for p in params)
        linear = settings.loss == "linear"  # (then the solve's residuals are the analysis')
        solving = (
            residuals
            if linear
            else Residuals(scene, tuple(params), settings.loss, settings.loss_scale)
        )
        first = problem(settings.levels[0], jnp.float64)
        levels = [problem(f, settings.jdtype) for f in settings.levels]
        warm_up()  # (here: its import overlaps the programs, not the reading of the inputs)
        _prepare(settings, residuals, solving, [first, whole], levels)
        begin = start(scene, params, residuals, first)
        if not begin.active:
            raise InvlightError("free: the images determine none of the free parameters")
        space = Space(solving, np.array([p.get(scene) for p in params]), begin.active)
        solution = solve(
            settings,
            space,
            plan(settings, space),
            begin.u[list(begin.active)],
            begin.d,
            levels,
            _reporter(callback, t0),
        )
        u = solution.u
        if linear and settings.jdtype != jnp.float64:
            u = refine(settings, space, u, whole)
        values = space.values_at(u)
        resolution = np.zeros(len(params))
        resolution[list(begin.active)] = solution.resolution
        analysis = analyse(
            residuals,
            values,
            whole,
            begin.active,
            SPOT_SCHEDULE[-2] if spot else 0.0,
            resolution,
            [p.name for p in params],
        )
        quality = assess_problem(scene, whole, analysis.residuals, len(begin.active))
        return _result(
            quality,
            scene,
            params,
            values,
            begin,
            solution,
            analysis,
            settings,
            mode or scene.shading,
            groups,
            t0,
        )


def _prepare(settings: Settings, residuals, solving, analysed, solved) -> None:
    """Trace a fit's programs now and compile them side by side on worker threads (most
    of a first fit's wait): the products of the start and the analysis (float64; at hand
    for an interrupted fit), the solver's steps for every free scalar moving (the usual
    plan) and the solve's products."""
    n = len(residuals.params)
    for problem in analysed:
        gram_blocks.prepare(residuals, np.zeros(n), problem, np.zeros(()))
    if settings.solver in MINIMISERS:  # (their steps are optimistix's, of the cost)
        return
    prepare_steps(settings, Space(solving, np.zeros(n), tuple(range(n))))
    dtype = settings.jdtype
    for problem in solved:
        gram_blocks.prepare(solving, np.zeros(n, dtype), problem, np.zeros((), dtype))


def _settings(
    solver, dtype, max_steps, rtol, atol, loss, loss_scale, learning_rate, subsample
) -> Settings:
    """The solve's settings, checked; tolerances default by precision (TOLERANCES)."""
    if solver not in SOLVERS:
        raise InvlightError(
            f"solver: unknown solver {solver!r}; expected one of {', '.join(SOLVERS)}"
        )
    if dtype not in TOLERANCES:
        raise InvlightError(f"dtype: must be float32 or float64; got {dtype!r}")
    if loss not in LOSSES:
        raise InvlightError(f"loss: must be one of {', '.join(LOSSES)}; got {loss!r}")
    default_rtol, default_atol = TOLERANCES[dtype]
    return Settings(
        solver,
        dtype,
        default_rtol if rtol is None else rtol,
        default_atol if atol is None else atol,
        max_steps,
        loss,
        loss_scale,
        learning_rate,
        _levels(subsample),
    )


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


def _reporter(callback, t0):
    """`report(stage, step, cost, size)` for the solve, calling `callback(Progress)`."""
    if callback is None:
        return lambda *_: None
    return lambda stage, step, cost, size: callback(
        Progress(stage, step, cost, size, time.perf_counter() - t0)
    )


def _result(
    quality: Assessment,
    scene,
    params: list[Parameter],
    values,
    begin,
    solution,
    analysis,
    settings,
    mode,
    groups,
    t0,
) -> FitResult:
    undetermined = begin.undetermined | analysis.undetermined
    table = [
        {
            "name": p.name,
            "value": float(values[k]),
            "start": p.get(scene),
            "stderr": (
                None
                if k in undetermined or not np.isfinite(analysis.stderr[k])
                else float(analysis.stderr[k])
            ),
            "identifiable": k not in undetermined,
            "held": k in begin.held,
        }
        for k, p in enumerate(params)
    ]
    n, rss, m = len(begin.active), analysis.rss, analysis.m
    aic, bic = information_criteria(rss, m, n)
    stats = Stats(
        status=solution.status,
        solver=settings.solver,
        dtype=settings.dtype,
        steps=solution.steps,
        seconds=time.perf_counter() - t0,
        rmse=float(np.sqrt(rss / max(m, 1))),
        chi2=rss,
        reduced_chi2=analysis.reduced_chi2,
        n_residuals=m,
        n_free=n,
        aic=aic,
        bic=bic,
        loss=settings.loss,
        subsample=settings.levels[0] if len(settings.levels) == 1 else list(settings.levels),
        solve_seconds=solution.seconds,
        step_seconds=float(np.median(solution.step_seconds)) if solution.step_seconds else None,
        mode=mode,
        free=list(groups),
        views=quality.views,
        fit_quality=quality.fit_quality,
    )
    warnings = list(begin.warnings) + list(analysis.warnings) + list(quality.warnings)
    if solution.status is not Status.converged:
        warnings.append(
            f"the solver stopped before converging ({solution.status.name}) after "
            f"{solution.steps} steps"
        )
    return FitResult(
        with_values(scene, params, values),
        table,
        stats,
        warnings,
        analysis.correlation,
        list(solution.costs),
    )
