r"""The optimisation: torch Adam and LBFGS, and the optimistix solvers through the bridge.

:func:`fit` builds one :class:`FitRun` (the run state) and calls its optimiser method.

**tau schedule.** The optimisation runs the relaxed algorithm (``tau > 0``, relative to the
radius, see :func:`ssao_torch.ssao.ssao`) with ``fit.lookup``: ``"bilinear"`` by default (gradients
also through the sample positions), ``"nearest"`` in the bundled configs — with nearest texels the
gradient still flows through the sample depth and the bias inside the relaxed comparisons, and on
Sponza at 128×96 it reached a lower hard (nearest) loss than bilinear (bilinear interpolates the
depth of slanted surfaces and so hides the depth acne that the shipped nearest lookup shows). Adam anneals tau every step from ``tau_start`` to ``tau_end``
(geometric or linear); LBFGS and the optimistix solvers run ``tau_stages`` stages at fixed tau
(geometric/linear spacing from ``tau_start`` to ``tau_end``), each stage warm-started from the
previous one. Keep tau small: LearnOpenGL's kernel puts many samples close to the tangent plane,
whose relaxed depth test sits near sigmoid(0) = ½, so a large tau falsely occludes flat surfaces —
at the baseline, the relaxed L2 loss on the Cornell box (96×72, d = 0.1·scale) was 0.142 / 0.099 /
0.085 / 0.084 at tau = 0.05 / 0.02 / 0.005 / 0.001 against 0.0836 hard. The defaults anneal
0.005 → 0.0005. **All reported metrics use the hard algorithm (tau = 0) with the shipped lookup
``ssao.eval_lookup`` (``"nearest"``, as the GLSL shader does)**, because that is what ships.

**Optimisers.** torch Adam (learning rate ``fit.lr`` with a cosine decay to ``lr/10``) and
LBFGS (one ``step`` of ``max_iter = fit.steps`` per tau stage, strong-Wolfe line search) in float32; optimistix
Levenberg–Marquardt, Gauss–Newton and BFGS (solver state in float64; the residual and its Jacobian
in ``fit.residual_dtype``, by default the data's) through :mod:`ssao_torch.fit.bridge` on the
residuals::

    l2: r_i = e_i / sqrt(N)                                  (0.5·|r|² = 0.5·MSE)
    l1: r_i = e_i / sqrt(sqrt(e_i² + δ²) + δ) / sqrt(N)      (r_i² = pseudo-Huber(e_i) ≈ |e_i|, δ = 1e-3)

(:mod:`ssao_torch.fit.model`). The bridge is built once per fit (or once per :class:`BridgeCache`
passed to several fits); tau is its argument, so the stages do not retrace. BFGS starts each stage from the Gauss–Newton inverse Hessian
``(JᵀJ)⁻¹`` at the stage's start (:func:`ssao_torch.fit.bridge.solve`, ``hessian_init``), not from
optimistix's identity: ``0.5·MSE`` is ~1e-3…1e-7 with Hessian eigenvalues ~1e-2…1e-6 along the
ill-conditioned radius–bias valley, and from the identity BFGS spent its step budget learning that
scale from noisy Armijo steps, then jumped out of the basin — where it ended depended on the last
bits of the loss, i.e. on the CPU's SIMD path (``ATEN_CPU_CAPABILITY``); see
:class:`ssao_torch.fit.bridge._BFGS`.

**Start.** ``fit.init`` (default the baseline), or with ``fit.init_grid = true`` the best point —
by hard training loss — of a small grid (:data:`~ssao_torch.fit.params.INIT_GRID` plus the start value of each parameter: 3 × 4 × 4 = 48 SSAO
evaluations from the baseline, counted in the history): the L1 objective has a basin where SSAO is nearly switched
off (radius ≈ 0.2 d, power ≈ 0.2) that a start at the baseline can fall into.

**Selection.** When the optimiser stops (or is interrupted with Ctrl-C) the returned parameters
are the candidate with the lowest *hard* training loss among the start, the last iterate(s), the
lowest-loss iterate of the last tau stage and the lowest-loss iterate overall (training data only;
the test views never choose).

**Kernel penalty.** With ``fit.kernel_reg = λ > 0`` (a fitted kernel and/or weights) every
Adam/LBFGS evaluation adds ``R(θ) = λ · L0 · kernel_penalty(values(θ), start)`` to the data loss
(and its gradient to ``θ.grad``): :func:`kernel_penalty` is the mean squared move of the offsets
from the start kernel (in radii²) plus the mean squared change of the weights (mean 1) from the
start; ``L0`` the start's hard training loss (one extra evaluation at the first call, not in the
history, like the final selection's), which makes
λ unit-free (the same λ for L1 and L2, for scenes of any error level). The recorded ``loss`` is the
total, each history entry has ``penalty`` (its share); the final selection compares hard training
loss + R. The optimistix solvers are refused (``fit.kernel_reg`` needs a fitted kernel/weights,
which they never fit). λ = 0 adds nothing: the same evaluations, bit for bit.

**Counting.** Every SSAO evaluation of the objective is recorded (wall time since the start,
``θ``, the relaxed loss, tau): ``FitOutcome.history``. :func:`~ssao_torch.fit.evaluation.hard_loss_trace` re-evaluates those
iterates with the hard algorithm, which is what "iterations/time to within 1 % of the best loss"
are measured on (``benchmarks/bench_fit.py``).

**Ctrl-C** during :func:`fit` / :func:`~ssao_torch.fit.run.run_fit`, on every optimiser path, ends the optimisation with
``status = "interrupted"``, the best parameters so far and a valid run folder, with no traceback
(on the optimistix path the interrupt arrives inside a JAX callback; :func:`ssao_torch.fit.bridge.solve`
turns it back into a plain ``KeyboardInterrupt``).
"""
from __future__ import annotations

