"""The peers, on the fit's own residual (`fitters.Residuals`) and start point, in the same
unconstrained coordinates u the fit solves in (each `fitters.Parameter`'s transform:
value = p.to_value(u), u0 = p.to_unconstrained(start value)):

- scipy.optimize.least_squares(method="trf", x_scale="jac"), with its default 2-point
  finite-difference Jacobian, or with jac = a jitted jax.jacfwd;
- optax Adam on 0.5 mean(r^2), one jitted lax.scan of `steps` steps (every iterate kept).

Each `*_solver` returns a zero-argument function (what is timed) whose result is an
`Outcome`.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .cases import Case, problem


def _residual_u(model, u, prob):
    values = jnp.stack([p.to_value(u[k]) for k, p in enumerate(model.params)])
    return model(values, prob)


residual_u = eqx.filter_jit(_residual_u)
jacobian_u = eqx.filter_jit(jax.jacfwd(_residual_u, argnums=1))


def start_u(case: Case) -> np.ndarray:
    return np.array([p.to_unconstrained(p.get(case.scene)) for p in case.params])


def values_of(case: Case, u) -> np.ndarray:
    """Parameter values at u, (n,) or a batch (..., n)."""
    u = np.asarray(u, np.float64)
    return np.stack([p.to_value(u[..., k]) for k, p in enumerate(case.params)], axis=-1)


def rmse(case: Case, u) -> float:
    """Of the float64 residual over every covered pixel, at u."""
    model, prob = problem(case)
    r = np.asarray(residual_u(model, jnp.asarray(u, jnp.float64), prob))
    return float(np.sqrt(np.mean(r * r)))


@dataclasses.dataclass
class Outcome:
    u: np.ndarray  # the final point
    steps: int
    status: str
    jacobians: int | None = None
    rmse: float | None = None
    n_residuals: int | None = None
    path: np.ndarray | None = None  # every iterate (Adam)


def trf_solver(case: Case, *, jac="2-point", tol=None, x_scale="jac"):
    """scipy's least_squares(method="trf"); jac "2-point" or "jax".  steps = nfev."""
    from scipy.optimize import least_squares

    model, prob = problem(case)
    u0 = start_u(case)

    def fun(u):
        return np.asarray(residual_u(model, jnp.asarray(u), prob))

    def jacobian(u):
        return np.asarray(jacobian_u(model, jnp.asarray(u), prob))

    options = {} if tol is None else dict(ftol=tol, xtol=tol, gtol=tol)
    J = "2-point" if jac == "2-point" else jacobian

    def once() -> Outcome:
        res = least_squares(fun, u0, jac=J, method="trf", x_scale=x_scale, **options)
        return Outcome(
            u=res.x,
            steps=int(res.nfev),
            jacobians=int(res.njev),
            status="converged" if res.status > 0 else f"status {res.status}",
            rmse=float(np.sqrt(np.mean(res.fun**2))),
            n_residuals=int(res.fun.size),
        )

    return once


@eqx.filter_jit
def _adam(model, u0, prob, rate, steps: int):
    import optax

    opt = optax.adam(rate)

    def loss(u):
        return 0.5 * jnp.mean(_residual_u(model, u, prob) ** 2)

    def body(carry, _):
        u, state = carry
        with jax.numpy_dtype_promotion("standard"):  # optax mixes its int32 count in
            update, state = opt.update(jax.grad(loss)(u), state, u)
            u = optax.apply_updates(u, update)
        return (u, state), u

    with jax.numpy_dtype_promotion("standard"):
        state = opt.init(u0)
    _, path = jax.lax.scan(body, (u0, state), None, length=steps)
    return path


def adam_solver(case: Case, *, rate, steps, dtype="float64"):
    """`steps` optax Adam steps; the rate is an argument (one compile serves a sweep)."""
    model, prob = problem(case, dtype)
    u0 = jnp.asarray(start_u(case), dtype)
    r = jnp.asarray(rate, dtype)

    def once() -> Outcome:
        path = np.asarray(_adam(model, u0, prob, r, steps))
        return Outcome(u=path[-1], steps=steps, status="max_steps", path=path)

    return once
