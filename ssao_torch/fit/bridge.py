"""Torch → JAX bridge: solve a torch least-squares residual with optimistix.

A torch residual ``r(x, args) -> (N,)`` (``x``: ``(P,)`` parameters, ``args``: ``(A,)`` fixed
data, everything float64) is wrapped **once** as a JAX function :attr:`TorchResidualBridge.fn`:

* the primal is a :func:`jax.pure_callback` that hands ``x``/``args`` to torch through DLPack
  (no copy on CPU), calls ``residual`` under ``torch.no_grad()`` and hands ``r`` back (detached
  first: a tensor that requires grad cannot be exported);
* the derivative is a :func:`jax.custom_jvp` whose tangent is ``J @ t``, with
  ``J = torch.func.jacfwd(residual)(x, args)`` ``(N, P)`` (or :func:`jacobian_double_vjp` /
  ``torch.func.jacrev``, see ``jac_mode``) computed by *one* callback that returns ``r`` and ``J``
  together. Because the tangent is linear in ``t`` and ``J`` is a primal output,
  JAX can also transpose it, so ``jax.jacfwd``, ``jax.jacrev``, ``jax.grad``, ``jax.linearize``
  and ``jax.vmap`` all work, and so does every optimistix solver (forward-mode
  Levenberg–Marquardt / Gauss–Newton as well as reverse-mode BFGS). ``P`` is small (3–4 SSAO
  parameters), so forward-mode ``J`` costs about ``P`` residual evaluations, vectorised by vmap.

:func:`solve` runs ``optimistix.least_squares`` (``"levenberg_marquardt"``, ``"gauss_newton"``) or
``optimistix.minimise`` on ``0.5·sum(r²)`` (``"bfgs"``: optimistix's BFGS started from the
Gauss–Newton inverse Hessian ``(J₀ᵀJ₀)⁻¹`` instead of the identity, with a scale-invariant update
test, :class:`_BFGS`, so that it does not depend on the scale of ``r``). A Ctrl-C during a solve
comes back as a plain ``KeyboardInterrupt`` (see :func:`_interrupt_guard`). The jitted solve is built once per
(method, rtol, atol, max_steps) and cached on the bridge, so repeated solves with the same shapes
never retrace or recompile (:attr:`TorchResidualBridge.n_traces` counts traces).

The solver itself (a ``P``-dimensional problem) always runs on JAX's CPU device: the callbacks
receive host arrays anyway, so nothing hops between devices inside the loop. Put large fixed data
(G-buffers, target images) in the residual's closure as torch tensors on their device rather than
in ``args``: ``args`` is copied into JAX once per solve and handed to every callback.

Importing this module enables ``jax_enable_x64`` (the bridge works in float64 only). ``import
ssao_torch`` does not import this module: jax/optimistix are the optional ``[jax]`` extra.

Example:
    >>> import torch
    >>> from ssao_torch.fit.bridge import TorchResidualBridge, solve
    >>> def residual(x, args):   # Rosenbrock: optimum x = (a, a**2)
    ...     a, b = args[0], args[1]
    ...     return torch.stack([b * (x[1] - x[0] ** 2), a - x[0]])
    >>> bridge = TorchResidualBridge(residual, n_params=2, n_residuals=2, n_args=2)
    >>> sol = solve(bridge, [-1.2, 1.0], [1.0, 10.0], method="levenberg_marquardt")
    >>> sol.result, [round(float(v), 6) for v in sol.x]
    ('successful', [1.0, 1.0])
"""
from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from types import MappingProxyType

# If this is the first JAX import and JAX has a GPU backend, don't let it grab 75 % of the GPU
# memory that torch (which evaluates the residual) needs. No effect if JAX is already initialised.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import lineax as lx  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402
import torch  # noqa: E402
from jax.custom_derivatives import SymbolicZero  # noqa: E402

from .._checks import check_choice, check_int, check_positive  # noqa: E402
from .config import LM_DAMPINGS  # noqa: E402  (how LM sets its damping: solve()'s ``damping``; config is JAX-free)

__all__ = [
    "TorchResidualBridge",
    "BridgeSolution",
    "BridgeSolveError",
    "solve",
    "jacobian_double_vjp",
    "gauss_newton_inverse_hessian",
    "lm_step_size0",
    "METHODS",
    "JAC_MODES",
    "HESSIAN_INITS",
    "LM_DAMPINGS",
    "LM_DAMPING_TAU",
]

#: Solver names accepted by :func:`solve`.
METHODS = ("levenberg_marquardt", "gauss_newton", "bfgs")
#: Jacobian strategies accepted by :class:`TorchResidualBridge` (``jac_mode``).
JAC_MODES = ("jacfwd", "double_vjp", "jacrev")
#: Initial inverse Hessians of ``method="bfgs"`` accepted by :func:`solve` (``hessian_init``).
HESSIAN_INITS = ("gauss_newton", "identity")
#: ``damping="scaled"``: ``λ₀ = LM_DAMPING_TAU · max diag(J₀ᵀJ₀)`` (Madsen, Nielsen & Tingleff,
#: "Methods for non-linear least squares problems", 2004, §3.2: τ = 1e-6 … 1 by how good ``x0`` is;
#: 1e-3 is their default for a start of unknown quality).
LM_DAMPING_TAU = 1e-3
#: BFGS updates the inverse Hessian only when ``s·y > BFGS_MIN_COS·|s|·|y|`` (scale-invariant).
BFGS_MIN_COS = 1e-8

# optimistix.RESULTS index -> name ("successful", "nonlinear_max_steps_reached", ...).
_RESULT_NAMES = MappingProxyType({int(item._value): name for name, item in optx.RESULTS._name_to_item.items()})


def _check_int(value, name: str) -> int:
    return check_int(value, name, minimum=1)