import contextlib
import itertools
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .checkpoint import fit_fingerprint, load_checkpoint, save_checkpoint
from .config import BRIDGE_OPTIMIZERS, FLOAT32_MIN_RTOL, ExperimentConfig
from .dataset import ViewSet
from .model import fixed_settings, residual
from .gtao_params import GTAO_INIT_GRID, GTAOParamSpace, encode_gtao, space_from_config
from .params import INIT_GRID, encode_params

__all__ = ["tau_at", "tau_stages", "FitOutcome", "BridgeCache", "FitRun", "fit", "jac_mode", "residual_dtype",
           "kernel_penalty"]

log = logging.getLogger("ssao_torch.fit")


def tau_at(step: int, steps: int, cfg: ExperimentConfig) -> float:
    """Adam's tau at ``step`` (0-based) of ``steps``: ``tau_start`` → ``tau_end`` (geometric/linear)."""
    f = cfg.fit
    if f.tau_schedule == "constant" or steps <= 1:
        return f.tau_end if f.tau_schedule != "constant" or steps <= 1 else f.tau_start
    a = min(max(step / (steps - 1), 0.0), 1.0)
    if f.tau_schedule == "linear" or f.tau_start == 0:
        return f.tau_start + a * (f.tau_end - f.tau_start)
    return f.tau_start * (f.tau_end / f.tau_start) ** a


def tau_stages(cfg: ExperimentConfig) -> list[float]:
    """The fixed-tau stages of LBFGS and the optimistix solvers (``tau_stages`` values)."""
    n = cfg.fit.tau_stages
    if cfg.fit.tau_schedule == "constant":
        return [cfg.fit.tau_start] * n
    return [tau_at(i, n, cfg) for i in range(n)]


def kernel_penalty(values: dict, start: dict) -> torch.Tensor:
    """The unit-free penalty of ``fit.kernel_reg`` before its factor ``λ · L0``: for the tensors in
    both dicts, ``mean_i |k_i − k0_i|²`` (``"kernel"``: ``(S, 3)`` offsets in radii, so at most 4)
    plus ``mean_i (w_i − w0_i)²`` (``"weights"``: ``(S,)``, mean 1 as
    :func:`~ssao_torch.fit.params.decode_weights` gives them). 0-d tensor in ``values``' dtype,
    differentiable in ``values``; 0 when neither is there."""
    out = None
    for k in ("kernel", "weights"):
        v, v0 = values.get(k), start.get(k)
        if v is None or v0 is None:
            continue
        d = v - torch.as_tensor(v0, dtype=v.dtype, device=v.device)
        term = (d * d).sum(dim=1).mean() if k == "kernel" else (d * d).mean()
        out = term if out is None else out + term
    if out is None:
        ref = next((x for x in values.values() if isinstance(x, torch.Tensor)), None)
        return torch.zeros((), dtype=torch.float32 if ref is None else ref.dtype)
    return out


def residual_dtype(cfg: ExperimentConfig, data_dtype: torch.dtype) -> torch.dtype:
    """The dtype the optimistix solvers' residual and Jacobian are computed in by torch
    (``fit.residual_dtype``; ``"auto"``: ``data_dtype``, the training views' dtype, except float64
    when ``fit.rtol`` < :data:`~ssao_torch.fit.config.FLOAT32_MIN_RTOL`, a relative change of the
    loss that float32 sums cannot resolve)."""
    name = cfg.fit.residual_dtype
    if name == "auto":
        return torch.float64 if cfg.fit.rtol < FLOAT32_MIN_RTOL else data_dtype
    return {"float32": torch.float32, "float64": torch.float64}[name]


