"""`HessianForm`: a least-squares solver from an optimistix descent and search, fed the
Gauss-Newton products of each trial point by its caller (see `fitters._solvers`).

Imported only to trace a solver's step (`LeastSquares.form`): a fit whose step program
is in the cache (`fitters._programs`) runs it without importing optimistix or lineax.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

__all__ = ["HessianForm", "hessian_form"]


@functools.cache
def hessian_form(name: str, rtol: float, atol: float) -> HessianForm:
    """The least-squares solver `name` ("lm", "dogleg", "gn") with the given tolerances.
    Built with concrete values even inside a trace (a step's is where it is first needed):
    a kept solver holding a tracer would leak it into every later trace."""
    with jax.ensure_compile_time_eval():
        return _hessian_form(name, rtol, atol)


def _hessian_form(name: str, rtol: float, atol: float) -> HessianForm:
    if name == "lm":
        return HessianForm(
            rtol,
            atol,
            optx.DampedNewtonDescent(lx.Cholesky()),
            optx.ClassicalTrustRegion(),
            # Damping λ = 1/100 of JᵀJ's unit diagonal at first (the fit scales J's columns
            # to unit norm), not optimistix's 1: 10 steps instead of 16 on spot_sphere.
            initial_step_size=100,
        )
    if name == "dogleg":
        return HessianForm(
            rtol, atol, optx.DoglegDescent(lx.Cholesky()), optx.ClassicalTrustRegion()
        )
    if name == "gn":
        descent = optx.NewtonDescent(linear_solver=lx.Cholesky())
        return HessianForm(rtol, atol, descent, optx.LearningRate(1.0))
    raise ValueError(f"not a least-squares solver: {name!r}")


def _small_change(rtol, atol, norm, y, y_diff, f, f_diff):
    """Both the step and the cost's change are within atol + rtol of their size (Cauchy
    termination, as optimistix's own least-squares solvers judge convergence)."""
    y_small = norm(jnp.abs(y_diff) / (atol + rtol * jnp.abs(y))) < 1
    f_small = jnp.abs(f_diff) / (atol + rtol * jnp.abs(f)) < 1
    return y_small & f_small


def _cond(pred, true_fun, false_fun, operand):
    """`jax.lax.cond` over pytrees holding non-array (static) parts, such as lineax
    operators' tags: only the arrays pass through the cond; the static parts, the same
    in both branches, are taken from the traced branch."""
    dynamic, static = eqx.partition(operand, eqx.is_array)
    static_out = []

    def branch(fun):
        def run(d):
            out, out_static = eqx.partition(fun(eqx.combine(d, static)), eqx.is_array)
            static_out.append(out_static)
            return out

        return run

    out = jax.lax.cond(pred, branch(true_fun), branch(false_fun), dynamic)
    return eqx.combine(out, static_out[0])


class _State(eqx.Module):
    first_step: jax.Array
    y: jax.Array  # the last accepted point
    y_eval: jax.Array  # the next trial
    search_state: eqx.Module
    f_info: optx.FunctionInfo.EvalGradHessian
    descent_state: eqx.Module
    terminate: jax.Array
    result: optx.RESULTS


def _info(f, grad, hessian):
    operator = lx.MatrixLinearOperator(hessian, lx.positive_semidefinite_tag)
    return optx.FunctionInfo.EvalGradHessian(f, grad, operator)


class HessianForm(eqx.Module):
    """A least-squares solver from an optimistix descent and search, fed the Gauss-Newton
    products (f, Jᵀr, JᵀJ) of each trial point by its caller.

    The caller evaluates one function at each trial point, the one that also gives the
    start's and the analysis' Gram matrices (so a fit compiles it once), and `advance`,
    compiled once per size, takes the step: the search accepts or rejects the trial by its
    cost, the descent proposes the next trial from the last accepted point's products.
    """

    rtol: float
    atol: float
    descent: optx.AbstractDescent
    search: optx.AbstractSearch
    norm: Callable = optx.max_norm
    initial_step_size: float | None = None

    def init(self, y) -> _State:
        """The state before the first trial, which is y itself."""
        n = y.shape[0]
        f_info = _info(jnp.zeros((), y.dtype), jnp.zeros_like(y), jnp.zeros((n, n), y.dtype))
        search_state = self.search.init(y, f_info)
        if self.initial_step_size is not None:
            size = jnp.asarray(self.initial_step_size, y.dtype)
            search_state = eqx.tree_at(lambda s: s.step_size, search_state, size)
        return _State(
            first_step=jnp.array(True),
            y=y,
            y_eval=y,
            search_state=search_state,
            f_info=f_info,
            descent_state=self.descent.init(y, f_info),
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
        )

    def advance(self, state: _State, f, grad, hessian) -> _State:
        """The step after the products (f, grad, hessian) at `state.y_eval`."""
        # The search reads only the trial's cost; the derivatives are the last accepted's.
        trial = _info(f, state.f_info.grad, state.f_info.hessian.matrix)
        step_size, accept, search_result, search_state = self.search.step(
            state.first_step, state.y, state.y_eval, state.f_info, trial, state.search_state
        )

        def accepted(descent_state):
            f_info = _info(f, grad, hessian)
            descent_state = self.descent.query(state.y_eval, f_info, descent_state)
            terminate = _small_change(
                self.rtol,
                self.atol,
                self.norm,
                state.y_eval,
                state.y_eval - state.y,
                f,
                f - state.f_info.f,
            )
            return state.y_eval, f_info, descent_state, terminate & ~state.first_step

        def rejected(descent_state):
            return state.y, state.f_info, descent_state, jnp.array(False)

        y, f_info, descent_state, terminate = _cond(accept, accepted, rejected, state.descent_state)
        y_descent, descent_result = self.descent.step(step_size, descent_state)
        # Also stop when the model promises less than rtol of the cost from the next step
        # (as MINPACK does): at the cost's rounding floor steps are only ever rejected, and
        # would be until the damping grew without bound.  (Relative only: an absolute
        # floor would stop noise-free fits short of the precision they can reach.)
        g, H = f_info.grad, f_info.hessian.matrix
        predicted = -(g @ y_descent + 0.5 * y_descent @ (H @ y_descent))
        terminate = terminate | (predicted <= self.rtol * f_info.f)
        result = optx.RESULTS.where(
            search_result == optx.RESULTS.successful, descent_result, search_result
        )
        return _State(
            first_step=jnp.array(False),
            y=y,
            y_eval=y + y_descent,
            search_state=search_state,
            f_info=f_info,
            descent_state=descent_state,
            terminate=terminate,
            result=result,
        )