def _as_vector(value, name: str, size: int) -> np.ndarray:
    """``value`` (array-like, torch tensor or jax array) → contiguous float64 numpy ``(size,)``."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    try:
        arr = np.asarray(value)
    except Exception as exc:  # pragma: no cover - exotic inputs
        raise TypeError(f"{name}: expected an array-like of shape ({size},), got {type(value).__name__}") from exc
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name}: expected a real float array of shape ({size},), got dtype {arr.dtype}")
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected shape ({size},), got {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite values, got {arr.tolist()}")
    return arr


def _fmt(x: torch.Tensor) -> str:
    return np.array2string(x.detach().cpu().numpy(), precision=6, separator=", ", threshold=8)


def jacobian_double_vjp(f: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(r, J)`` of ``f: (P,) → (N,)`` at ``x`` by forward mode built from reverse passes.

    ``g(u) = Jᵀu`` (one backward pass with ``create_graph``) is linear in ``u``, so
    ``∂⟨g(u), e_j⟩/∂u = J e_j``: the ``P`` columns come from ``P`` double-backward passes, batched
    into one with ``is_grads_batched`` when every op has a batching rule (else a loop). Works for
    ops that have double backward but no forward-mode derivative.

    Args:
        f: ``x (P,) -> r (N,)``. x: ``(P,)`` point (detached and cloned internally).

    Returns:
        ``r``: ``(N,)`` and ``J``: ``(N, P)``, both detached, dtype/device of ``f``'s output.

    Example:
        >>> r, J = jacobian_double_vjp(lambda x: torch.stack([x[0] * x[1], x[1] ** 2]), torch.tensor([2.0, 3.0]))
        >>> J
        tensor([[3., 2.],
                [0., 6.]])
    """
    with torch.enable_grad():
        x1 = x.detach().clone().requires_grad_(True)
        r = f(x1)
        P = x1.shape[0]
        if not r.requires_grad:  # r does not depend on x
            return r.detach(), torch.zeros(r.shape[0], P, dtype=r.dtype, device=r.device)
        u = torch.zeros_like(r, requires_grad=True)
        (g,) = torch.autograd.grad(r, x1, u, create_graph=True, allow_unused=True)
        if g is None or not g.requires_grad:  # r independent of x, or J^T u independent of u
            return r.detach(), torch.zeros(r.shape[0], P, dtype=r.dtype, device=r.device)
        eye = torch.eye(P, dtype=g.dtype, device=g.device)
        try:  # all P columns in one vmapped double-backward pass
            (jt,) = torch.autograd.grad(g, u, eye, is_grads_batched=True, retain_graph=True, allow_unused=True)
            cols = list(jt) if jt is not None else [torch.zeros_like(r)] * P
        except RuntimeError:  # an op without a batching rule: one pass per column
            cols = []
            for j in range(P):
                (c,) = torch.autograd.grad(g, u, eye[j], retain_graph=j < P - 1, allow_unused=True)
                cols.append(torch.zeros_like(r) if c is None else c)
    return r.detach(), torch.stack(cols, dim=1).detach()


def _as_jacobian(jac) -> np.ndarray:
    """``jac`` as a float64 ``(N, P)`` array; ``TypeError``/``ValueError`` naming ``jac`` otherwise."""
    try:
        J = np.asarray(jac, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"jac: expected a real (N, P) array, got {type(jac).__name__}") from exc
    if J.ndim != 2:
        raise ValueError(f"jac: expected shape (N, P), got {J.shape}")
    return J


def gauss_newton_inverse_hessian(jac, *, damping: float = 1e-8) -> np.ndarray:
    """``(JᵀJ + λI)⁻¹`` ``(P, P)``: the Gauss–Newton inverse Hessian of ``0.5·|r|²`` from ``J (N, P)``.

    ``λ = damping · trace(JᵀJ) / P`` (relative, so the result is invariant to the scale of ``r``
    up to the factor ``1/scale²`` it should carry) keeps it positive definite when a parameter has
    no effect. A ``J`` that is non-finite or all zero gives the identity (optimistix's default).

    Example:
        >>> gauss_newton_inverse_hessian(np.array([[2.0, 0.0], [0.0, 0.1]]), damping=0.0)
        array([[  0.25,   0.  ],
               [  0.  , 100.  ]])
    """
    J = _as_jacobian(jac)
    P = J.shape[1]
    A = J.T @ J
    tr = float(np.trace(A))
    if not np.isfinite(A).all() or not tr > 0:
        return np.eye(P)
    w, V = np.linalg.eigh(0.5 * (A + A.T))
    w = np.clip(w, 0.0, None) + damping * tr / P + np.finfo(np.float64).tiny
    return (V / w) @ V.T


class _BFGS(optx.AbstractBFGS):
    """``optimistix.BFGS`` (inverse-Hessian form, Newton descent, backtracking Armijo) with two
    changes that make it independent of the scale of the objective.

    * ``hessian_inv0``: the initial inverse Hessian (``optimistix.BFGS`` always starts from the
      identity). :func:`solve` passes the Gauss–Newton one, ``(J₀ᵀJ₀ + λI)⁻¹`` at ``x0``, so the
      first step is a Gauss–Newton step and the updates only refine the curvature.
    * The update is skipped unless ``s·y > min_cos·|s|·|y|`` (``s`` the step, ``y`` the change of
      the gradient): optimistix tests ``s·y > eps`` with an *absolute* ``eps = 2.2e-16``, which for
      an objective of size 1e-5 accepts updates whose curvature is pure noise.

    Why it matters (the SSAO fit, ``0.5·MSE`` ≈ 1e-3 … 1e-7, Hessian eigenvalues ≈ 1e-2 … 1e-6):
    from the identity, BFGS spent ~20 rank-two updates learning a scale that is off by 10²–10⁵,
    many of them from tiny, poorly aligned Armijo steps (cos(s, y) ≈ 0.02–0.2), until the inverse
    Hessian had an eigenvalue ~5·10⁴ along the radius–bias valley; one step along it left the basin,
    the next trial jumped 40 units (to the ``THETA_MAX`` clamp) and the rest of the step budget went
    into halving it. Each of those updates amplifies differences in the last bits of the loss, so
    where the run ended depended on the CPU's SIMD code path (``ATEN_CPU_CAPABILITY``).
    """

    rtol: float
    atol: float
    norm: Callable
    use_inverse: bool
    descent: optx.NewtonDescent
    search: optx.BacktrackingArmijo
    verbose: Callable
    hessian_inv0: jax.Array
    min_cos: float

    def __init__(self, rtol: float, atol: float, hessian_inv0, min_cos: float = BFGS_MIN_COS):
        self.rtol = rtol
        self.atol = atol
        self.norm = optx.max_norm
        self.use_inverse = True
        self.descent = optx.NewtonDescent(linear_solver=lx.Cholesky())
        self.search = optx.BacktrackingArmijo()
        self.verbose = lambda **kwargs: None
        self.hessian_inv0 = hessian_inv0
        self.min_cos = min_cos

    def init_hessian(self, y, f, grad):
        op = lx.PyTreeLinearOperator(jnp.asarray(self.hessian_inv0, dtype=y.dtype), jax.eval_shape(lambda: y),
                                     lx.positive_semidefinite_tag)
        return optx.FunctionInfo.EvalGradHessianInv(f, grad, op), None

    def update_hessian(self, y, y_eval, f_info, f_eval_info, hessian_update_state):
        new, state = super().update_hessian(y, y_eval, f_info, f_eval_info, hessian_update_state)
        s = y_eval - y
        dg = f_eval_info.grad - f_info.grad
        ok = jnp.dot(s, dg) > self.min_cos * jnp.linalg.norm(s) * jnp.linalg.norm(dg)
        keep = optx.FunctionInfo.EvalGradHessianInv(new.f, new.grad, f_info.hessian_inv)
        return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, keep), state