def jac_mode(cfg: ExperimentConfig) -> str:
    """How the bridge gets the residual's Jacobian. ``"jacfwd"`` (``torch.func.jacfwd``: P
    forward-mode columns) for SSAO with either lookup and any blur but the bilateral one: the chunk
    kernel's forward-mode rule (``_ssao_chunk._ViewOcclusionJvp``) reuses the per-pixel Jacobian its
    forward computes, lookup derivative included, so a Jacobian costs ~2× a primal (measured on the
    demo: 0.14 s vs 0.07 s in float64; ``double_vjp`` 0.30 s, and 4.4× more than jacfwd with the
    bilinear lookup). ``"double_vjp"`` (:func:`ssao_torch.fit.bridge.jacobian_double_vjp`, the same
    columns from reverse passes) for GTAO (``grid_sample`` has no forward-mode AD; the hand-derived
    backward's per-pixel Jacobian is reused by the second pass: no chunk is recomputed) and the
    kornia bilateral blur (no forward-mode AD either)."""
    if cfg.ssao.method == "ssao" and cfg.ssao.blur != "bilateral":
        return "jacfwd"
    return "double_vjp"


@dataclass
class FitOutcome:
    """What :func:`fit` returns.

    Attributes:
        theta: ``(P,)`` list, the selected unconstrained parameters (see "Selection").
        values: their relative values ``{radius, bias, power, strength}`` (radius/bias ÷ d).
        status: ``"completed"`` or ``"interrupted"``.
        optimizer: the optimiser's name.
        history: one dict per objective evaluation: ``eval`` (1-based count), ``time_s`` (wall
            time since the start, excluding setup), ``loss`` (relaxed, at ``tau``), ``tau``,
            ``theta`` (list), ``kind`` (``"value"`` or ``"jacobian"``), ``step`` (optimiser step).
        n_evals: SSAO evaluations (Jacobian evaluations count once each).
        steps: optimiser steps (Adam steps, LBFGS iterations, solver steps summed over stages).
        wall_time_s: optimisation wall time.
        messages: solver messages (optimistix results per stage).
    """

    theta: list
    values: dict
    status: str
    optimizer: str
    history: list = field(default_factory=list)
    n_evals: int = 0
    steps: int = 0
    wall_time_s: float = 0.0
    messages: list = field(default_factory=list)


class _Recorder:
    def __init__(self, history: list, t_offset: float = 0.0, callback=None):
        self.history = history
        self.t0 = time.perf_counter() - t_offset
        self.step = 0
        self.callback = callback
        self.interrupt_pending = False  # a Ctrl-C, deferred by _deferred_sigint

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def add(self, theta: torch.Tensor, loss: float, tau: float, kind: str = "value") -> None:
        self.history.append({"eval": len(self.history) + 1, "time_s": self.elapsed(), "loss": float(loss),
                             "tau": float(tau), "theta": [float(x) for x in theta.detach().double().cpu()],
                             "kind": kind, "step": self.step})
        self.check_interrupt()  # every evaluation, on every path, is a safe point for Ctrl-C

    def check_interrupt(self) -> None:
        if self.interrupt_pending:
            raise KeyboardInterrupt


