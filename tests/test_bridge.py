"""Tests for ssao_torch.fit.bridge: torch residual → JAX custom_jvp → optimistix solvers.

The ``numerics`` tests (solver results and comparisons of solver paths) are re-run by CI under
each ``ATEN_CPU_CAPABILITY``.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

jax = pytest.importorskip("jax")
optx = pytest.importorskip("optimistix")

import jax.numpy as jnp  # noqa: E402

from ssao_torch.fit.bridge import (  # noqa: E402
    LM_DAMPINGS,
    HESSIAN_INITS,
    LM_DAMPING_TAU,
    METHODS,
    BridgeSolution,
    BridgeSolveError,
    TorchResidualBridge,
    _LevenbergMarquardt,
    gauss_newton_inverse_hessian,
    lm_step_size0,
    solve,
)

# ----------------------------------------------------------------------------- problems
N_T = 20
T = np.linspace(0.0, 4.0, N_T)
X_EXP = np.array([2.0, 1.3, 0.5])  # a, b, c of y = a*exp(-b*t) + c


def exp_residual(x: torch.Tensor, args: torch.Tensor) -> torch.Tensor:
    """Exponential-decay curve fit: args = concat(t (20,), y (20,)); r = a*exp(-b t) + c - y."""
    t, y = args[:N_T], args[N_T:]
    return x[0] * torch.exp(-x[1] * t) + x[2] - y


def exp_residual_jnp(x, args):
    t, y = args[:N_T], args[N_T:]
    return x[0] * jnp.exp(-x[1] * t) + x[2] - y


def exp_args(noise: float = 0.0, seed: int = 0) -> np.ndarray:
    y = X_EXP[0] * np.exp(-X_EXP[1] * T) + X_EXP[2]
    y = y + noise * np.random.default_rng(seed).standard_normal(N_T)
    return np.concatenate([T, y])


def rosen_residual(x: torch.Tensor, args: torch.Tensor) -> torch.Tensor:
    """Rosenbrock residual, args = (a, b): r = (b (x1 - x0²), a - x0); optimum (a, a²)."""
    return torch.stack([args[1] * (x[1] - x[0] ** 2), args[0] - x[0]])


def rosen_residual_jnp(x, args):
    return jnp.stack([args[1] * (x[1] - x[0] ** 2), args[0] - x[0]])


ROSEN_ARGS = np.array([1.5, 10.0])
ROSEN_OPT = np.array([1.5, 2.25])

PROBLEMS = {
    # name: (torch residual, jnp residual, P, N, args, x0, known optimum)
    "expdecay": (exp_residual, exp_residual_jnp, 3, N_T, exp_args(), np.array([1.0, 1.0, 0.0]), X_EXP),
    "rosenbrock": (rosen_residual, rosen_residual_jnp, 2, 2, ROSEN_ARGS, np.array([-1.2, 1.0]), ROSEN_OPT),
}


@pytest.fixture(scope="module")
def bridges():
    """One bridge per problem, shared by the module (compiles once per (problem, method))."""
    return {
        name: TorchResidualBridge(res, n_params=P, n_residuals=N, n_args=len(args))
        for name, (res, _, P, N, args, _, _) in PROBLEMS.items()
    }


def _torch_jac(res, x, args):
    return torch.func.jacfwd(res)(torch.tensor(x, dtype=torch.float64), torch.tensor(args, dtype=torch.float64)).numpy()


def _fd_jac(res, x, args, h=1e-6):
    """Central finite differences: the slow, independent reference."""
    a = torch.tensor(args, dtype=torch.float64)
    cols = []
    for k in range(len(x)):
        e = np.zeros(len(x))
        e[k] = h
        rp = res(torch.tensor(x + e), a).numpy()
        rm = res(torch.tensor(x - e), a).numpy()
        cols.append((rp - rm) / (2 * h))
    return np.stack(cols, axis=1)


# ----------------------------------------------------------------------------- fn / derivatives
def test_x64_enabled_and_import_is_lazy():
    assert jnp.zeros(1).dtype == jnp.float64
    code = "import sys, ssao_torch; assert 'jax' not in sys.modules and 'optimistix' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=str(__import__("pathlib").Path(__file__).parents[1]))


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_primal_matches_torch_and_counts(bridges, name):
    res, _, P, N, args, x0, _ = PROBLEMS[name]
    b = bridges[name]
    calls = b.n_calls
    r = np.asarray(b.fn(jnp.asarray(x0), jnp.asarray(args)))
    ref = res(torch.tensor(x0), torch.tensor(args)).numpy()
    assert r.shape == (N,) and r.dtype == np.float64
    np.testing.assert_array_equal(r, ref)
    assert b.n_calls == calls + 1
    # jitted evaluation agrees too
    np.testing.assert_array_equal(np.asarray(jax.jit(b.fn)(x0, args)), ref)


@pytest.mark.parametrize("name", list(PROBLEMS))
def test_jacobians_match_torch_jacfwd(bridges, name):
    res, _, P, N, args, x0, xopt = PROBLEMS[name]
    b = bridges[name]
    for x in (x0, xopt + 0.1):
        ref = _torch_jac(res, x, args)
        assert ref.shape == (N, P)
        jf = np.asarray(jax.jacfwd(b.fn)(jnp.asarray(x), jnp.asarray(args)))
        jr = np.asarray(jax.jacrev(b.fn)(jnp.asarray(x), jnp.asarray(args)))
        jj = np.asarray(jax.jit(jax.jacrev(b.fn))(x, args))
        np.testing.assert_allclose(jf, ref, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(jr, ref, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(jj, ref, rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(jf, _fd_jac(res, x, args), rtol=1e-6, atol=1e-6)
        r_chk, j_chk = b.check(x, args)
        np.testing.assert_allclose(j_chk, ref, rtol=1e-14, atol=1e-14)
        np.testing.assert_array_equal(r_chk, res(torch.tensor(x), torch.tensor(args)).numpy())


def test_grad_jvp_vmap(bridges):
    res, _, P, N, args, x0, _ = PROBLEMS["expdecay"]
    b = bridges["expdecay"]
    J = _torch_jac(res, x0, args)
    r = res(torch.tensor(x0), torch.tensor(args)).numpy()
    # gradient of 0.5*|r|^2 through the transposed tangent is J^T r
    g = jax.grad(lambda x: 0.5 * jnp.sum(b.fn(x, args) ** 2))(jnp.asarray(x0))
    np.testing.assert_allclose(np.asarray(g), J.T @ r, rtol=1e-13, atol=1e-13)
    # jvp is J @ t, linear in t
    t = np.array([0.3, -1.0, 2.0])
    _, tout = jax.jvp(lambda x: b.fn(x, args), (jnp.asarray(x0),), (jnp.asarray(t),))
    np.testing.assert_allclose(np.asarray(tout), J @ t, rtol=1e-13, atol=1e-13)
    # vmap over a batch of parameter vectors (sequential callbacks)
    X = np.stack([x0, x0 + 0.5, X_EXP])
    out = np.asarray(jax.vmap(b.fn, in_axes=(0, None))(X, args))
    ref = np.stack([res(torch.tensor(x), torch.tensor(args)).numpy() for x in X])
    np.testing.assert_allclose(out, ref, rtol=0, atol=0)
    Jb = np.asarray(jax.vmap(jax.jacfwd(b.fn), in_axes=(0, None))(X, args))
    np.testing.assert_allclose(Jb, np.stack([_torch_jac(res, x, args) for x in X]), rtol=1e-14, atol=1e-14)


def test_dlpack_handover_shares_memory(bridges):
    """jax → torch and torch → numpy (what the callbacks do) hand buffers over without copying."""
    b = bridges["rosenbrock"]
    a = jnp.arange(4.0)
    t = b._to_torch(a)
    assert t.dtype == torch.float64 and t.data_ptr() == a.unsafe_buffer_pointer()
    src = torch.arange(4.0, dtype=torch.float64, requires_grad=True) * 2.0  # requires grad: detached first
    n = b._to_numpy(src)
    assert n.ctypes.data == src.data_ptr()
    np.testing.assert_array_equal(n, [0.0, 2.0, 4.0, 6.0])


def test_jac_modes_and_grad_requiring_closure():
    """Every jac_mode gives the same J; a residual closing over requires_grad tensors still exports."""
    w = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64, requires_grad=True)

    def res(x, args):
        return w * torch.sin(x * args[0])

    x0 = np.array([0.1, 0.2, 0.3])
    ref = np.diag(w.detach().numpy() * 2.0 * np.cos(x0 * 2.0))
    for mode in ("jacfwd", "double_vjp", "jacrev"):
        b = TorchResidualBridge(res, 3, 3, 1, jac_mode=mode)
        np.testing.assert_allclose(np.asarray(jax.jacfwd(b.fn)(x0, np.array([2.0]))), ref, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(np.asarray(b.fn(x0, np.array([2.0]))), w.detach().numpy() * np.sin(2 * x0))


@pytest.mark.numerics
# ----------------------------------------------------------------------------- solvers
@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("name", list(PROBLEMS))
def test_solvers_converge_to_known_optimum(bridges, name, method):
    _, _, P, N, args, x0, xopt = PROBLEMS[name]
    b = bridges[name]
    sol = solve(b, x0, args, method=method, rtol=1e-10, atol=1e-12, max_steps=500)
    assert isinstance(sol, BridgeSolution)
    assert sol.result == "successful" and sol.success, sol.message
    assert "converged" in sol.message
    assert sol.x.shape == (P,) and sol.x.dtype == np.float64
    np.testing.assert_allclose(sol.x, xopt, rtol=1e-5, atol=1e-5)
    assert sol.loss < 1e-9
    assert 0 < sol.steps <= 500
    assert sol.wall_time_s > 0
    assert sol.n_calls + sol.n_jac_calls > 0
    if method != "bfgs":
        # least squares: one (r, J) callback per step, never P separate evaluations
        assert sol.n_calls == 0 and sol.n_jac_calls <= sol.steps + 1


@pytest.mark.numerics
@pytest.mark.parametrize("method,damping", [("levenberg_marquardt", "trust_region"), ("levenberg_marquardt", "unit"),
                                            ("levenberg_marquardt", "scaled"), ("gauss_newton", "scaled")])
def test_bridge_follows_pure_jax_reference(bridges, method, damping):
    """Same residual written natively in JAX, same optimistix solver: identical iterates (LM with
    ``damping="trust_region"`` is optimistix's ``IndirectLevenbergMarquardt``, ``"unit"`` its
    ``LevenbergMarquardt``; ``"scaled"`` the latter started from ``λ₀ = τ·max diag(J₀ᵀJ₀)``, J₀
    here from JAX itself)."""
    _, res_jnp, P, N, args, x0, _ = PROBLEMS["rosenbrock"]
    if method == "gauss_newton":
        solver = optx.GaussNewton(1e-8, 1e-10)
    elif damping == "trust_region":
        solver = optx.IndirectLevenbergMarquardt(1e-8, 1e-10)
    elif damping == "unit":
        solver = optx.LevenbergMarquardt(1e-8, 1e-10)
    else:
        J0 = jax.jacfwd(res_jnp)(jnp.asarray(x0), jnp.asarray(args))
        solver = _LevenbergMarquardt(1e-8, 1e-10, step_size0=lm_step_size0(np.asarray(J0)))
    ref = optx.least_squares(res_jnp, solver, jnp.asarray(x0), jnp.asarray(args), max_steps=200, throw=False)
    sol = solve(bridges["rosenbrock"], x0, args, method=method, rtol=1e-8, atol=1e-10, max_steps=200,
                damping=damping)
    assert sol.steps == int(ref.stats["num_steps"])
    np.testing.assert_allclose(sol.x, np.asarray(ref.value), rtol=1e-12, atol=1e-12)


def test_lm_step_size0():
    J = np.array([[2.0, 0.0], [0.0, 0.1], [0.0, 0.0]])
    assert lm_step_size0(J, tau=1e-3) == pytest.approx(1.0 / (1e-3 * 4.0), rel=1e-15)
    assert lm_step_size0(J) == pytest.approx(1.0 / (LM_DAMPING_TAU * 4.0), rel=1e-15)
    assert lm_step_size0(np.zeros((4, 3))) == 1.0  # no information: optimistix's own start
    assert lm_step_size0(np.full((4, 3), np.nan)) == 1.0
    assert lm_step_size0(np.full((2, 1), 1e-200)) == 1.0  # 1/λ₀ would overflow
    with pytest.raises(ValueError, match="jac: expected shape"):
        lm_step_size0(np.zeros(3))
    for fn in (lm_step_size0, gauss_newton_inverse_hessian):
        with pytest.raises(TypeError, match="jac: expected a real"):
            fn("not a matrix")
    assert LM_DAMPINGS == ("trust_region", "scaled", "unit")
    b = TorchResidualBridge(exp_residual, 3, N_T, 2 * N_T)
    with pytest.raises(ValueError, match="damping: expected one of"):
        solve(b, [1.0, 1.0, 0.0], exp_args(), damping="marquardt")
    with pytest.raises(ValueError, match="damping: expected one of"):
        solve(b, [1.0, 1.0, 0.0], exp_args(), damping=1e-3)


@pytest.mark.numerics
def test_lm_does_not_depend_on_the_scale_of_the_residual():
    """LM with the trust region or the scaled damping: c·r gives the same solution for c = 1e-6 … 1e3 in about the same
    number of steps (the paths agree in exact arithmetic, not in rounding). From
    ``λ₀ = 1`` (optimistix's) the small-c solves start with gradient steps far too short and need
    many more steps to grow the trust region (measured 34 at c = 1e-6; the SSAO fit's ``r = e/√N``
    has ``JᵀJ`` ≈ 1e-2 … 1e-4)."""
    args = exp_args(noise=0.05, seed=3)
    ref = None
    steps = {}
    for init in ("trust_region", "scaled", "unit"):
        for c in (1.0, 1e-6, 1e-3, 1e3):
            b = TorchResidualBridge(lambda x, a, c=c: c * exp_residual(x, a), 3, N_T, 2 * N_T)
            sol = solve(b, [1.0, 1.0, 0.0], args, rtol=1e-6, atol=0.0, max_steps=200, damping=init)
            assert sol.success, sol.message
            steps[init, c] = sol.steps
            ref = sol.x if ref is None else ref
            np.testing.assert_allclose(sol.x, ref, rtol=1e-6)
    for init in ("trust_region", "scaled"):  # measured 16-21 and 10-15 steps; "unit" 34 at c = 1e-6
        n = [steps[init, c] for c in (1.0, 1e-6, 1e-3, 1e3)]
        assert max(n) <= 1.6 * min(n), steps
        assert steps["unit", 1e-6] >= 1.5 * steps[init, 1e-6], steps


@pytest.mark.numerics
def test_noisy_fit_matches_scipy():
    """Noisy exponential decay: the optimum is not the generating value; scipy's LM is the reference."""
    scipy_opt = pytest.importorskip("scipy.optimize")
    args = exp_args(noise=0.05, seed=3)
    b = TorchResidualBridge(exp_residual, 3, N_T, 2 * N_T)
    sol = solve(b, [1.0, 1.0, 0.0], args, rtol=1e-12, atol=1e-14, max_steps=200)
    assert sol.success, sol.message
    a = torch.tensor(args)
    ref = scipy_opt.least_squares(
        lambda x: exp_residual(torch.tensor(x), a).numpy(), [1.0, 1.0, 0.0], method="lm", xtol=1e-14, ftol=1e-14
    )
    np.testing.assert_allclose(sol.x, ref.x, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(sol.loss, ref.cost, rtol=1e-8)
    assert sol.loss > 1e-4  # a genuinely non-zero residual at the optimum


@pytest.mark.numerics
def test_second_solve_does_not_retrace(bridges):
    _, _, P, N, args, x0, xopt = PROBLEMS["expdecay"]
    b = bridges["expdecay"]
    solve(b, x0, args, method="gauss_newton", rtol=1e-7, atol=1e-9)
    traces = b.n_traces
    other_args = exp_args(noise=0.01, seed=1)
    for start in (x0 + 0.2, np.array([1.8, 1.2, 0.4])):
        sol = solve(b, start, other_args, method="gauss_newton", rtol=1e-7, atol=1e-9)
        assert sol.success, sol.message
    assert b.n_traces == traces  # new x0/args values reuse the compiled solve
    solve(b, x0, args, method="levenberg_marquardt", rtol=1e-7, atol=1e-9)
    assert b.n_traces == traces + 1  # a different method is a different program
    solve(b, x0 - 0.1, args, method="levenberg_marquardt", rtol=1e-7, atol=1e-9)
    assert b.n_traces == traces + 1


@pytest.mark.numerics
def test_non_converging_reports_readable_failure(bridges):
    _, _, P, N, args, x0, xopt = PROBLEMS["rosenbrock"]
    b = bridges["rosenbrock"]
    for method in METHODS:
        sol = solve(b, x0, args, method=method, max_steps=2, throw=False)
        assert not sol.success
        assert sol.result == "nonlinear_max_steps_reached"
        assert sol.steps == 2
        assert "did not converge" in sol.message and "max_steps=2" in sol.message
        assert "maximum number of steps" in sol.message
        assert np.isfinite(sol.x).all() and np.isfinite(sol.loss)
        assert not np.allclose(sol.x, xopt, atol=1e-3)
    with pytest.raises(BridgeSolveError, match="did not converge") as info:
        solve(b, x0, args, max_steps=2, throw=True)
    assert info.value.solution.result == "nonlinear_max_steps_reached"


# ----------------------------------------------------------------------------- bad input
def test_bad_constructor_arguments():
    with pytest.raises(TypeError, match="residual"):
        TorchResidualBridge("not callable", 2, 2)
    with pytest.raises(ValueError, match="n_params"):
        TorchResidualBridge(rosen_residual, 0, 2)
    with pytest.raises(TypeError, match="n_residuals"):
        TorchResidualBridge(rosen_residual, 2, 2.0)
    with pytest.raises(TypeError, match="n_args"):
        TorchResidualBridge(rosen_residual, 2, 2, True)
    with pytest.raises(ValueError, match="jac_mode"):
        TorchResidualBridge(rosen_residual, 2, 2, 2, jac_mode="fd")
    with pytest.raises(ValueError, match="on_nonfinite"):
        TorchResidualBridge(rosen_residual, 2, 2, 2, on_nonfinite="ignore")


def test_bad_solve_arguments(bridges):
    b = bridges["rosenbrock"]
    with pytest.raises(ValueError, match=r"x0: expected shape \(2,\), got \(3,\)"):
        solve(b, [0.0, 0.0, 0.0], ROSEN_ARGS)
    with pytest.raises(ValueError, match="x0: expected finite"):
        solve(b, [np.nan, 0.0], ROSEN_ARGS)
    with pytest.raises(TypeError, match="x0"):
        solve(b, ["a", "b"], ROSEN_ARGS)
    with pytest.raises(ValueError, match=r"args: expected shape \(2,\)"):
        solve(b, [0.0, 0.0], [1.0])
    with pytest.raises(ValueError, match="method: expected one of"):
        solve(b, [0.0, 0.0], ROSEN_ARGS, method="newton")
    with pytest.raises(ValueError, match="rtol"):
        solve(b, [0.0, 0.0], ROSEN_ARGS, rtol=-1.0)
    with pytest.raises(ValueError, match="max_steps"):
        solve(b, [0.0, 0.0], ROSEN_ARGS, max_steps=0)
    with pytest.raises(TypeError, match="throw"):
        solve(b, [0.0, 0.0], ROSEN_ARGS, throw="yes")
    with pytest.raises(ValueError, match="hessian_init: expected one of"):
        solve(b, [0.0, 0.0], ROSEN_ARGS, method="bfgs", hessian_init="newton")
    with pytest.raises(TypeError, match="bridge"):
        solve(rosen_residual, [0.0, 0.0], ROSEN_ARGS)
    # int / float32 / torch / jax inputs of the right shape are accepted and promoted to float64
    sol = solve(b, torch.tensor([-1, 1]), jnp.asarray(ROSEN_ARGS, dtype=jnp.float32), max_steps=200)
    assert sol.success and sol.x.dtype == np.float64


def test_bad_fn_calls(bridges):
    b = bridges["rosenbrock"]
    with pytest.raises(ValueError, match=r"x: expected shape \(2,\)"):
        b.fn(jnp.zeros(3), jnp.asarray(ROSEN_ARGS))
    with pytest.raises(ValueError, match=r"args: expected shape \(2,\)"):
        b.fn(jnp.zeros(2), jnp.zeros((2, 1)))
    with pytest.raises(TypeError, match="args: .*not differentiable"):
        jax.jacfwd(b.fn, argnums=1)(jnp.zeros(2), jnp.asarray(ROSEN_ARGS))


@pytest.mark.parametrize(
    "bad, exc, pattern",
    [
        (lambda x, a: (x - a).float(), TypeError, "residual: expected .* float64, got dtype torch.float32"),
        (lambda x, a: torch.cat([x - a, x - a]), ValueError, r"residual: expected .* shape \(2,\) \(n_residuals\), got \(4,\)"),
        (lambda x, a: (x - a).numpy(), TypeError, "residual: expected .* torch.Tensor, got ndarray"),
        (lambda x, a: torch.log(x - a), ValueError, "residual: expected finite values, got 2 non-finite"),
    ],
    ids=["float32", "wrong_length", "not_tensor", "nan_at_x0"],
)
def test_bad_residual_output(bad, exc, pattern):
    b = TorchResidualBridge(bad, 2, 2, 2)
    with pytest.raises(exc, match=pattern):
        solve(b, [0.0, 0.0], [1.0, 1.0])
    with pytest.raises(exc, match=pattern):
        b.check([0.0, 0.0], [1.0, 1.0])


def test_nan_during_solve_raises_typed_error(caplog):
    """NaN only beyond x > 3 (the optimum is at 5): the solve aborts with the residual's ValueError
    (once, typed: JAX's log of the failed callback, with its traceback, is dropped)."""

    def res(x, args):
        return torch.where(x > 3.0, torch.full_like(x, torch.nan), x - args)

    b = TorchResidualBridge(res, 1, 1, 1)
    with pytest.raises(ValueError, match=r"residual: expected finite values, got 1 non-finite .* at x = \[.*during the solve"):
        solve(b, [0.0], [5.0], method="gauss_newton")
    assert "pure_callback failed" not in caplog.text and "Traceback" not in caplog.text
    # the bridge stays usable afterwards
    sol = solve(b, [0.0], [2.0], method="gauss_newton")
    assert sol.success and abs(sol.x[0] - 2.0) < 1e-8


def _steep_log(x, args):
    """r = 10 (log x - log a): NaN for x < 0. From x0 = 5, BFGS's first identity-Hessian step
    (``hessian_init="identity"``, a step of -∇f = -18.3) lands at x < 0."""
    return 10.0 * (torch.log(x) - torch.log(args))


@pytest.mark.numerics
def test_on_nonfinite_reject_lets_line_search_recover():
    strict = TorchResidualBridge(_steep_log, 1, 1, 1)
    with pytest.raises(ValueError, match="during the solve .*on_nonfinite='reject'"):
        solve(strict, [5.0], [2.0], method="bfgs", hessian_init="identity")
    b = TorchResidualBridge(_steep_log, 1, 1, 1, on_nonfinite="reject")
    sol = solve(b, [5.0], [2.0], method="bfgs", rtol=1e-10, atol=1e-12, max_steps=200, hessian_init="identity")
    assert sol.success, sol.message
    assert sol.n_nonfinite >= 1 and "non-finite trial evaluations rejected" in sol.message
    assert abs(sol.x[0] - 2.0) < 1e-6 and np.isfinite(sol.loss)
    # the eager check at x0 still raises in "reject" mode: there is nothing to reject there
    with pytest.raises(ValueError, match="residual: expected finite values"):
        solve(b, [-1.0], [2.0], method="bfgs")


@pytest.mark.numerics
def test_on_nonfinite_reject_reports_nonfinite_end():
    """Plain Gauss–Newton accepts a step into the NaN region: reported as a failure, not raised, not silent."""

    def res(x, args):
        return torch.where(x > 3.0, torch.full_like(x, torch.nan), x - args)

    b = TorchResidualBridge(res, 1, 1, 1, on_nonfinite="reject")
    sol = solve(b, [0.0], [5.0], method="gauss_newton")
    # optimistix flags a NaN iterate ("nonfinite") or lineax a NaN linear system ("nonfinite_input")
    assert not sol.success and sol.result in ("nonfinite", "nonfinite_input")
    assert f"did not converge ({sol.result})" in sol.message and sol.n_nonfinite >= 1
    assert not np.isfinite(sol.loss)
    with pytest.raises(BridgeSolveError, match="did not converge"):
        solve(b, [0.0], [5.0], method="gauss_newton", throw=True)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_residual_on_cuda():
    t_dev = torch.tensor(T, device="cuda")

    def res(x, args):
        assert x.device.type == "cuda" and args.device.type == "cuda"
        return x[0] * torch.exp(-x[1] * t_dev) + x[2] - args[N_T:]

    b = TorchResidualBridge(res, 3, N_T, 2 * N_T, device="cuda")
    sol = solve(b, [1.0, 1.0, 0.0], exp_args(), rtol=1e-10, atol=1e-12)
    assert sol.success, sol.message
    np.testing.assert_allclose(sol.x, X_EXP, rtol=1e-6, atol=1e-6)


class _DoubleNoJvp(torch.autograd.Function):
    """2·x with a backward rule but no forward-mode (jvp) rule."""

    generate_vmap_rule = True

    @staticmethod
    def forward(x):
        return 2.0 * x

    @staticmethod
    def setup_context(ctx, inputs, output):
        pass

    @staticmethod
    def backward(ctx, g):
        return 2.0 * g


def test_residual_without_forward_ad_gets_readable_error_and_other_modes_work():
    def res(x, args):
        return _DoubleNoJvp.apply(x) - args

    b = TorchResidualBridge(res, 2, 2, 2)
    pattern = r"residual: jac_mode='jacfwd' could not differentiate .* jac_mode='double_vjp'"
    with pytest.raises(RuntimeError, match=pattern):
        b.check([1.0, 2.0], [0.0, 0.0])
    with pytest.raises(RuntimeError, match=pattern):  # raised inside the solve's callback, re-raised typed
        solve(b, [1.0, 2.0], [3.0, -4.0], method="levenberg_marquardt")
    for mode in ("double_vjp", "jacrev"):
        b2 = TorchResidualBridge(res, 2, 2, 2, jac_mode=mode)
        _, J = b2.check([1.0, 2.0], [0.0, 0.0])
        np.testing.assert_array_equal(J, 2.0 * np.eye(2))
        sol = solve(b2, [1.0, 2.0], [3.0, -4.0], method="gauss_newton")
        assert sol.success and np.allclose(sol.x, [1.5, -2.0], atol=1e-10)


def test_jacobian_double_vjp_matches_jacfwd():
    from ssao_torch.fit.bridge import jacobian_double_vjp

    a = torch.tensor(exp_args(noise=0.01))
    x = torch.tensor([1.7, 0.9, 0.3], dtype=torch.float64)
    r, J = jacobian_double_vjp(lambda x_: exp_residual(x_, a), x)
    torch.testing.assert_close(J, torch.func.jacfwd(exp_residual)(x, a), rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(r, exp_residual(x, a), rtol=0, atol=0)
    assert not r.requires_grad and not J.requires_grad
    # a residual that ignores x has a zero Jacobian (not an autograd error)
    r0, J0 = jacobian_double_vjp(lambda x_: a[:5] * 2.0, x)
    assert J0.shape == (5, 3) and not J0.any()
    # a residual linear in x: J^T u has no x-dependence left, columns still exact
    M = torch.arange(6.0, dtype=torch.float64).reshape(2, 3)
    _, JM = jacobian_double_vjp(lambda x_: M @ x_, x)
    torch.testing.assert_close(JM, M)


def test_on_eval_hook_sees_every_checked_evaluation():
    seen = []
    args = exp_args()
    br = TorchResidualBridge(exp_residual, n_params=3, n_residuals=N_T, n_args=args.shape[0],
                             on_eval=lambda x, a, r, kind: seen.append((kind, tuple(r.shape))))
    for damping, eager_values in (("trust_region", 1), ("scaled", 0), ("unit", 1)):  # the eager x0 check: J (counted) or r
        seen.clear()
        sol = solve(br, np.array([1.0, 1.0, 0.0]), args, method="levenberg_marquardt", max_steps=50,
                    damping=damping)
        assert sol.success
        kinds = [k for k, _ in seen]
        assert kinds.count("jacobian") == sol.n_jac_calls and kinds.count("value") == sol.n_calls + eager_values
        assert all(shape == (N_T,) for _, shape in seen)
    with pytest.raises(TypeError, match="on_eval"):
        TorchResidualBridge(exp_residual, n_params=3, n_residuals=N_T, on_eval=3)


# ----------------------------------------------------------------------------- BFGS start
def test_gauss_newton_inverse_hessian():
    J = np.array([[2.0, 0.0], [0.0, 0.1], [0.0, 0.0]])
    np.testing.assert_allclose(gauss_newton_inverse_hessian(J, damping=0.0), np.diag([0.25, 100.0]), rtol=1e-12)
    H = gauss_newton_inverse_hessian(np.array([[1.0, 0.0], [2.0, 0.0]]))  # a parameter without effect
    assert np.isfinite(H).all() and (np.linalg.eigvalsh(H) > 0).all()
    np.testing.assert_array_equal(gauss_newton_inverse_hessian(np.zeros((4, 3))), np.eye(3))
    np.testing.assert_array_equal(gauss_newton_inverse_hessian(np.full((4, 3), np.nan)), np.eye(3))
    assert HESSIAN_INITS == ("gauss_newton", "identity")


@pytest.mark.numerics
def test_bfgs_does_not_depend_on_the_scale_of_the_residual():
    """BFGS from the Gauss–Newton inverse Hessian: c·r gives the same iterates for c = 1e-6 … 1e3
    (the SSAO fit's 0.5·MSE is ~1e-3 … 1e-7). From the identity (optimistix's default) the first
    step is -∇f, 10⁶× too long at c = 1e3: it lands where the model is NaN."""
    args = exp_args(noise=0.05, seed=3)
    ref = None
    for c in (1.0, 1e-6, 1e-3, 1e3):
        b = TorchResidualBridge(lambda x, a, c=c: c * exp_residual(x, a), 3, N_T, 2 * N_T)
        sol = solve(b, [1.0, 1.0, 0.0], args, method="bfgs", rtol=1e-8, atol=0.0, max_steps=100)
        assert sol.success and sol.steps <= 30, sol.message
        ref = sol.x if ref is None else ref
        np.testing.assert_allclose(sol.x, ref, rtol=1e-6)
        assert sol.loss / c**2 == pytest.approx(0.0347049436352214, rel=1e-9)
    b = TorchResidualBridge(lambda x, a: 1e3 * exp_residual(x, a), 3, N_T, 2 * N_T)
    with pytest.raises(ValueError, match="non-finite"):
        solve(b, [1.0, 1.0, 0.0], args, method="bfgs", rtol=1e-8, atol=0.0, max_steps=100, hessian_init="identity")


# ----------------------------------------------------------------------------- Ctrl-C
def _assert_nothing_logged(caplog, capsys):
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    assert "pure_callback failed" not in caplog.text and "Traceback" not in caplog.text, caplog.text


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("where", ["residual", "on_eval"])
def test_keyboard_interrupt_in_a_callback_is_a_plain_keyboard_interrupt(method, where, caplog, capsys):
    """Raised inside the jitted solve's callback: solve() raises KeyboardInterrupt itself (not a
    JaxRuntimeError), nothing is printed or logged, and the bridge can solve again."""
    n = {"calls": 0, "armed": True}

    def res(x, args):
        n["calls"] += 1
        if where == "residual" and n["armed"] and n["calls"] == 4:
            raise KeyboardInterrupt
        return rosen_residual(x, args)

    def hook(x, a, r, kind):
        if where == "on_eval" and n["armed"] and n["calls"] == 4:
            raise KeyboardInterrupt

    b = TorchResidualBridge(res, 2, 2, 2, on_eval=hook)
    with pytest.raises(KeyboardInterrupt) as info:
        solve(b, [-1.2, 1.0], ROSEN_ARGS, method=method, max_steps=200)
    assert type(info.value) is KeyboardInterrupt
    _assert_nothing_logged(caplog, capsys)
    n["armed"] = False
    sol = solve(b, [-1.2, 1.0], ROSEN_ARGS, method=method, rtol=1e-10, atol=1e-12, max_steps=500)
    assert sol.success and np.allclose(sol.x, ROSEN_OPT, atol=1e-5)


MAIN_THREAD = pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                                 reason="signals need the main thread")


@MAIN_THREAD
@pytest.mark.parametrize("method", ["levenberg_marquardt", "bfgs"])
@pytest.mark.parametrize("where", ["residual", "gc_callback", "twice"])
def test_sigint_is_deferred_to_a_safe_point(method, where, caplog, capsys, monkeypatch):
    """A SIGINT during the solve raises at the next safe point (the end of the torch evaluation),
    also when Python would run the handler inside a gc callback (where a KeyboardInterrupt is
    "ignored" and lost); a second SIGINT raises at once."""
    import gc

    state = {"calls": 0, "after": 0, "gc": False}
    unraisable = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: unraisable.append(u))

    def on_gc(phase, info):
        if state["gc"]:
            state["gc"] = False
            signal.raise_signal(signal.SIGINT)

    def res(x, args):
        state["calls"] += 1
        if state["calls"] == 4:
            if where == "gc_callback":
                state["gc"] = True
                gc.collect()
            else:
                signal.raise_signal(signal.SIGINT)
                if where == "twice":
                    signal.raise_signal(signal.SIGINT)  # raises here
            state["after"] += 1
        return rosen_residual(x, args)

    gc.callbacks.append(on_gc)
    try:
        b = TorchResidualBridge(res, 2, 2, 2)
        handler = signal.getsignal(signal.SIGINT)
        with pytest.raises(KeyboardInterrupt):
            solve(b, [-1.2, 1.0], ROSEN_ARGS, method=method, max_steps=200)
    finally:
        gc.callbacks.remove(on_gc)
    # deferred: the evaluation finished first. A second SIGINT raises at once where CPython runs
    # the handler (not in every XLA callback context; then the pipe ends it after the evaluation)
    assert state["after"] in ((0, 1) if where == "twice" else (1,))
    assert signal.getsignal(signal.SIGINT) is handler and not unraisable
    _assert_nothing_logged(caplog, capsys)
    sol = solve(b, [-1.2, 1.0], ROSEN_ARGS, method=method, rtol=1e-10, atol=1e-12, max_steps=500)
    assert sol.success


@MAIN_THREAD
@pytest.mark.parametrize("method", ["levenberg_marquardt", "bfgs"])
def test_real_sigint_during_a_solve(method, caplog, capsys):
    """A real SIGINT (from another thread) at varying moments of a long solve — first-call tracing
    and compiling included — always ends it as a plain KeyboardInterrupt, with nothing logged; the
    handler is restored."""
    k = {"n": 0}

    def res(x, args):  # never converges (the target moves every call); slow enough to be interrupted
        k["n"] += 1
        time.sleep(0.002)
        return x - args - torch.full_like(x, 1e-3 * np.sin(k["n"]))

    b = TorchResidualBridge(res, 2, 2, 2)
    handler = signal.getsignal(signal.SIGINT)
    for i in range(6):
        timer = threading.Timer(0.05 + 0.013 * i, os.kill, (os.getpid(), signal.SIGINT))
        timer.start()
        try:
            with pytest.raises(KeyboardInterrupt):
                solve(b, [1.0, 2.0], [0.0, 0.0], method=method, rtol=1e-300, atol=1e-300, max_steps=100_000)
        finally:
            timer.join()
        assert signal.getsignal(signal.SIGINT) is handler
    _assert_nothing_logged(caplog, capsys)


def _exp_jacobian(x: torch.Tensor, args: torch.Tensor):
    """Analytic (r, J) of exp_residual: the caller-built Jacobian of ``jacobian=``."""
    t = args[:N_T]
    e = torch.exp(-x[1] * t)
    return exp_residual(x, args), torch.stack([e, -x[0] * t * e, torch.ones_like(t)], 1)


@pytest.mark.numerics
def test_caller_built_jacobian_replaces_autodiff_and_solves():
    calls = []

    def jac(x, args):
        calls.append(1)
        return _exp_jacobian(x, args)

    args = exp_args()
    br = TorchResidualBridge(exp_residual, n_params=3, n_residuals=N_T, n_args=args.shape[0], jacobian=jac)
    r, J = br.check([1.0, 1.0, 0.0], args)
    _, J_auto = TorchResidualBridge(exp_residual, n_params=3, n_residuals=N_T, n_args=args.shape[0]).check(
        [1.0, 1.0, 0.0], args)
    np.testing.assert_allclose(J, J_auto, rtol=1e-12, atol=1e-14)  # the same Jacobian, built by the caller
    calls.clear()
    sol = solve(br, np.array([1.0, 1.0, 0.0]), args, method="levenberg_marquardt", rtol=1e-10, atol=1e-12)
    assert sol.success, sol.message
    np.testing.assert_allclose(sol.x, X_EXP, rtol=1e-6)
    assert len(calls) == sol.n_jac_calls > 0 and sol.n_calls == 0  # once per step, no autodiff columns
    assert "custom" in repr(br)


@pytest.mark.parametrize("bad, exc, pattern", [
    (lambda x, a: _exp_jacobian(x, a)[1], TypeError, "jacobian: expected jacobian\\(x, args\\) to return a tuple"),
    (lambda x, a: (exp_residual(x, a), _exp_jacobian(x, a)[1][:, :2]), ValueError, "jacobian: expected a Jacobian of shape"),
    (lambda x, a: (exp_residual(x, a), _exp_jacobian(x, a)[1].float()), TypeError, "jacobian: expected J of dtype float64"),
    (lambda x, a: (exp_residual(x, a), _exp_jacobian(x, a)[1] * float("nan")), ValueError, "jacobian: expected a finite"),
])
def test_caller_built_jacobian_is_checked(bad, exc, pattern):
    args = exp_args()
    br = TorchResidualBridge(exp_residual, n_params=3, n_residuals=N_T, n_args=args.shape[0], jacobian=bad)
    with pytest.raises(exc, match=pattern):
        br.check([1.0, 1.0, 0.0], args)
    with pytest.raises(TypeError, match="jacobian: expected a callable"):
        TorchResidualBridge(exp_residual, n_params=3, n_residuals=N_T, jacobian=3)


@pytest.mark.parametrize("method,damping", [("levenberg_marquardt", "scaled"), ("bfgs", "trust_region")])
def test_eager_x0_jacobian_is_reused_once_and_cleared(method, damping):
    """The eager Jacobian at ``x0`` (LM's scaled damping, BFGS's Gauss–Newton start) serves the
    solver's first Jacobian at ``x0``: every counted Jacobian is a real torch evaluation and ``x0``
    is evaluated once; a second solve from another ``x0`` on the same bridge gives what a fresh
    bridge gives; the cache is empty after a solve, also after one that raised."""
    args = exp_args(noise=0.05, seed=3)
    b = TorchResidualBridge(exp_residual, 3, N_T, 2 * N_T)
    at = []
    real = b._jac_torch

    def counting(x, a, **kw):
        at.append(x.detach().clone())
        return real(x, a, **kw)

    b._jac_torch = counting
    x0 = np.array([1.0, 1.0, 0.0])
    sol = solve(b, x0, args, method=method, rtol=1e-8, atol=0.0, max_steps=100, damping=damping)
    assert sol.success, sol.message
    assert len(at) == sol.n_jac_calls
    assert sum(bool((x == torch.from_numpy(x0)).all()) for x in at) == 1
    assert b._x0_jacobian is None
    x1 = np.array([1.5, 0.8, 0.1])
    again = solve(b, x1, args, method=method, rtol=1e-8, atol=0.0, max_steps=100, damping=damping)
    fresh = solve(TorchResidualBridge(exp_residual, 3, N_T, 2 * N_T), x1, args, method=method, rtol=1e-8, atol=0.0,
                  max_steps=100, damping=damping)
    assert again.steps == fresh.steps
    np.testing.assert_array_equal(again.x, fresh.x)

    def bad(x, a):  # finite at x0, NaN once the solver moves
        r = exp_residual(x, a)
        return r if bool((x == torch.tensor([1.0, 1.0, 0.0], dtype=x.dtype)).all()) else r * float("nan")

    nb = TorchResidualBridge(bad, 3, N_T, 2 * N_T)
    with pytest.raises(ValueError, match="non-finite"):
        solve(nb, x0, args, method=method, rtol=1e-8, atol=0.0, max_steps=100, damping=damping)
    assert nb._x0_jacobian is None


def test_a_failing_eager_jacobian_records_no_value_evaluation():
    """Where the eager Jacobian at x0 fails, the typed error comes from the residual's own check,
    which is not recorded as an evaluation (the hook sees none)."""
    seen = []
    b = TorchResidualBridge(lambda x, a: exp_residual(x, a).float(), 3, N_T, 2 * N_T,
                            on_eval=lambda x, a, r, kind: seen.append(kind))
    with pytest.raises(TypeError, match="float64"):
        solve(b, [1.0, 1.0, 0.0], exp_args(), damping="scaled")
    assert seen == []