class _ScaledTrustRegion(optx.ClassicalTrustRegion):
    """``optimistix.ClassicalTrustRegion`` whose first step size (the inverse damping ``1/λ₀`` of
    :class:`_LevenbergMarquardt`) is a field instead of the constant 1 (a traced array: one
    compiled solver serves every ``λ₀``)."""

    step_size0: jax.Array = 1.0

    def init(self, y, f_info_struct):
        state = super().init(y, f_info_struct)
        return eqx.tree_at(lambda s: s.step_size, state, jnp.asarray(self.step_size0, dtype=state.step_size.dtype))


class _LevenbergMarquardt(optx.AbstractGaussNewton):
    """``optimistix.LevenbergMarquardt`` (damped Newton descent with QR, classical trust region)
    started from the damping ``λ₀ = 1 / step_size0`` instead of optimistix's ``λ₀ = 1``.

    Why (the SSAO fit): ``λ₀ = 1`` is an absolute damping, but ``JᵀJ`` of ``r = e/√N`` is ~1e-2 …
    1e-4 on the demo, so the first steps were gradient steps 10²–10⁴ too short, and the trust region
    grew only 3.5× per accepted step: 5 of the 9 Jacobian evaluations to within 1 % of the best loss
    went into growing it. :func:`solve` passes ``λ₀ = τ · max diag(J₀ᵀJ₀)`` (:data:`LM_DAMPING_TAU`,
    the classical scale-invariant start), from the Jacobian at ``x0`` it evaluates anyway.
    """

    rtol: float
    atol: float
    norm: Callable
    descent: optx.DampedNewtonDescent
    search: _ScaledTrustRegion
    verbose: Callable

    def __init__(self, rtol: float, atol: float, step_size0):
        self.rtol = rtol
        self.atol = atol
        self.norm = optx.max_norm
        self.descent = optx.DampedNewtonDescent(linear_solver=lx.QR())
        self.search = _ScaledTrustRegion(step_size0=step_size0)
        self.verbose = lambda **kwargs: None


def lm_step_size0(jac, *, tau: float = LM_DAMPING_TAU) -> float:
    """``1/λ₀`` with ``λ₀ = tau · max diag(JᵀJ)`` from ``J (N, P)`` (1.0, optimistix's own start,
    if ``J`` is non-finite or all zero).

    Example:
        >>> lm_step_size0(np.array([[2.0, 0.0], [0.0, 0.1]]), tau=1e-3)
        250.0
    """
    J = _as_jacobian(jac)
    d = float(np.max(np.einsum("np,np->p", J, J))) if J.size else 0.0
    if not (math.isfinite(d) and d > 0):
        return 1.0
    s = 1.0 / (tau * d)
    return s if math.isfinite(s) else 1.0