@contextlib.contextmanager
def _deferred_sigint(rec: _Recorder, distributed: bool = False):
    """While the optimisation runs (main thread, default handler only), the first Ctrl-C only sets
    ``rec.interrupt_pending``; it raises ``KeyboardInterrupt`` at the next safe point — after the
    current SSAO evaluation is recorded (:meth:`_Recorder.add`, also inside the optimistix bridge's
    callbacks) or after the current step — which :func:`fit` turns into ``status="interrupted"``.
    Python's own handler raises at whatever bytecode runs next: inside JAX's callback machinery
    (a ``JaxRuntimeError`` with a logged traceback), in a gc callback ("Exception ignored", and the
    interrupt is lost) or half-way through writing a checkpoint. A second Ctrl-C raises at once.
    During an optimistix solve :func:`ssao_torch.fit.bridge.solve` takes over (its handler and a
    signal wake-up pipe, because CPython may not run handlers inside XLA's callbacks). In a
    distributed run (``distributed``) a second Ctrl-C is only logged too: raising half-way through
    an evaluation would leave rank 0 at another collective than the ranks it drives."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return

    def on_sigint(signum, frame):
        if rec.interrupt_pending:
            if distributed:
                log.warning("interrupt already pending: stopping at the end of this evaluation")
                return
            raise KeyboardInterrupt
        rec.interrupt_pending = True

    on_sigint._ssao_deferring = True  # ssao_torch.fit.bridge.solve defers in its own way over it
    old = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


@contextlib.contextmanager
def _quiet_sigint(loss_fn):
    """In a distributed run (rank 0 drives every other rank's evaluations), a Ctrl-C during the
    final selection is only logged: raising there would leave the ranks at different collectives."""
    ctx = getattr(loss_fn, "ctx", None)
    if (ctx is None or not ctx.enabled or threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    old = signal.signal(signal.SIGINT, lambda s, f: log.warning("interrupt: finishing the run folder first"))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class BridgeCache:
    """The compiled optimistix bridges of a caller's fits, one per (P, N, Jacobian mode, device)
    (only the last one is kept: each holds compiled solvers). Pass the same cache to several
    :func:`fit` calls so that a second fit of the same shapes reuses the jitted solvers instead of
    retracing/recompiling them; the residual and the recorder it calls are swapped per fit."""

    def __init__(self):
        self._key = None
        self._bridge = None
        self._fn = None
        self._rec = None

    @property
    def bridges(self) -> list:
        """The bridges held (at most one)."""
        return [] if self._bridge is None else [self._bridge]

    def _res(self, x, args):
        return self._fn(x, args)

    def _on_eval(self, x, args, r, kind):
        if self._rec is not None:
            self._rec.add(x, float((r.detach() ** 2).sum()), float(args[0]), kind)

    @contextlib.contextmanager
    def use(self, fn, rec: _Recorder, *, n_params: int, n_residuals: int, jac_mode: str, device):
        """The bridge for these shapes (built on first use) calling ``fn(x, args)`` and recording
        into ``rec`` while the ``with`` block runs."""
        key = (n_params, n_residuals, jac_mode, str(device))
        if key != self._key:
            from .bridge import TorchResidualBridge

            self._bridge = TorchResidualBridge(self._res, n_params=n_params, n_residuals=n_residuals, n_args=1,
                                               device=device, jac_mode=jac_mode, on_eval=self._on_eval)
            self._key = key
        self._fn, self._rec = fn, rec
        try:
            yield self._bridge
        finally:
            self._fn, self._rec = None, None


class FitRun:
    """The state of one optimisation: config, parameter space, views, the current ``θ``, the
    start step (a resumed checkpoint's), the recorder, the progress bar, the checkpoint path and
    the solver messages; one method per optimiser (:meth:`adam`, :meth:`lbfgs`, :meth:`bridge`),
    each returning the number of steps done. :func:`fit` drives it."""

    def __init__(self, cfg: ExperimentConfig, train, *, checkpoint: Path | None = None,
                 state: dict | None = None, callback=None, progress: bool = True, objective_fn=None):
        from tqdm.auto import tqdm

        from .dataset import InMemoryViews

        self.cfg = cfg
        self.space = space_from_config(cfg)
        self.optimizer = cfg.fit.optimizer
        # train: a ViewSet, or a view source (InMemoryViews / StreamedViews) with the objective over it
        self.source = InMemoryViews(train) if isinstance(train, ViewSet) else train
        self.train = train if isinstance(train, ViewSet) else getattr(train, "views_set", None)
        if objective_fn is None:
            from .distributed import ShardedObjective

            objective_fn = ShardedObjective(cfg, self.space, self.source)
        self.loss_fn = objective_fn
        self.checkpoint = checkpoint
        self.state = state
        self.history: list = [] if state is None else list(state["history"])
        self.rec = _Recorder(self.history, 0.0 if state is None else float(state.get("wall_time_s", 0.0)), callback)
        self.train_dtype = self.source.dtype
        self.dtype = torch.float64 if self.optimizer in BRIDGE_OPTIMIZERS else self.train_dtype
        self.device = self.source.device
        if self.optimizer in BRIDGE_OPTIMIZERS:
            if self.train is None or self.source.batch > 0:
                raise ValueError(f"data.batch_views: the optimistix solvers (fit.optimizer = {self.optimizer!r}) need "
                                 f"every residual of every view at once; use batch_views = 0 or optimizer adam/lbfgs")
            # the residual (and its Jacobian) in fit.residual_dtype; the solver's state stays float64
            self.residual_dtype = residual_dtype(cfg, self.train_dtype)
            self.views = self.train.to(dtype=self.residual_dtype)
        else:
            self.residual_dtype = self.dtype
            self.views = None
        self.fixed = fixed_settings(cfg, dtype=self.dtype, device=self.device)
        self.residual_fixed = (self.fixed if self.residual_dtype == self.dtype
                               else fixed_settings(cfg, dtype=self.residual_dtype, device=self.device))
        self.theta0 = self.space.theta0(dtype=self.dtype, device=self.device)
        self.theta = (self.theta0.clone() if state is None
                      else torch.as_tensor(state["theta"], dtype=self.dtype, device=self.device))
        self.start = 0 if state is None else int(state["step"])
        self.messages: list = [] if state is None else list(state.get("messages", []))
        total = cfg.fit.steps if self.optimizer == "adam" else len(tau_stages(cfg))
        self.bar = tqdm(total=total, initial=min(self.start, total), disable=not progress,
                        desc=f"fit {cfg.name} [{self.optimizer}]", leave=False, dynamic_ncols=True)
        # the last completed step and its θ and optimiser state (what the final checkpoint holds)
        self.last_step, self.last_theta, self.last_extra = self.start, self.theta.clone(), None
        # fit.kernel_reg: λ, the start's values of the fitted tensors (decoded θ0: R = 0 there exactly)
        # and λ · L0 (set at the first evaluation, see penalty())
        # (the config refuses λ > 0 without a fitted kernel/weights, and those with the optimistix solvers)
        self.kernel_reg = float(cfg.fit.kernel_reg)
        self.reg_anchor, self.reg_scale, self.last_penalty = None, None, 0.0
        if self.kernel_reg > 0:
            with torch.no_grad():
                v0 = self.space.values(self.theta0.double())
            self.reg_anchor = {k: v0[k].to(self.dtype) for k in ("kernel", "weights") if k in v0}

    # ------------------------------------------------------------------------------ penalty
    def penalty(self, theta: torch.Tensor) -> torch.Tensor:
        """``R(θ) = λ · L0 · kernel_penalty(...)`` (0-d, differentiable in ``theta``); ``L0``, the
        start's hard training loss (shipped lookup, whole images), is evaluated at the first call."""
        if self.reg_scale is None:
            with torch.no_grad():
                l0 = float(self.loss_fn(self.theta0.to(dtype=self.train_dtype, device=self.device), tau=0.0,
                                        lookup=self.cfg.ssao.eval_lookup))
            self.reg_scale = self.kernel_reg * l0
            if not any("kernel_reg" in m for m in self.messages):
                self.messages.append({"kernel_reg": self.kernel_reg, "start_hard_loss": l0,
                                      "penalty_scale": self.reg_scale})
        return self.reg_scale * kernel_penalty(self.space.values(theta), self.reg_anchor)

    # ------------------------------------------------------------------------------ helpers
    def _objective(self, theta: torch.Tensor, *, tau: float, lookup: str | None = None,
                   grad: bool = False, draw: int | None = None) -> torch.Tensor:
        """The loss over all views (every batch, every rank: :class:`~ssao_torch.fit.distributed.ShardedObjective`);
        ``grad``: ``∂loss/∂θ`` into ``theta.grad``; ``draw`` (a step number, with
        ``fit.pixel_fraction`` < 1): over that step's row bands only. A Ctrl-C on another rank arms
        the interrupt."""
        kw = {} if draw is None else {"draw": draw}
        loss = self.loss_fn(theta, tau=tau, lookup=lookup, grad=grad, **kw)
        if getattr(self.loss_fn, "interrupted", False):
            self.rec.interrupt_pending = True  # raised by rec.add below, as on this rank
        if self.kernel_reg > 0:  # fit.kernel_reg: + R(θ), its gradient added to theta.grad
            with torch.enable_grad() if grad else torch.no_grad():
                pen = self.penalty(theta)
                if grad:
                    pen.backward()
            pen = pen.detach()
            self.last_penalty = float(pen)
            loss = loss + pen.to(loss.dtype)
        return loss

    def step_done(self, step: int, theta: torch.Tensor, extra: dict | None = None, *, save: bool = True,
                  check: bool = True) -> None:
        """Record a completed step (and write the checkpoint when ``save``); a safe point for Ctrl-C."""
        self.last_step, self.last_theta, self.last_extra = step, theta.detach().clone(), extra
        if save and self.checkpoint is not None:
            s = {"theta": [float(x) for x in theta.detach().double().cpu()], "step": step, "history": self.history,
                 "fingerprint": fit_fingerprint(self.cfg), "wall_time_s": self.rec.elapsed(),
                 "messages": self.messages, "optimizer": self.optimizer, "params": list(self.space.fitted)}
            if extra:
                s.update(extra)
            save_checkpoint(self.checkpoint, s)
        if check:
            self.rec.check_interrupt()  # after each step / stage: a safe point for Ctrl-C

    def _loss_and_grad(self, p: torch.Tensor, tau: float, draw: int | None = None) -> torch.Tensor:
        """One objective evaluation with its gradient into ``p.grad`` (``draw``: see
        :meth:`_objective`); recorded and shown on the bar. A non-finite loss raises (never
        silently optimised on)."""
        loss = self._objective(p, tau=tau, grad=True, draw=draw)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"objective: non-finite loss {float(loss)} at theta = {p.detach().tolist()}")
        self.rec.add(p, float(loss.detach()), tau, "value" if draw is None else "band")
        if self.kernel_reg > 0:
            self.history[-1]["penalty"] = self.last_penalty  # the share of R(θ) in the recorded loss
        self.bar.set_postfix(loss=f"{float(loss.detach()):.4g}", tau=f"{tau:.3g}")
        return loss

    # ------------------------------------------------------------------------------ start
    @torch.no_grad()
    def grid_start(self) -> None:
        """Set ``θ`` to the best start (hard training loss, shipped lookup) among
        :data:`~ssao_torch.fit.params.INIT_GRID`'s combinations over the fitted scalars and
        ``space.start`` (GTAO: :data:`~ssao_torch.fit.gtao_params.GTAO_INIT_GRID`); a fitted kernel
        and weights stay at their start. Each evaluation is recorded (``kind="grid"``)."""
        space, dt = self.space, self.train_dtype
        gtao = isinstance(space, GTAOParamSpace)
        grid, encode = (GTAO_INIT_GRID, encode_gtao) if gtao else (INIT_GRID, encode_params)
        scalars = space.scalars
        lay = space.layout()
        base = space.theta0(dtype=dt, device=self.device)  # the tensor blocks (kernel/weights) at their start
        grids = [sorted(set(grid[k]) | {float(space.start[k])}) for k in scalars]
        best, best_loss = None, float("inf")
        for combo in itertools.product(*grids):
            enc = encode(dict(zip(scalars, combo)))
            th = base.clone()
            for k in scalars:
                th[lay[k].start] = enc[k]
            loss = float(self._objective(th, tau=0.0, lookup=self.cfg.ssao.eval_lookup))
            self.rec.add(th, loss, 0.0, "grid")
            if loss < best_loss:
                best, best_loss = th, loss
        log.info("init grid: %d starts, best %s (hard loss %.5g)", len(self.rec.history),
                 {k: round(v, 3) for k, v in space.values_float(best).items()}, best_loss)
        self.theta = best.to(dtype=self.dtype, device=self.device)
        self.last_theta = self.theta.clone()

    # ------------------------------------------------------------------------------ optimisers
    def adam(self) -> int:
        """torch Adam, ``fit.steps`` steps, tau annealed every step, cosine lr decay to lr/10; with
        ``fit.pixel_fraction`` < 1 step ``i``'s loss is over the row bands of draw ``i``
        (:mod:`ssao_torch.fit.bands`: the recorded loss is that estimate)."""
        cfg, rec = self.cfg, self.rec
        p = torch.nn.Parameter(self.theta.clone())
        optim = torch.optim.Adam([p], lr=cfg.fit.lr)
        if self.state is not None and self.state.get("adam_state") is not None:
            optim.load_state_dict(self.state["adam_state"])  # checked by load_checkpoint
        steps = cfg.fit.steps
        for step in range(self.start, steps):
            rec.step = step
            tau = tau_at(step, steps, cfg)
            for gr in optim.param_groups:  # cosine decay lr -> lr/10 (stills the noise of late steps)
                gr["lr"] = cfg.fit.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / max(steps - 1, 1))))
            optim.zero_grad(set_to_none=True)
            self._loss_and_grad(p, tau, step if cfg.fit.pixel_fraction < 1.0 else None)
            optim.step()
            self.bar.update(1)
            self.step_done(step + 1, p, {"adam_state": optim.state_dict()},
                           save=(step + 1) % cfg.fit.checkpoint_every == 0)
            if rec.callback is not None:
                rec.callback(step + 1, p.detach())
        return steps

    def lbfgs(self) -> int:
        """One ``LBFGS.step`` per tau stage (``max_iter = fit.steps``, strong-Wolfe line search);
        checkpoints and resumes at stage granularity."""
        cfg, rec = self.cfg, self.rec
        taus = tau_stages(cfg)
        per = cfg.fit.steps
        x = torch.nn.Parameter(self.theta.clone())
        for si, tau in enumerate(taus):
            if si < self.start:
                continue
            rec.step = si
            optim = torch.optim.LBFGS([x], lr=cfg.fit.lr, max_iter=per, max_eval=2 * per, history_size=10,
                                      line_search_fn="strong_wolfe", tolerance_grad=1e-10, tolerance_change=1e-12)

            def closure(optim=optim, tau=tau):
                optim.zero_grad(set_to_none=True)
                loss = self._loss_and_grad(x, tau)
                if rec.callback is not None:
                    rec.callback(len(rec.history), x.detach())
                return loss

            optim.step(closure)
            self.bar.update(1)
            self.step_done(si + 1, x)
        return len(taus)

    def bridge(self, cache: BridgeCache) -> int:
        """Levenberg–Marquardt, Gauss–Newton or BFGS (optimistix, float64) through ``cache``'s
        bridge, one solve per tau stage, each warm-started from the previous one."""
        from .bridge import solve

        cfg, rec, views = self.cfg, self.rec, self.views
        taus = tau_stages(cfg)

        rdt, fixed = self.residual_dtype, self.residual_fixed

        def res(x, args):  # x: (P,) float64 from the solver; r: (N,) float64 (computed in rdt)
            return residual(x.to(rdt), self.space, views, cfg, tau=float(args[0]), fixed=fixed).to(torch.float64)

        with cache.use(res, rec, n_params=self.space.size, n_residuals=views.n_covered, jac_mode=jac_mode(cfg),
                       device=self.device) as bridge:
            x = self.theta.detach().double().cpu().numpy()
            for si, tau in enumerate(taus):
                if si < self.start:
                    continue
                rec.step = si
                sol = solve(bridge, x, [tau], method=cfg.fit.optimizer, rtol=cfg.fit.rtol, atol=cfg.fit.atol,
                            max_steps=cfg.fit.steps, throw=False, damping=cfg.fit.lm_damping)
                self.messages.append({"stage": si, "tau": tau, "residual_dtype": str(rdt).removeprefix("torch."),
                                      "result": sol.result, "message": sol.message,
                                      "steps": sol.steps, "n_calls": sol.n_calls, "n_jac_calls": sol.n_jac_calls,
                                      "wall_time_s": sol.wall_time_s})
                log.info("stage %d (tau %.3g): %s after %d steps (%d + %d evaluations)", si, tau, sol.result,
                         sol.steps, sol.n_calls, sol.n_jac_calls)
                if np.isfinite(sol.x).all():
                    x = sol.x
                self.bar.update(1)
                self.step_done(si + 1, torch.as_tensor(x))
                if rec.callback is not None:
                    rec.callback(si + 1, torch.as_tensor(x))
        return len(taus)

    # ------------------------------------------------------------------------------ selection
    def candidates(self) -> list[torch.Tensor]:
        """The start, the current and last completed iterates, the last evaluation, the lowest
        relaxed loss at the last tau and anywhere. Row-band evaluations (``kind="band"``,
        ``fit.pixel_fraction`` < 1) are left out of the loss comparisons (a band loss depends on the
        draw); instead five iterates evenly spaced over the second half of those steps are candidates."""
        dtype, dev, history = self.dtype, self.device, self.history
        cands = [self.theta0, self.theta, self.last_theta.to(dtype)]
        if history:
            cands.append(torch.tensor(history[-1]["theta"], dtype=dtype, device=dev))
            band = [h for h in history if h["kind"] == "band"]
            if band:
                half = band[len(band) // 2:]
                for i in sorted({round(j * (len(half) - 1) / 4) for j in range(5)}):
                    cands.append(torch.tensor(half[i]["theta"], dtype=dtype, device=dev))
            history = [h for h in history if h["kind"] != "band"]
        if history:
            last_tau = history[-1]["tau"]
            same = [h for h in history if h["tau"] == last_tau and math.isfinite(h["loss"])]
            if same:
                cands.append(torch.tensor(min(same, key=lambda h: h["loss"])["theta"], dtype=dtype, device=dev))
            finite = [h for h in history if math.isfinite(h["loss"])]
            if finite:  # the lowest relaxed loss anywhere (Adam anneals tau every step)
                cands.append(torch.tensor(min(finite, key=lambda h: h["loss"])["theta"], dtype=dtype, device=dev))
        return cands


def fit(cfg: ExperimentConfig, train, *, checkpoint: str | Path | None = None, resume: bool = False,
        progress: bool = True, callback=None, bridges: BridgeCache | None = None, objective_fn=None) -> FitOutcome:
    """Optimise the parameters of ``cfg.fit.params`` on the ``train`` views.

    Args:
        cfg: the experiment config (optimiser, steps, lr, loss, tau schedule, SSAO settings).
        train: training views (float32 G-buffers; the optimistix path evaluates them in
            ``fit.residual_dtype``, see :func:`residual_dtype`): a
            :class:`ViewSet`, or a view source (:class:`~ssao_torch.fit.dataset.InMemoryViews`,
            :class:`~ssao_torch.fit.dataset.StreamedViews`: batches of ``data.batch_views`` views,
            the gradient accumulated over the batches of a step — the same step as one batch).
        objective_fn: the loss over ``train`` (default: a single-process
            :class:`~ssao_torch.fit.distributed.ShardedObjective`); a distributed run passes rank
            0's, whose evaluations the other ranks serve.
        checkpoint: path of ``checkpoint.pt`` (written every ``fit.checkpoint_every`` Adam/LBFGS
            steps, after every solver stage, and on interrupt); ``None``: no checkpoints.
        resume: continue from ``checkpoint`` if it exists (same config required).
        progress: show a tqdm progress bar.
        callback: optional ``callback(step, theta)`` called after every optimiser step (a
            ``KeyboardInterrupt`` raised there behaves like Ctrl-C).
        bridges: a :class:`BridgeCache` for the optimistix solvers (default: a new one, compiled
            for this fit only); pass the same one to later fits to reuse the compiled solvers.

    Returns:
        :class:`FitOutcome`. Ctrl-C (``KeyboardInterrupt``) during the optimisation stops it and
        returns ``status="interrupted"`` with the best parameters so far (never raises).
    """
    ckpt = None if checkpoint is None else Path(checkpoint)
    space = space_from_config(cfg)
    state = load_checkpoint(ckpt, cfg, space) if (resume and ckpt is not None) else None
    run = FitRun(cfg, train, checkpoint=ckpt, state=state, callback=callback, progress=progress,
                 objective_fn=objective_fn)
    rec, opt = run.rec, run.optimizer
    status = "completed"
    steps_done = run.start
    try:
        with _deferred_sigint(rec, distributed=bool(getattr(getattr(run.loss_fn, "ctx", None), "enabled", False))):
            if state is None and cfg.fit.init_grid:
                run.grid_start()
            if opt == "adam":
                steps_done = run.adam()
            elif opt == "lbfgs":
                steps_done = run.lbfgs()
            else:
                steps_done = run.bridge(bridges if bridges is not None else BridgeCache())
            rec.check_interrupt()
    except KeyboardInterrupt:
        status = "interrupted"
        log.warning("interrupted after %d evaluations: keeping the best parameters so far", len(run.history))
    finally:
        run.bar.close()
        rec.interrupt_pending = False  # handled: the final checkpoint below must not raise again
    wall = rec.elapsed()
    # selection among candidates by the hard training loss (start, last iterate, best at the last tau)
    cands = run.candidates()
    dt = run.train_dtype
    hard: list = []
    try:
        with _quiet_sigint(run.loss_fn):
            with torch.no_grad():
                for c in cands:
                    h = float(run.loss_fn(c.to(device=run.device, dtype=dt), tau=0.0, lookup=cfg.ssao.eval_lookup))
                    if run.kernel_reg > 0:  # the objective the optimiser saw: + R(θ)
                        h += float(run.penalty(c.to(device=run.device, dtype=run.dtype)))
                    hard.append(h)
    except KeyboardInterrupt:  # a second Ctrl-C: choose among those evaluated (else the start)
        status = "interrupted"
        hard = (hard or [0.0]) + [float("inf")] * (len(cands) - max(len(hard), 1))
    best = cands[min(range(len(cands)), key=lambda i: hard[i])]
    if ckpt is not None:
        run.step_done(run.last_step, run.last_theta, {**(run.last_extra or {}), "status": status}, check=False)
    log.info("fit %s [%s] %s: %d evaluations, %.1f s; hard train loss start %.5g -> selected %.5g",
             cfg.name, opt, status, len(run.history), wall, hard[0], min(hard))
    n_steps = sum(int(m["steps"]) for m in run.messages) if opt in BRIDGE_OPTIMIZERS else steps_done
    return FitOutcome(theta=[float(x) for x in best.double()], values=space.values_float(best), status=status,
                      optimizer=opt, history=run.history, n_evals=len(run.history), steps=n_steps, wall_time_s=wall,
                      messages=run.messages)