class TorchResidualBridge:
    r"""Wraps a torch residual ``r(x, args) -> (N,)`` float64 as a JAX function, built ONCE.

    Args:
        residual: ``residual(x, args) -> r`` with ``x``: ``(P,)`` float64 tensor (the parameters),
            ``args``: ``(A,)`` float64 tensor (fixed data, not differentiated) and ``r``: ``(N,)``
            float64 tensor. Both inputs live on ``device``. It must be traceable by
            ``torch.func`` (no in-place writes into ``x``, no ``.item()`` on ``x``-dependent
            values) so that ``torch.func.jacfwd`` (or ``jacrev``) can differentiate it.
        n_params: ``P``. n_residuals: ``N``. n_args: ``A`` (default 1).
        device: torch device the residual runs on (default CPU). JAX hands the callback host
            arrays; they are moved there and ``r``/``J`` are moved back.
        jac_mode: how ``J`` is computed in torch. ``"jacfwd"`` (default): ``torch.func.jacfwd``,
            ``P`` vmapped forward-mode passes, best for few parameters. ``"double_vjp"``: forward
            mode built from reverse mode (``g(u) = Jᵀu`` is linear in ``u``, so ``∂⟨g, e_j⟩/∂u =
            J e_j``): one forward, one ``create_graph`` backward and ``P`` (batched) double-backward
            passes; for ops with double backward but no forward-mode rule (e.g. ``grid_sample``)
            or custom ``autograd.Function``\ s without ``jvp``. ``"jacrev"``:
            ``torch.func.jacrev``, ``N`` vmapped backward passes (only for small ``N``).
        on_nonfinite: what a callback does when ``r`` or ``J`` has NaN/inf at an iterate.
            ``"raise"`` (default): raise ``ValueError`` naming ``residual`` (:func:`solve`
            re-raises it). ``"reject"``: hand the non-finite values to the solver, whose trust
            region (Levenberg–Marquardt) or line search (BFGS) rejects the trial point and steps
            back, and count it in :attr:`n_nonfinite`; :func:`solve` still reports
            ``result="nonfinite"`` if the *final* iterate or loss is non-finite (never silent).
            Plain Gauss–Newton always accepts its step, so it cannot recover this way. The
            eager check at ``x0`` in :func:`solve`/:meth:`check` raises in both modes.
        on_eval: optional hook ``on_eval(x, args, r, kind)`` called after every checked torch
            evaluation (``kind`` = ``"value"`` or ``"jacobian"``; ``x`` ``(P,)``, ``r`` ``(N,)``),
            e.g. to record a loss history. Also an attribute, so it can be swapped between solves.
        jacobian: optional ``jacobian(x, args) -> (r, J)`` (``(N,)`` and ``(N, P)`` float64 torch
            tensors) that replaces ``jac_mode``'s automatic differentiation: the caller builds the
            Jacobian its own way (e.g. from a kernel's per-pixel derivatives, or columns computed in
            float32 and cast), and the bridge hands it to optimistix once per solver step. It gets
            the same checks (type, shape, finiteness) and counts as a Jacobian evaluation; ``r``
            must be ``residual(x, args)``. Also an attribute (``None``: use ``jac_mode``).

    Attributes:
        fn: ``fn(x, args) -> r``: ``(P,)``, ``(A,)`` → ``(N,)`` float64 JAX function (a thin
            shape-checking wrapper around a :func:`jax.custom_jvp` over ``x``). Differentiating
            with respect to ``args`` raises ``TypeError``. Errors raised inside the torch callback
            (bad output, NaN) surface from a direct ``fn`` call as ``jax.errors.JaxRuntimeError``
            carrying the message; :func:`solve` re-raises the original typed error, and
            :meth:`check` raises it eagerly.
        n_calls: torch residual evaluations made through ``fn``'s primal callback.
        n_jac_calls: Jacobian evaluations (each also returns ``r``) made through ``fn``'s tangent.
        n_nonfinite: callback evaluations that returned non-finite values (``"reject"`` mode).
        n_traces: how many times a cached jitted solve was traced (a second :func:`solve` with the
            same method, tolerances, ``max_steps`` and shapes does not increase it).
        last_error: the exception raised in the most recent failing callback, else ``None``.
    """

    def __init__(
        self,
        residual: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        n_params: int,
        n_residuals: int,
        n_args: int = 1,
        *,
        device: torch.device | str | None = None,
        jac_mode: str = "jacfwd",
        on_nonfinite: str = "raise",
        on_eval: Callable[[torch.Tensor, torch.Tensor, torch.Tensor, str], None] | None = None,
        jacobian: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]] | None = None,
    ):
        if not callable(residual):
            raise TypeError(f"residual: expected a callable residual(x, args) -> (N,) tensor, got {type(residual).__name__}")
        self.residual = residual
        self.n_params = _check_int(n_params, "n_params")
        self.n_residuals = _check_int(n_residuals, "n_residuals")
        self.n_args = _check_int(n_args, "n_args")
        try:
            self.device = torch.device("cpu" if device is None else device)
        except (RuntimeError, TypeError) as exc:
            raise ValueError(f"device: expected a torch device, got {device!r}") from exc
        self.jac_mode = check_choice(jac_mode, "jac_mode", JAC_MODES)
        self.on_nonfinite = check_choice(on_nonfinite, "on_nonfinite", ("raise", "reject"))
        if on_eval is not None and not callable(on_eval):
            raise TypeError(f"on_eval: expected a callable on_eval(x, args, r, kind) or None, got {type(on_eval).__name__}")
        self.on_eval = on_eval
        if jacobian is not None and not callable(jacobian):
            raise TypeError(f"jacobian: expected a callable jacobian(x, args) -> (r, J) or None, got {type(jacobian).__name__}")
        self.jacobian = jacobian
        jax.config.update("jax_enable_x64", True)

        self.n_calls = 0
        self.n_jac_calls = 0
        self.n_traces = 0
        self.n_nonfinite = 0
        self._nonfinite_seen = False
        self.last_error: BaseException | None = None
        self._sigint_pending = False  # a Ctrl-C arrived during solve() (see _interrupt_guard)
        self._sigint_calls = 0  # SIGINT handler calls during solve()
        self._wakeup_fd: int | None = None  # read end of the signal wake-up pipe during solve()
        self._solvers: dict[tuple, Callable] = {}
        # (x0 bytes, args bytes, r, J) from solve()'s eager evaluation at x0, consumed by the first
        # Jacobian callback (a hit when the solver asks at x0 itself); cleared when solve() ends
        self._x0_jacobian: tuple | None = None

        P, N = self.n_params, self.n_residuals
        r_struct = jax.ShapeDtypeStruct((N,), jnp.float64)
        j_struct = jax.ShapeDtypeStruct((N, P), jnp.float64)

        @jax.custom_jvp
        def _core(x, args):
            return jax.pure_callback(self._primal_callback, r_struct, x, args, vmap_method="sequential")

        def _core_jvp(primals, tangents):
            x, args = primals
            tx, targs = tangents
            if not isinstance(targs, SymbolicZero):
                raise TypeError(
                    "args: TorchResidualBridge.fn is not differentiable with respect to args "
                    "(fixed data); differentiate with respect to x only"
                )
            r, jac = jax.pure_callback(self._jac_callback, (r_struct, j_struct), x, args, vmap_method="sequential")
            if isinstance(tx, SymbolicZero):
                return r, jnp.zeros_like(r)
            return r, jac @ tx

        _core.defjvp(_core_jvp, symbolic_zeros=True)
        self._core = _core

        def fn(x, args):
            """``(P,)`` float64 parameters, ``(A,)`` float64 args → ``(N,)`` float64 residual."""
            x = jnp.asarray(x, dtype=jnp.float64)
            args = jnp.asarray(args, dtype=jnp.float64)
            if x.shape != (P,):
                raise ValueError(f"x: expected shape ({P},), got {tuple(x.shape)}")
            if args.shape != (self.n_args,):
                raise ValueError(f"args: expected shape ({self.n_args},), got {tuple(args.shape)}")
            return _core(x, args)

        self.fn = fn
        self._loss = lambda x, args: 0.5 * jnp.sum(fn(x, args) ** 2)

    # ---------------------------------------------------------------- torch side (callbacks)
    def _to_torch(self, a) -> torch.Tensor:
        # jax CPU array -> torch tensor sharing memory (DLPack), then onto the residual's device.
        t = torch.from_dlpack(a)
        if t.device != self.device or t.dtype != torch.float64:
            t = t.to(device=self.device, dtype=torch.float64)
        return t

    @staticmethod
    def _to_numpy(t: torch.Tensor) -> np.ndarray:
        # torch -> numpy through DLPack (no copy on CPU); detach first: grad tensors can't export.
        return np.from_dlpack(t.detach().cpu().contiguous())

    def _check_output(self, r, x: torch.Tensor, *, strict: bool | None = None) -> torch.Tensor:
        if not isinstance(r, torch.Tensor):
            raise TypeError(f"residual: expected residual(x, args) to return a torch.Tensor, got {type(r).__name__}")
        if r.dtype != torch.float64:
            raise TypeError(f"residual: expected residual(x, args) to return float64, got dtype {r.dtype}")
        if tuple(r.shape) != (self.n_residuals,):
            raise ValueError(
                f"residual: expected residual(x, args) of shape ({self.n_residuals},) (n_residuals), "
                f"got {tuple(r.shape)}"
            )
        if not bool(torch.isfinite(r.detach()).all()):
            bad = ~torch.isfinite(r.detach())
            if strict is False:
                self._nonfinite_seen = True
                return r
            raise ValueError(
                f"residual: expected finite values, got {int(bad.sum())} non-finite entries of "
                f"{self.n_residuals} at x = {_fmt(x)}{self._hint(strict)}"
            )
        return r

    @staticmethod
    def _hint(strict: bool | None) -> str:
        if strict is None:  # eager check at a user-given point: nothing a solver could reject
            return ""
        return " during the solve (pass on_nonfinite='reject' to TorchResidualBridge to let the solver reject such trial points)"

    def _eval_torch(self, x: torch.Tensor, args: torch.Tensor, *, strict: bool | None = None) -> torch.Tensor:
        # strict: True = raise on NaN (callback, "raise" mode), False = pass NaN on ("reject"
        # mode), None = raise, without the on_nonfinite hint (eager check at a user-given x).
        with torch.no_grad():
            r = self._check_output(self.residual(x, args), x, strict=strict)
        if self.on_eval is not None:
            self.on_eval(x, args, r, "value")
        return r

    def _jac_torch(
        self, x: torch.Tensor, args: torch.Tensor, *, strict: bool | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        def f(x_):
            r = self.residual(x_, args)
            return r, r

        if self.jacobian is not None:  # the caller's own Jacobian (checked below like the others)
            out = self.jacobian(x, args)
            if not (isinstance(out, tuple) and len(out) == 2):
                raise TypeError(f"jacobian: expected jacobian(x, args) to return a tuple (r, J), got {type(out).__name__}")
            r, jac = out
            if isinstance(jac, torch.Tensor) and jac.dtype != torch.float64:
                raise TypeError(f"jacobian: expected J of dtype float64, got {jac.dtype}")
            return self._checked_jac(x, args, r, jac, strict)
        try:
            if self.jac_mode == "double_vjp":
                r, jac = jacobian_double_vjp(lambda x_: self.residual(x_, args), x)
            else:
                transform = torch.func.jacfwd if self.jac_mode == "jacfwd" else torch.func.jacrev
                jac, r = transform(f, has_aux=True)(x)
        except (RuntimeError, NotImplementedError) as exc:
            other = "double_vjp" if self.jac_mode == "jacfwd" else "jacfwd"
            raise RuntimeError(
                f"residual: jac_mode={self.jac_mode!r} could not differentiate the residual ({exc}). "
                f"It must be differentiable by torch (for jacfwd/jacrev: torch.func-traceable, no "
                f"in-place writes into x, no .item()/.numpy() on x-dependent values); if an op "
                f"lacks this AD mode, try jac_mode={other!r}"
            ) from exc
        return self._checked_jac(x, args, r, jac, strict)

    def _checked_jac(self, x, args, r, jac, strict):
        who = "residual" if self.jacobian is None else "jacobian"
        r = self._check_output(r, x, strict=strict)
        if not isinstance(jac, torch.Tensor) or tuple(jac.shape) != (self.n_residuals, self.n_params):
            got = tuple(jac.shape) if isinstance(jac, torch.Tensor) else type(jac).__name__
            raise ValueError(f"{who}: expected a Jacobian of shape ({self.n_residuals}, {self.n_params}), got {got}")
        if not bool(torch.isfinite(jac.detach()).all()):
            bad = ~torch.isfinite(jac.detach())
            if strict is False:
                self._nonfinite_seen = True
                if self.on_eval is not None:
                    self.on_eval(x, args, r, "jacobian")
                return r, jac
            raise ValueError(
                f"{who}: expected a finite Jacobian, got {int(bad.sum())} non-finite entries at "
                f"x = {_fmt(x)}{self._hint(strict)}"
            )
        if self.on_eval is not None:
            self.on_eval(x, args, r, "jacobian")
        return r, jac

    def _check_interrupt(self) -> None:
        # the wake-up pipe sees a SIGINT even where Python's handler cannot run (see _interrupt_guard)
        if self._wakeup_fd is not None and not self._sigint_pending:
            try:
                data = os.read(self._wakeup_fd, 512)
            except OSError:  # BlockingIOError: nothing arrived
                data = b""
            if int(signal.SIGINT) in data:
                self._sigint_pending = True
        if self._sigint_pending:
            raise KeyboardInterrupt

    def _run_torch(self, fn, *a, **kw):
        # one torch evaluation between two safe points for a deferred Ctrl-C (see _interrupt_guard)
        self._check_interrupt()
        out = fn(*a, **kw)
        self._check_interrupt()
        return out

    def _primal_callback(self, x, args):
        try:
            self.n_calls += 1
            self._nonfinite_seen = False
            r = self._run_torch(self._eval_torch, self._to_torch(x), self._to_torch(args),
                                strict=self.on_nonfinite == "raise")
            self.n_nonfinite += self._nonfinite_seen
            return self._to_numpy(r)
        except BaseException as exc:  # KeyboardInterrupt included: solve() re-raises it
            self.last_error = exc
            raise

    def _jac_callback(self, x, args):
        cached, self._x0_jacobian = self._x0_jacobian, None
        if cached is not None:  # solve()'s eager Jacobian at x0: the solver's first one reuses it
            xb, ab, r, jac = cached
            if np.asarray(x, dtype=np.float64).tobytes() == xb and np.asarray(args, dtype=np.float64).tobytes() == ab:
                return r, jac
        try:
            self.n_jac_calls += 1
            self._nonfinite_seen = False
            r, jac = self._run_torch(self._jac_torch, self._to_torch(x), self._to_torch(args),
                                     strict=self.on_nonfinite == "raise")
            self.n_nonfinite += self._nonfinite_seen
            return self._to_numpy(r), self._to_numpy(jac)
        except BaseException as exc:
            self.last_error = exc
            raise

    # ---------------------------------------------------------------- public helpers
    def check(self, x, args) -> tuple[np.ndarray, np.ndarray]:
        """Evaluate the torch residual and its Jacobian eagerly (not through JAX, not counted).

        Args:
            x: ``(P,)`` parameters; args: ``(A,)`` fixed data (array-likes, torch or jax arrays).

        Returns:
            ``(r, J)``: numpy float64 ``(N,)`` and ``(N, P)``.

        Raises:
            ValueError/TypeError naming ``x``/``args`` (bad input) or ``residual`` (wrong output
            type, dtype, length, or non-finite residual/Jacobian).
        """
        xt = torch.from_numpy(_as_vector(x, "x", self.n_params)).to(self.device)
        at = torch.from_numpy(_as_vector(args, "args", self.n_args)).to(self.device)
        self._eval_torch(xt, at)  # primal path (catches output errors with a clear message first)
        r, jac = self._jac_torch(xt, at)
        return self._to_numpy(r).copy(), self._to_numpy(jac).copy()

    def _solver_fn(self, method: str, rtol: float, atol: float, max_steps: int,
                   damping: str = "trust_region") -> Callable:
        key = (method, rtol, atol, max_steps, damping if method == "levenberg_marquardt" else None)
        cached = self._solvers.get(key)
        if cached is not None:
            return cached
        def run(x0, args, hessian_inv0, step_size0):
            self.n_traces += 1  # Python side effect: runs only while tracing
            if method == "bfgs":
                solver = _BFGS(rtol=rtol, atol=atol, hessian_inv0=hessian_inv0)
                sol = optx.minimise(self._loss, solver, x0, args, max_steps=max_steps, throw=False)
            else:
                if method == "gauss_newton":
                    solver = optx.GaussNewton(rtol=rtol, atol=atol)
                elif damping == "trust_region":
                    solver = optx.IndirectLevenbergMarquardt(rtol=rtol, atol=atol)
                elif damping == "scaled":
                    solver = _LevenbergMarquardt(rtol=rtol, atol=atol, step_size0=step_size0)
                else:
                    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
                sol = optx.least_squares(self.fn, solver, x0, args, max_steps=max_steps, throw=False)
            return sol.value, sol.result._value, sol.stats["num_steps"]

        jitted = jax.jit(run)
        self._solvers[key] = jitted
        return jitted

    def __repr__(self) -> str:
        return (
            f"TorchResidualBridge(n_params={self.n_params}, n_residuals={self.n_residuals}, "
            f"n_args={self.n_args}, device={self.device}, "
            f"jac_mode={'custom' if self.jacobian is not None else self.jac_mode!r}, "
            f"on_nonfinite={self.on_nonfinite!r})"
        )


class _DropReraised(logging.Filter):
    """Drops JAX's ``"jax.pure_callback failed"`` log record (with the callback's traceback) for
    the exception :func:`solve` re-raises itself: the caller gets it once, typed, and nothing is
    printed on the way."""

    def __init__(self, bridge: "TorchResidualBridge"):
        super().__init__()
        self.bridge = bridge

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not (exc is not None and exc is self.bridge.last_error)


def _run_pending_signal_handlers() -> None:
    """Run Python's signal handlers for signals that already arrived (``PyErr_CheckSignals``)."""
    import ctypes

    ctypes.pythonapi.PyErr_CheckSignals()  # raises what a handler raises


@contextlib.contextmanager
def _interrupt_guard(bridge: "TorchResidualBridge"):
    """What :func:`solve` runs under, so that Ctrl-C always ends it as a plain
    ``KeyboardInterrupt``, promptly, with no traceback printed or logged.

    A ``KeyboardInterrupt`` raised in a callback is recorded in ``last_error`` and re-raised by
    :func:`solve` once XLA has unwound (JAX's log of it is dropped, :class:`_DropReraised`). But
    Python's default SIGINT handler raises at whatever bytecode runs next: in JAX's callback
    machinery outside our callback (it came back as a ``JaxRuntimeError`` with a logged
    traceback), in a gc callback ("Exception ignored", and the interrupt is *lost*) or half-way
    through a first-call compile (a ``SystemError``). And XLA may run the callbacks where CPython
    does not run signal handlers at all (``pthread_self()`` differs from the main thread's, so
    the handler only ran after the whole solve). So while the solve runs (main thread; default
    handler or another deferring one, e.g. :func:`ssao_torch.fit.fit`'s):

    * SIGINT only sets a flag, and a signal wake-up pipe (:func:`signal.set_wakeup_fd`, written
      by CPython's C-level handler on any thread) records it too;
    * both are checked at safe points — before and after every torch evaluation, after the
      solve — which raise ``KeyboardInterrupt`` there;
    * a second SIGINT (handler called twice) raises at once, not waiting for the evaluation.
    """
    flt = _DropReraised(bridge)
    jax_log = logging.getLogger("jax._src.callback")
    jax_log.addFilter(flt)
    old_handler = pipe = None
    current = signal.getsignal(signal.SIGINT)
    if (threading.current_thread() is threading.main_thread()
            and (current is signal.default_int_handler or getattr(current, "_ssao_deferring", False))):
        bridge._sigint_calls = 0

        def on_sigint(signum, frame):
            bridge._sigint_calls += 1
            bridge._sigint_pending = True
            if bridge._sigint_calls > 1:  # pressed again: don't wait for the evaluation to finish
                raise KeyboardInterrupt

        on_sigint._ssao_deferring = True
        old_handler = signal.signal(signal.SIGINT, on_sigint)
        try:
            r, w = os.pipe()
            os.set_blocking(r, False)
            os.set_blocking(w, False)
            old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
            if old_fd != -1:  # someone else's (an asyncio loop): leave it to them
                signal.set_wakeup_fd(old_fd)
                os.close(r)
                os.close(w)
            else:
                pipe = (r, w)
                bridge._wakeup_fd = r
        except (OSError, ValueError):
            pipe = None

    def restore() -> tuple[bool, bool]:  # (a SIGINT arrived, one arrived twice)
        seen = again = False
        if old_handler is not None:
            try:  # a late handler call for a SIGINT seen through the pipe runs now, still ours
                _run_pending_signal_handlers()
            except KeyboardInterrupt:
                again = True
            seen = bridge._sigint_calls > 0
            signal.signal(signal.SIGINT, old_handler)
        if pipe is not None:
            try:
                seen = seen or int(signal.SIGINT) in os.read(pipe[0], 512)
            except OSError:
                pass
            signal.set_wakeup_fd(-1)
            bridge._wakeup_fd = None
            for fd in pipe:
                os.close(fd)
        jax_log.removeFilter(flt)
        return seen, again

    try:
        yield
    except BaseException:
        if restore()[1]:
            raise KeyboardInterrupt from None
        raise
    if any(restore()):  # a Ctrl-C that arrived at the very end of the solve is not dropped
        raise KeyboardInterrupt


@dataclass(frozen=True)
class BridgeSolution:
    """Outcome of :func:`solve`.

    Attributes:
        x: ``(P,)`` float64 numpy array, the final iterate.
        loss: ``0.5 * sum(r(x)**2)`` at ``x`` (not divided by ``N``; the objective optimistix
            minimises), evaluated directly in torch after the solve.
        result: optimistix ``RESULTS`` name: ``"successful"`` on convergence, else e.g.
            ``"nonlinear_max_steps_reached"``, ``"nonlinear_divergence"``, ``"nonfinite"``.
        message: readable summary, with optimistix's explanation when not successful.
        steps: solver steps taken (optimistix ``stats["num_steps"]``, rejected steps included).
        n_calls / n_jac_calls: residual / Jacobian evaluations through the bridge in this solve.
        wall_time_s: wall time of the jitted solve (includes tracing + compilation the first time).
        n_nonfinite: callback evaluations in this solve that returned NaN/inf and were handed to
            the solver to reject (only with ``on_nonfinite="reject"``; else always 0).
    """

    x: np.ndarray
    loss: float
    result: str
    message: str
    steps: int
    n_calls: int
    n_jac_calls: int
    wall_time_s: float
    n_nonfinite: int = 0

    @property
    def success(self) -> bool:
        """``True`` iff ``result == "successful"``."""
        return self.result == "successful"


class BridgeSolveError(RuntimeError):
    """Raised by :func:`solve` with ``throw=True`` when the solver does not succeed.

    ``.solution`` holds the :class:`BridgeSolution` (with the final iterate and the reason).
    """

    def __init__(self, solution: BridgeSolution):
        super().__init__(solution.message)
        self.solution = solution


def solve(
    bridge: TorchResidualBridge,
    x0,
    args,
    *,
    method: str = "levenberg_marquardt",
    rtol: float = 1e-6,
    atol: float = 1e-8,
    max_steps: int = 100,
    throw: bool = False,
    hessian_init: str = "gauss_newton",
    damping: str = "trust_region",
) -> BridgeSolution:
    """Minimise ``0.5 * sum(r(x, args)**2)`` over ``x`` with an optimistix solver.

    Args:
        bridge: the :class:`TorchResidualBridge` wrapping ``r``.
        x0: ``(P,)`` initial parameters (array-like / torch / jax; converted to float64).
        args: ``(A,)`` fixed data passed to ``r`` (converted to float64).
        method: ``"levenberg_marquardt"`` / ``"gauss_newton"`` (``optimistix.least_squares`` on
            ``r``; Jacobian by forward mode through the bridge's ``J @ t``) or ``"bfgs"``
            (``optimistix.minimise`` on ``0.5·sum(r²)``; gradient by reverse mode, ``Jᵀ r``).
        rtol, atol: optimistix Cauchy termination tolerances (``>= 0``), on the parameter step
            and on the change of the residual (max-norm, relative/absolute).
        max_steps: maximum solver steps (``> 0``).
        throw: if ``True``, raise :class:`BridgeSolveError` when the result is not successful;
            otherwise return the unsuccessful :class:`BridgeSolution` (its ``message`` says why).
        hessian_init: BFGS's initial inverse Hessian (ignored by the least-squares methods).
            ``"gauss_newton"`` (default): :func:`gauss_newton_inverse_hessian` of the Jacobian at
            ``x0`` (one eager Jacobian evaluation, counted in ``n_jac_calls``), so the first step
            is a Gauss–Newton step and the result does not depend on the scale of ``r``;
            ``"identity"``: optimistix's default (a gradient step of length ``|∇f|`` first).
        damping: how Levenberg–Marquardt sets its damping ``λ`` (ignored by the other methods);
            the first two do not depend on the scale of ``r``.
            ``"trust_region"`` (default): ``optimistix.IndirectLevenbergMarquardt``: a trust region
            in ``x`` (two-norm radius, 1 at the start, grown/shrunk by the classical ratio test) and
            each step's ``λ`` found by a scalar root-find so that the step fills it — right where
            ``x``'s units mean something, as the fitter's ``θ`` (log radius, log power, …) do.
            ``"scaled"``: :class:`_LevenbergMarquardt`, ``λ₀ = τ · max diag(J₀ᵀJ₀)``
            (:data:`LM_DAMPING_TAU`, :func:`lm_step_size0`) from the Jacobian at ``x0``
            (evaluated eagerly, counted in ``n_jac_calls``; the solver's first step reuses it).
            ``"unit"``: ``optimistix.LevenbergMarquardt`` as it is, ``λ₀ = 1`` (an absolute
            damping: for a small ``r``, as the SSAO fit's ``e/√N``, the first steps are far too
            short). Measured on the SSAO fits (:mod:`ssao_torch.fit.optimizers`).

    Returns:
        :class:`BridgeSolution`.

    Raises:
        TypeError/ValueError naming the argument for bad input; the residual's typed error
        (naming ``residual``) when it returns a wrong type/dtype/length or non-finite values,
        at ``x0`` (the residual is evaluated eagerly there first, outside JAX) or at any iterate
        during the solve (including Jacobian failures: non-finite ``J``, an AD mode torch lacks).
        ``KeyboardInterrupt`` (Ctrl-C, or raised by the residual or ``on_eval``) ends the solve
        as a plain ``KeyboardInterrupt``, never as a JAX error, with nothing logged or printed
        (see :func:`_interrupt_guard`); the bridge stays usable.

    The jitted solve is cached on ``bridge`` per ``(method, rtol, atol, max_steps)``; a repeated
    call with the same settings (any ``x0``/``args`` values) reuses the compiled program.
    """
    if not isinstance(bridge, TorchResidualBridge):
        raise TypeError(f"bridge: expected a TorchResidualBridge, got {type(bridge).__name__}")
    check_choice(method, "method", METHODS)
    for name, tol in (("rtol", rtol), ("atol", atol)):
        if isinstance(tol, bool) or not isinstance(tol, (int, float, np.floating)):
            raise TypeError(f"{name}: expected a float >= 0, got {type(tol).__name__}")
        check_positive(float(tol), name, allow_zero=True)
    if rtol == 0 and atol == 0:
        raise ValueError("rtol, atol: expected at least one of them > 0, got both 0")
    max_steps = _check_int(max_steps, "max_steps")
    if not isinstance(throw, bool):
        raise TypeError(f"throw: expected a bool, got {type(throw).__name__}")
    check_choice(hessian_init, "hessian_init", HESSIAN_INITS)
    check_choice(damping, "damping", LM_DAMPINGS)
    x0_np = _as_vector(x0, "x0", bridge.n_params)
    args_np = _as_vector(args, "args", bridge.n_args)
    x0_t, args_t = torch.from_numpy(x0_np).to(bridge.device), torch.from_numpy(args_np).to(bridge.device)
    bridge.last_error = None
    bridge._sigint_pending = False
    with _interrupt_guard(bridge):  # a Ctrl-C from here on ends the solve as a plain KeyboardInterrupt
        try:
            # typed errors for a bad residual output at x0 before anything is traced. Where the
            # start needs J at x0 (BFGS's Gauss-Newton inverse Hessian, LM's scaled damping), that
            # evaluation is the check (it checks r too) and the solver's first Jacobian at x0
            # reuses it; otherwise the primal only (Jacobian errors are re-raised from the solve).
            run = bridge._solver_fn(method, float(rtol), float(atol), max_steps, damping)
            calls0, jac0, nonfinite0 = bridge.n_calls, bridge.n_jac_calls, bridge.n_nonfinite
            h0, step0 = np.eye(bridge.n_params), 1.0
            needs_jac = ((method == "bfgs" and hessian_init == "gauss_newton")
                         or (method == "levenberg_marquardt" and damping == "scaled"))
            if needs_jac:
                try:
                    r0, jac = bridge._run_torch(bridge._jac_torch, x0_t, args_t)
                except Exception:
                    # a bad output: its own typed error first (not recorded: the hook saw no evaluation)
                    hook, bridge.on_eval = bridge.on_eval, None
                    try:
                        bridge._run_torch(bridge._eval_torch, x0_t, args_t)
                    finally:
                        bridge.on_eval = hook
                    raise
                bridge.n_jac_calls += 1
                r0, jac = bridge._to_numpy(r0), bridge._to_numpy(jac)
                bridge._x0_jacobian = (x0_np.tobytes(), args_np.tobytes(), r0, jac)
                if method == "bfgs":
                    h0 = gauss_newton_inverse_hessian(jac)
                else:
                    step0 = lm_step_size0(jac)
            else:
                bridge._run_torch(bridge._eval_torch, x0_t, args_t)
            t0 = time.perf_counter()
            try:
                cpu = jax.devices("cpu")[0]  # committed inputs: the jitted solve runs on the CPU backend
                x0_j, args_j, h0_j, s0_j = (jax.device_put(a, cpu) for a in (x0_np, args_np, h0, np.float64(step0)))
                value, result_idx, steps = jax.block_until_ready(run(x0_j, args_j, h0_j, s0_j))
            except Exception as exc:
                err, bridge.last_error = bridge.last_error, None
                if err is not None:
                    raise err from exc
                if bridge._sigint_pending or "KeyboardInterrupt" in str(exc):
                    raise KeyboardInterrupt from exc  # an interrupt that XLA passed on as its own error
                raise
            wall = time.perf_counter() - t0
            bridge._check_interrupt()  # a Ctrl-C after the last callback

            x = np.array(value, dtype=np.float64)
            steps = int(steps)
            n_nonfinite = bridge.n_nonfinite - nonfinite0
            result = _RESULT_NAMES.get(int(result_idx), f"unknown({int(result_idx)})")
            reason = optx.RESULTS._index_to_message[int(result_idx)] if int(result_idx) in _RESULT_NAMES else ""
            loss = math.nan
            if np.isfinite(x).all():
                with torch.no_grad():
                    r = bridge._run_torch(bridge.residual, torch.from_numpy(x.copy()).to(bridge.device), args_t)
                loss = 0.5 * float((r.detach().to(torch.float64) ** 2).sum())
        finally:
            bridge._sigint_pending = False
            bridge._x0_jacobian = None
    if not math.isfinite(loss) and result == "successful":
        # optimistix only checks the iterate; a non-finite final loss is a failure, never silent.
        result = "nonfinite"
        reason = "the residual is non-finite at the final iterate."
    rejected = f" ({n_nonfinite} non-finite trial evaluations rejected)" if n_nonfinite else ""
    if result == "successful":
        message = (
            f"{method} converged in {steps} steps (rtol={rtol:g}, atol={atol:g}): "
            f"loss 0.5*sum(r^2) = {loss:.6g}{rejected}"
        )
    else:
        message = (
            f"{method} did not converge ({result}) after {steps} of max_steps={max_steps} steps: "
            f"{reason or 'unknown optimistix result.'} Final loss 0.5*sum(r^2) = {loss:.6g} at "
            f"x = {np.array2string(x, precision=6, separator=', ')}{rejected}."
        )
    sol = BridgeSolution(
        x=x,
        loss=loss,
        result=result,
        message=message,
        steps=steps,
        n_calls=bridge.n_calls - calls0,
        n_jac_calls=bridge.n_jac_calls - jac0,
        wall_time_s=wall,
        n_nonfinite=n_nonfinite,
    )
    if throw and not sol.success:
        raise BridgeSolveError(sol)
    return sol
