r"""Fitting SSAO's radius, bias, power (and optionally a strength) to the ray-traced reference.

**Objective.** For the training views (G-buffers + references, :mod:`ssao_torch.dataset`) the
loss is the mean over covered pixels (all views pooled, :mod:`ssao_torch.metrics`) of a loss
between SSAO — after the configured blur — and the reference: L2 (MSE, default), L1 (MAE) or SSIM
(``(1 − SSIM)/2``, kornia).

**Parametrisation** (unconstrained vector ``θ``, fitted as multiples of each view's reference
distance ``d`` so that scenes of different size share one parameter set)::

    radius   = d · exp(θ_r)          (> 0, no upper cap)
    bias     = d · softplus(θ_b)     (≥ 0 in practice, > 0 mathematically; can approach 0)
    power    = exp(θ_p)              (> 0, no upper cap)
    strength = exp(θ_k)              (> 0; ao' = 1 − k (1 − ao), not clamped)

(θ is clamped to ±:data:`THETA_MAX` first, a guard against solver steps that would overflow.)

Only the names in ``fit.params`` are optimised; the others stay at their starting value
(``fit.init``, default the baseline). **Baseline** (LearnOpenGL's defaults scaled to the
reference distance): radius = d, bias = 0.025·d/0.5 = 0.05·d, power = 1, strength = 1, with the
same S, kernel and blur.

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
Levenberg–Marquardt, Gauss–Newton and BFGS in float64 through :mod:`ssao_torch.bridge` on the
residuals::

    l2: r_i = e_i / sqrt(N)                                  (0.5·|r|² = 0.5·MSE)
    l1: r_i = e_i / sqrt(sqrt(e_i² + δ²) + δ) / sqrt(N)      (r_i² = pseudo-Huber(e_i) ≈ |e_i|, δ = 1e-3)

with ``e = ssao_blurred − reference`` on the N covered training pixels; ``"ssim"`` has no residual
form and is refused for these solvers. The bridge is built once per fit; tau is its argument, so
the stages do not retrace. BFGS starts each stage from the Gauss–Newton inverse Hessian
``(JᵀJ)⁻¹`` at the stage's start (:func:`ssao_torch.bridge.solve`, ``hessian_init``), not from
optimistix's identity: ``0.5·MSE`` is ~1e-3…1e-7 with Hessian eigenvalues ~1e-2…1e-6 along the
ill-conditioned radius–bias valley, and from the identity BFGS spent its step budget learning that
scale from noisy Armijo steps, then jumped out of the basin — where it ended depended on the last
bits of the loss, i.e. on the CPU's SIMD path (``ATEN_CPU_CAPABILITY``); see
:class:`ssao_torch.bridge._BFGS`.

**Start.** ``fit.init`` (default the baseline), or with ``fit.init_grid = true`` the best point —
by hard training loss — of a small grid (:data:`INIT_GRID` plus the start value of each parameter: 3 × 4 × 4 = 48 SSAO
evaluations from the baseline, counted in the history): the L1 objective has a basin where SSAO is nearly switched
off (radius ≈ 0.2 d, power ≈ 0.2) that a start at the baseline can fall into.

**Selection.** When the optimiser stops (or is interrupted with Ctrl-C) the returned parameters
are the candidate with the lowest *hard* training loss among the start, the last iterate(s), the
lowest-loss iterate of the last tau stage and the lowest-loss iterate overall (training data only;
the test views never choose).

**Counting.** Every SSAO evaluation of the objective is recorded (wall time since the start,
``θ``, the relaxed loss, tau): ``FitOutcome.history``. :func:`hard_loss_trace` re-evaluates those
iterates with the hard algorithm, which is what "iterations/time to within 1 % of the best loss"
are measured on (``benchmarks/bench_fit.py``).

Entry point: :func:`run_fit` (``ssao-torch fit --config CONFIG --out RUN_DIR`` and
``experiments/train.py``) writes ``params.json``, PNG panels, a loss-curve plot, a markdown report
and ``checkpoint.pt`` into the run folder, each atomically. A non-empty run folder is refused
(:class:`RunFolderError`) unless ``resume=True`` (continue from its checkpoint) or
``overwrite=True`` (remove the previous run's files first). ``checkpoint.pt`` holds tensors and plain
data only, is loaded with ``torch.load(weights_only=True)`` and checked (format version, config
fingerprint, fields) before use; anything else is a :class:`CheckpointError`.

**Ctrl-C** during :func:`fit` / :func:`run_fit`, on every optimiser path, ends the optimisation with
``status = "interrupted"``, the best parameters so far and a valid run folder, with no traceback
(on the optimistix path the interrupt arrives inside a JAX callback; :func:`ssao_torch.bridge.solve`
turns it back into a plain ``KeyboardInterrupt``).
"""
from __future__ import annotations

import contextlib
import json
import logging
import math
import platform
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ._io import atomic_write, atomic_write_text, check_stem, path_under
from .config import BLURS, BRIDGE_OPTIMIZERS, PARAMS, ExperimentConfig, load_config
from .dataset import Dataset, ViewSet, build_dataset
from .metrics import evaluate, image_loss

__all__ = [
    "PARAM_NAMES",
    "baseline_params",
    "encode_params",
    "decode_params",
    "ParamSpace",
    "render",
    "objective",
    "residual",
    "tau_at",
    "tau_stages",
    "FitOutcome",
    "fit",
    "hard_loss_trace",
    "evaluate_params",
    "FitResult",
    "run_fit",
    "CheckpointError",
    "RunFolderError",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "apply_blur",
    "time_to_within",
    "INIT_GRID",
    "THETA_MAX",
    "L1_DELTA",
]

log = logging.getLogger("ssao_torch.fit")

PARAM_NAMES = PARAMS
L1_DELTA = 1e-3
#: ``fit.init_grid``: candidate starting values per parameter (relative), all combinations over the
#: fitted parameters, each also with its start value (from the baseline: 3 × 4 × 4 = 48 hard SSAO
#: evaluations for radius, bias, power)
INIT_GRID = {"radius": (0.5, 1.0, 2.0), "bias": (0.02, 0.1, 0.25), "power": (0.5, 1.0, 2.0, 4.0),
             "strength": (0.5, 1.0)}
#: θ is clamped to [−THETA_MAX, THETA_MAX] before decoding (e^12 ≈ 1.6·10⁵: never a real optimum)
THETA_MAX = 12.0
_MIN_BIAS = 1e-6


# ------------------------------------------------------------------------------ parametrisation
def baseline_params() -> dict[str, float]:
    """The baseline, as multiples of d for radius/bias: ``{radius: 1, bias: 0.05, power: 1, strength: 1}``."""
    return {"radius": 1.0, "bias": 0.025 / 0.5, "power": 1.0, "strength": 1.0}


def _softplus_inv(y: float) -> float:
    y = max(float(y), _MIN_BIAS)
    return y + math.log(-math.expm1(-y))  # log(exp(y) - 1), stable


def encode_params(values: dict[str, float]) -> dict[str, float]:
    """Relative values (radius/d, bias/d, power, strength) → unconstrained θ per name."""
    out = {}
    for k, v in values.items():
        if k not in PARAM_NAMES:
            raise ValueError(f"values: unknown parameter {k!r}; expected names from {list(PARAM_NAMES)}")
        v = float(v)
        if not math.isfinite(v) or v < 0 or (v == 0 and k != "bias"):
            raise ValueError(f"values[{k!r}]: expected a finite value {'>= 0' if k == 'bias' else '> 0'}, got {v}")
        out[k] = _softplus_inv(v) if k == "bias" else math.log(v)
    return out


def decode_params(theta: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Unconstrained θ per name (tensors) → relative values (differentiable)."""
    return {k: (F.softplus(t) if k == "bias" else torch.exp(t)) for k, t in theta.items()}


@dataclass(frozen=True)
class ParamSpace:
    """Which parameters are fitted (``fitted``, in :data:`PARAM_NAMES` order) and the relative
    values of all four at the start (``start``; fixed ones keep theirs)."""

    fitted: tuple[str, ...]
    start: dict

    @staticmethod
    def from_config(cfg: ExperimentConfig) -> "ParamSpace":
        start = {**baseline_params(), **cfg.fit.init}
        return ParamSpace(tuple(p for p in PARAM_NAMES if p in cfg.fit.params), start)

    @property
    def size(self) -> int:
        return len(self.fitted)

    def theta0(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """``(P,)`` unconstrained starting vector."""
        enc = encode_params({k: self.start[k] for k in self.fitted})
        return torch.tensor([enc[k] for k in self.fitted], dtype=dtype, device=device)

    def values(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        """``θ (P,)`` → relative values of all four parameters (0-d tensors; grad flows to ``θ``)."""
        if theta.shape != (self.size,):
            raise ValueError(f"theta: expected shape ({self.size},) for parameters {list(self.fitted)}, got {tuple(theta.shape)}")
        # a safeguard against solver steps to absurd values (exp overflow): |θ| <= THETA_MAX
        th = theta.clamp(-THETA_MAX, THETA_MAX)
        fitted = decode_params({k: th[i] for i, k in enumerate(self.fitted)})
        out = {}
        for k in PARAM_NAMES:
            out[k] = fitted[k] if k in fitted else torch.tensor(float(self.start[k]), dtype=theta.dtype, device=theta.device)
        return out

    def values_float(self, theta) -> dict[str, float]:
        t = torch.as_tensor(theta, dtype=torch.float64)
        return {k: float(v) for k, v in self.values(t).items()}


# ------------------------------------------------------------------------------ forward model
def apply_blur(ao: torch.Tensor, name: str, gbuffer) -> torch.Tensor:
    """The configured blur: ``"none"``, ``"box4x4"`` (:func:`ssao_torch.blur.box_blur_4x4`, exactly
    LearnOpenGL's, background included as the shader does), ``"4tap"``
    (:func:`ssao_torch.blur.blur_4tap`) or ``"bilateral"`` (:func:`ssao_torch.blur.bilateral_blur`
    guided by the G-buffer's depth and normals, covered pixels only). ``(B, 1, H, W)`` → same."""
    from . import blur

    if name == "none":
        return ao
    if name == "box4x4":
        return blur.box_blur_4x4(ao)
    if name == "4tap":
        return blur.blur_4tap(ao)
    if name == "bilateral":
        return blur.bilateral_blur(ao, gbuffer.depth.to(ao.dtype), gbuffer.normal.to(ao.dtype), mask=gbuffer.mask)
    raise ValueError(f"blur: expected one of {list(BLURS)}, got {name!r}")


_KN_CACHE: dict = {}


def _kernel_noise(cfg: ExperimentConfig, dtype, device) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``(S, 3)`` kernel and ``(4, 4, 3)`` noise tile of ``cfg.ssao`` (as :func:`ssao` would
    generate them from ``kernel_seed``), built once outside any ``torch.func`` transform."""
    from .kernel import make_kernel, noise_tile

    s = cfg.ssao
    key = (s.samples, s.kernel_seed, s.kernel_shape)
    if key not in _KN_CACHE:  # generated in float64 on the CPU (the generator's own precision)
        _KN_CACHE[key] = (make_kernel(s.samples, s.kernel_seed, s.kernel_shape, dtype=torch.float64),
                          noise_tile(s.kernel_seed, dtype=torch.float64))
    k, n = _KN_CACHE[key]
    return k.to(dtype=dtype, device=device), n.to(dtype=dtype, device=device)


def render(values: dict[str, torch.Tensor], views: ViewSet, cfg: ExperimentConfig, *, tau: float,
           lookup: str) -> torch.Tensor:
    """SSAO of ``views`` with relative parameter ``values`` (see :class:`ParamSpace`), then the
    configured blur and strength.

    Args:
        values: ``{radius, bias, power, strength}`` 0-d tensors (radius/bias as multiples of d).
        views: the views; ``views.distance`` ``(B,)`` converts to world units per view.
        cfg: the experiment (``cfg.ssao`` settings).
        tau: relaxation temperature (0 = the exact algorithm).
        lookup: ``"nearest"`` or ``"bilinear"``.

    Returns:
        ``(B, 1, H, W)`` AO in the G-buffer's dtype (1 = unoccluded; background 1 before the blur).
    """
    from .ssao import ssao

    g = views.gbuffer
    kernel, noise = _kernel_noise(cfg, g.position.dtype, g.position.device)
    d = views.distance.to(g.position.dtype)
    radius = d * values["radius"].to(d.dtype)
    bias = d * values["bias"].to(d.dtype)
    ao = ssao(g.position, g.normal, g.camera.proj, radius, bias, values["power"].to(d.dtype),
              kernel=kernel, noise=noise, range_check=cfg.ssao.range_check, lookup=lookup, tau=float(tau), mask=g.mask)
    ao = apply_blur(ao, cfg.ssao.blur, g)
    k = values["strength"].to(d.dtype)
    return 1.0 - k * (1.0 - ao)


def objective(theta: torch.Tensor, space: ParamSpace, views: ViewSet, cfg: ExperimentConfig, *, tau: float,
              lookup: str | None = None, loss: str | None = None) -> torch.Tensor:
    """The fit loss (0-d tensor, differentiable in ``theta (P,)``) over covered pixels."""
    ao = render(space.values(theta), views, cfg, tau=tau, lookup=lookup or cfg.fit.lookup)
    return image_loss(loss or cfg.fit.loss, ao, views.reference.to(ao.dtype), views.mask)


def residual(theta: torch.Tensor, space: ParamSpace, views: ViewSet, cfg: ExperimentConfig, *, tau: float,
             lookup: str | None = None) -> torch.Tensor:
    """``(N,)`` residuals over the N covered pixels (see the module docstring: l2 or pseudo-Huber
    l1), such that ``0.5·|r|²`` is half the (l2) loss or ≈ half the (l1) loss."""
    loss = cfg.fit.loss
    if loss not in ("l2", "l1"):
        raise ValueError(f"loss: expected 'l2' or 'l1' for a residual, got {loss!r}")
    ao = render(space.values(theta), views, cfg, tau=tau, lookup=lookup or cfg.fit.lookup)
    m = views.mask
    e = (ao - views.reference.to(ao.dtype))[m]
    n = e.shape[0]
    if loss == "l1":
        e = e / torch.sqrt(torch.sqrt(e * e + L1_DELTA ** 2) + L1_DELTA)
    return e / math.sqrt(n)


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


# ------------------------------------------------------------------------------ the fit loop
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
def _deferred_sigint(rec: _Recorder):
    """While the optimisation runs (main thread, default handler only), the first Ctrl-C only sets
    ``rec.interrupt_pending``; it raises ``KeyboardInterrupt`` at the next safe point — after the
    current SSAO evaluation is recorded (:meth:`_Recorder.add`, also inside the optimistix bridge's
    callbacks) or after the current step — which :func:`fit` turns into ``status="interrupted"``.
    Python's own handler raises at whatever bytecode runs next: inside JAX's callback machinery
    (a ``JaxRuntimeError`` with a logged traceback), in a gc callback ("Exception ignored", and the
    interrupt is lost) or half-way through writing a checkpoint. A second Ctrl-C raises at once.
    During an optimistix solve :func:`ssao_torch.bridge.solve` takes over (its handler and a signal
    wake-up pipe, because CPython may not run handlers inside XLA's callbacks)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return

    def on_sigint(signum, frame):
        if rec.interrupt_pending:
            raise KeyboardInterrupt
        rec.interrupt_pending = True

    on_sigint._ssao_deferring = True  # ssao_torch.bridge.solve defers in its own way over it
    old = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


class CheckpointError(ValueError):
    """A ``checkpoint.pt`` that cannot be resumed from: unreadable (truncated, empty, not a torch
    file), holding Python objects other than tensors/numbers/strings/lists/dicts (refused
    unexecuted), not an ssao_torch fit checkpoint, another format version, another config, or
    malformed fields. The message is one line naming the file and what is wrong."""


#: ``checkpoint.pt`` identification: ``{"format": CHECKPOINT_FORMAT, "format_version":
#: CHECKPOINT_VERSION, "fingerprint": ..., ...}``, plain data and tensors only (loaded with
#: ``torch.load(weights_only=True)``). Version 1 (no ``format`` key) was loaded with
#: ``weights_only=False`` and is refused.
CHECKPOINT_FORMAT = "ssao_torch.fit.checkpoint"
CHECKPOINT_VERSION = 2


def _save_checkpoint(path: Path | None, state: dict) -> None:
    if path is None:
        return
    state = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, **state}
    atomic_write(path, lambda p: torch.save(state, p))


def _fit_fingerprint(cfg: ExperimentConfig) -> dict:
    d = cfg.to_dict()
    d.pop("name", None)
    d["fit"].pop("checkpoint_every", None)
    return d


def _one_line(exc: BaseException, limit: int = 160) -> str:
    text = " ".join(str(exc).split())
    if "Weights only load failed" in text:  # torch's restricted unpickler said no
        i = text.find("Unsupported global")
        if i >= 0:
            what = text[i:].split(" was not an allowed global")[0]
            return f"it holds a Python object other than tensors and plain data ({what}), refused without unpickling it"
        i = text.find("WeightsUnpickler error:")
        j = text.find(" Check the documentation", i)
        text = "unpickling error: " + (text[i + 23:j].strip() if i >= 0 and j > i else "not a pickle")
        return text if len(text) <= limit else text[: limit - 1] + "…"
    text = text.split(". ")[0]  # the first sentence
    text = f"{type(exc).__name__}: {text}" if text else f"{type(exc).__name__}: empty or truncated file"
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_theta(v, n: int, finite: bool = True) -> bool:
    return isinstance(v, list) and len(v) == n and all(_is_num(x) and (math.isfinite(x) or not finite) for x in v)


_HISTORY_KEYS = {"eval": _is_int, "time_s": _is_num, "loss": _is_num, "tau": _is_num,
                 "kind": lambda v: isinstance(v, str), "step": _is_int}


def _load_checkpoint(path: Path, cfg: ExperimentConfig, space: ParamSpace | None = None) -> dict | None:
    """The state in ``path`` if it is a checkpoint of this config, ``None`` if there is none.

    The file is loaded with ``torch.load(weights_only=True)`` (tensors and plain data only: a
    pickled class or function is refused *before* anything in it runs), then checked in this
    order before any other field is used: a dict, ``format``/``format_version``, the config
    fingerprint, the field types. Anything wrong raises :class:`CheckpointError`.
    """
    space = space or ParamSpace.from_config(cfg)
    if not path.exists():
        log.info("no checkpoint at %s: starting from scratch", path)
        return None

    def bad(what: str) -> CheckpointError:
        return CheckpointError(f"checkpoint {path}: {what}")

    if not path.is_file():
        raise bad("expected a file, got a folder")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated, empty, garbage, pickled objects, ...
        raise bad(f"not a readable fit checkpoint ({_one_line(e)}); delete it or resume=False") from None
    if not isinstance(state, dict):
        raise bad(f"expected a dict, got {type(state).__name__}; not a fit checkpoint")
    if state.get("format") != CHECKPOINT_FORMAT:
        raise bad(f"not an ssao_torch fit checkpoint of format version {CHECKPOINT_VERSION} (old format or another "
                  f"file: no format {CHECKPOINT_FORMAT!r}); delete it or resume=False")
    if state.get("format_version") != CHECKPOINT_VERSION:
        raise bad(f"format version {state.get('format_version')!r}, expected {CHECKPOINT_VERSION}; delete it or "
                  f"resume=False")
    if state.get("fingerprint") != _fit_fingerprint(cfg):
        raise bad("was written by a different config; use another RUN_DIR or resume=False")
    P = space.size
    if not _is_theta(state.get("theta"), P):
        raise bad(f"field 'theta': expected a list of {P} finite numbers")
    if not _is_int(state.get("step")) or state["step"] < 0:
        raise bad("field 'step': expected an int >= 0")
    if not _is_num(state.get("wall_time_s", 0.0)) or not state.get("wall_time_s", 0.0) >= 0:
        raise bad("field 'wall_time_s': expected a number >= 0")
    hist = state.get("history")
    if not isinstance(hist, list):
        raise bad("field 'history': expected a list")
    for i, h in enumerate(hist):
        if (not isinstance(h, dict) or not _is_theta(h.get("theta"), P, finite=False)
                or not all(k in h and ok(h[k]) for k, ok in _HISTORY_KEYS.items())):
            raise bad(f"field 'history[{i}]': expected a dict with {sorted(_HISTORY_KEYS) + ['theta']}")
    msgs = state.get("messages", [])
    if not isinstance(msgs, list) or not all(isinstance(m, dict) for m in msgs):
        raise bad("field 'messages': expected a list of dicts")
    adam = state.get("adam_state")
    if adam is not None:
        try:  # the structure Adam.load_state_dict accepts, with (P,) moments
            torch.optim.Adam([torch.nn.Parameter(torch.zeros(P, dtype=torch.float64))]).load_state_dict(adam)
            for st in adam["state"].values():
                if any(st[k].shape != (P,) for k in ("exp_avg", "exp_avg_sq")):
                    raise ValueError(f"moments of shape {tuple(st['exp_avg'].shape)}, expected ({P},)")
        except Exception as e:
            raise bad(f"field 'adam_state': not an Adam state for {P} parameters ({_one_line(e)})") from None
    log.info("resuming from %s (step %s, %d evaluations)", path, state["step"], len(hist))
    return state


def fit(cfg: ExperimentConfig, train: ViewSet, *, checkpoint: str | Path | None = None, resume: bool = False,
        progress: bool = True, callback=None) -> FitOutcome:
    """Optimise the parameters of ``cfg.fit.params`` on the ``train`` views.

    Args:
        cfg: the experiment config (optimiser, steps, lr, loss, tau schedule, SSAO settings).
        train: training views (float32 G-buffers; the optimistix path converts to float64).
        checkpoint: path of ``checkpoint.pt`` (written every ``fit.checkpoint_every`` Adam/LBFGS
            steps, after every solver stage, and on interrupt); ``None``: no checkpoints.
        resume: continue from ``checkpoint`` if it exists (same config required).
        progress: show a tqdm progress bar.
        callback: optional ``callback(step, theta)`` called after every optimiser step (a
            ``KeyboardInterrupt`` raised there behaves like Ctrl-C).

    Returns:
        :class:`FitOutcome`. Ctrl-C (``KeyboardInterrupt``) during the optimisation stops it and
        returns ``status="interrupted"`` with the best parameters so far (never raises).
    """
    from tqdm.auto import tqdm

    space = ParamSpace.from_config(cfg)
    ckpt = None if checkpoint is None else Path(checkpoint)
    state = _load_checkpoint(ckpt, cfg, space) if (resume and ckpt is not None) else None
    history: list = [] if state is None else list(state["history"])
    rec = _Recorder(history, 0.0 if state is None else float(state.get("wall_time_s", 0.0)), callback)
    dtype = torch.float64 if cfg.fit.optimizer in BRIDGE_OPTIMIZERS else train.reference.dtype
    views = train.to(dtype=dtype)
    theta0 = space.theta0(dtype=dtype, device=train.reference.device)
    theta = theta0.clone() if state is None else torch.as_tensor(state["theta"], dtype=dtype, device=theta0.device)
    start_step = 0 if state is None else int(state["step"])
    status = "completed"
    messages: list = [] if state is None else list(state.get("messages", []))
    steps_done = start_step
    opt = cfg.fit.optimizer
    total = cfg.fit.steps if opt == "adam" else len(tau_stages(cfg))
    bar = tqdm(total=total, initial=min(start_step, total), disable=not progress, desc=f"fit {cfg.name} [{opt}]",
               leave=False, dynamic_ncols=True)

    live = {"step": start_step, "theta": theta, "extra": None}

    def ck(step, theta_, extra=None, *, save=True, check=True):
        live.update(step=step, theta=theta_.detach().clone(), extra=extra)
        if save:
            s = {"theta": [float(x) for x in theta_.detach().double().cpu()], "step": step, "history": history,
                 "fingerprint": _fit_fingerprint(cfg), "wall_time_s": rec.elapsed(), "messages": messages,
                 "optimizer": opt, "params": list(space.fitted)}
            if extra:
                s.update(extra)
            _save_checkpoint(ckpt, s)
        if check:
            rec.check_interrupt()  # after each step / stage: a safe point for Ctrl-C

    try:
        with _deferred_sigint(rec):
            if state is None and cfg.fit.init_grid:
                theta = _grid_start(cfg, space, train, rec).to(dtype=dtype, device=theta0.device)
                live["theta"] = theta.clone()
            if opt == "adam":
                steps_done = _run_adam(cfg, space, views, theta, start_step, state, rec, bar, ck)
            elif opt == "lbfgs":
                steps_done = _run_lbfgs(cfg, space, views, theta, start_step, rec, bar, ck)
            else:
                steps_done = _run_bridge(cfg, space, views, theta, start_step, rec, bar, ck, messages)
            rec.check_interrupt()
    except KeyboardInterrupt:
        status = "interrupted"
        log.warning("interrupted after %d evaluations: keeping the best parameters so far", len(history))
    finally:
        bar.close()
        rec.interrupt_pending = False  # handled: the final checkpoint below must not raise again
    wall = rec.elapsed()
    # selection among candidates by the hard training loss (start, last iterate, best at the last tau)
    dev = train.reference.device
    cands = [theta0, theta, live["theta"].to(dtype)]
    if history:
        cands.append(torch.tensor(history[-1]["theta"], dtype=dtype, device=dev))
        last_tau = history[-1]["tau"]
        same = [h for h in history if h["tau"] == last_tau and math.isfinite(h["loss"])]
        if same:
            cands.append(torch.tensor(min(same, key=lambda h: h["loss"])["theta"], dtype=dtype, device=dev))
        finite = [h for h in history if math.isfinite(h["loss"])]
        if finite:  # the lowest relaxed loss anywhere (Adam anneals tau every step)
            cands.append(torch.tensor(min(finite, key=lambda h: h["loss"])["theta"], dtype=dtype, device=dev))
    hard: list = []
    try:
        with torch.no_grad():
            for c in cands:
                hard.append(float(objective(c.to(device=dev, dtype=train.reference.dtype), space, train, cfg, tau=0.0,
                                            lookup=cfg.ssao.eval_lookup)))
    except KeyboardInterrupt:  # a second Ctrl-C: choose among those evaluated (else the start)
        status = "interrupted"
        hard = (hard or [0.0]) + [float("inf")] * (len(cands) - max(len(hard), 1))
    best = cands[min(range(len(cands)), key=lambda i: hard[i])]
    if ckpt is not None:
        ck(live["step"], live["theta"], {**(live["extra"] or {}), "status": status}, check=False)
    log.info("fit %s [%s] %s: %d evaluations, %.1f s; hard train loss start %.5g -> selected %.5g",
             cfg.name, opt, status, len(history), wall, hard[0], min(hard))
    n_steps = sum(int(m["steps"]) for m in messages) if opt in BRIDGE_OPTIMIZERS else steps_done
    return FitOutcome(theta=[float(x) for x in best.double()], values=space.values_float(best), status=status,
                      optimizer=opt, history=history, n_evals=len(history), steps=n_steps, wall_time_s=wall,
                      messages=messages)


@torch.no_grad()
def _grid_start(cfg, space: ParamSpace, train: ViewSet, rec) -> torch.Tensor:
    """The best start (hard training loss, shipped lookup) among :data:`INIT_GRID`'s combinations
    over the fitted parameters and ``space.start``; each evaluation is recorded (``kind="grid"``)."""
    import itertools

    grids = [sorted(set(INIT_GRID[k]) | {float(space.start[k])}) for k in space.fitted]
    best, best_loss = None, float("inf")
    for combo in itertools.product(*grids):
        enc = encode_params(dict(zip(space.fitted, combo)))
        th = torch.tensor([enc[k] for k in space.fitted], dtype=train.reference.dtype, device=train.reference.device)
        loss = float(objective(th, space, train, cfg, tau=0.0, lookup=cfg.ssao.eval_lookup))
        rec.add(th, loss, 0.0, "grid")
        if loss < best_loss:
            best, best_loss = th, loss
    log.info("init grid: %d starts, best %s (hard loss %.5g)", len(rec.history),
             {k: round(v, 3) for k, v in space.values_float(best).items()}, best_loss)
    return best


def _loss_and_grad(p, space, views, cfg, tau: float, rec, bar) -> torch.Tensor:
    """One objective evaluation with its gradient into ``p.grad``; recorded and shown on the bar.
    A non-finite loss raises (never silently optimised on)."""
    loss = objective(p, space, views, cfg, tau=tau)
    if not torch.isfinite(loss):
        raise FloatingPointError(f"objective: non-finite loss {float(loss)} at theta = {p.detach().tolist()}")
    loss.backward()
    rec.add(p, float(loss.detach()), tau)
    bar.set_postfix(loss=f"{float(loss.detach()):.4g}", tau=f"{tau:.3g}")
    return loss


def _run_adam(cfg, space, views, theta, start_step, state, rec, bar, ck) -> int:
    p = torch.nn.Parameter(theta.clone())
    optim = torch.optim.Adam([p], lr=cfg.fit.lr)
    if state is not None and state.get("adam_state") is not None:
        optim.load_state_dict(state["adam_state"])  # checked by _load_checkpoint
    steps = cfg.fit.steps
    step = start_step
    for step in range(start_step, steps):
        rec.step = step
        tau = tau_at(step, steps, cfg)
        for gr in optim.param_groups:  # cosine decay lr -> lr/10 (stills the noise of late steps)
            gr["lr"] = cfg.fit.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * step / max(steps - 1, 1))))
        optim.zero_grad(set_to_none=True)
        _loss_and_grad(p, space, views, cfg, tau, rec, bar)
        optim.step()
        bar.update(1)
        ck(step + 1, p, {"adam_state": optim.state_dict()}, save=(step + 1) % cfg.fit.checkpoint_every == 0)
        if rec.callback is not None:
            rec.callback(step + 1, p.detach())
    return steps


def _run_lbfgs(cfg, space, views, theta, start_stage, rec, bar, ck) -> int:
    """One ``LBFGS.step`` per tau stage (``max_iter = fit.steps``, strong-Wolfe line search);
    checkpoints and resumes at stage granularity."""
    taus = tau_stages(cfg)
    per = cfg.fit.steps
    x = torch.nn.Parameter(theta.clone())
    for si, tau in enumerate(taus):
        if si < start_stage:
            continue
        rec.step = si
        optim = torch.optim.LBFGS([x], lr=cfg.fit.lr, max_iter=per, max_eval=2 * per, history_size=10,
                                  line_search_fn="strong_wolfe", tolerance_grad=1e-10, tolerance_change=1e-12)

        def closure():
            optim.zero_grad(set_to_none=True)
            loss = _loss_and_grad(x, space, views, cfg, tau, rec, bar)
            if rec.callback is not None:
                rec.callback(len(rec.history), x.detach())
            return loss

        optim.step(closure)
        bar.update(1)
        ck(si + 1, x)
    return len(taus)


_BRIDGES: dict = {}


def _shared_bridge(n_params: int, n_res: int, jac_mode: str, device):
    """One bridge per (P, N, Jacobian mode, device) for the whole process: the residual and the
    recorder it calls are swapped per fit through ``holder``, so a second fit of the same shapes
    reuses the jitted solvers instead of retracing/recompiling them."""
    key = (n_params, n_res, jac_mode, str(device))
    if key not in _BRIDGES:
        holder: dict = {"fn": None, "rec": None}

        def res(x, args):
            return holder["fn"](x, args)

        def on_eval(x, args, r, kind):
            rec = holder["rec"]
            if rec is not None:
                rec.add(x, float((r.detach() ** 2).sum()), float(args[0]), kind)

        from .bridge import TorchResidualBridge

        br = TorchResidualBridge(res, n_params=n_params, n_residuals=n_res, n_args=1, device=device,
                                 jac_mode=jac_mode, on_eval=on_eval)
        _BRIDGES.clear()  # keep one: each holds compiled solvers
        _BRIDGES[key] = (br, holder)
    return _BRIDGES[key]


def _run_bridge(cfg, space, views, theta, start_stage, rec, bar, ck, messages) -> int:
    from .bridge import solve

    taus = tau_stages(cfg)
    n_res = views.n_covered

    _kernel_noise(cfg, torch.float64, views.reference.device)  # outside torch.func (random generation)

    def wrapped(x, args):
        return residual(x, space, views, cfg, tau=float(args[0]))

    bridge, holder = _shared_bridge(space.size, n_res, _jac_mode(cfg), views.reference.device)
    holder["fn"], holder["rec"] = wrapped, rec
    try:
        x = theta.detach().double().cpu().numpy()
        steps_total = 0
        for si, tau in enumerate(taus):
            if si < start_stage:
                continue
            rec.step = si
            sol = solve(bridge, x, [tau], method=cfg.fit.optimizer, rtol=cfg.fit.rtol, atol=cfg.fit.atol,
                        max_steps=cfg.fit.steps, throw=False)
            steps_total += sol.steps
            messages.append({"stage": si, "tau": tau, "result": sol.result, "message": sol.message, "steps": sol.steps,
                             "n_calls": sol.n_calls, "n_jac_calls": sol.n_jac_calls, "wall_time_s": sol.wall_time_s})
            log.info("stage %d (tau %.3g): %s after %d steps (%d + %d evaluations)", si, tau, sol.result, sol.steps,
                     sol.n_calls, sol.n_jac_calls)
            if np.isfinite(sol.x).all():
                x = sol.x
            bar.update(1)
            ck(si + 1, torch.as_tensor(x))
            if rec.callback is not None:
                rec.callback(si + 1, torch.as_tensor(x))
    finally:
        holder["fn"], holder["rec"] = None, None
    return len(taus)


def _jac_mode(cfg) -> str:
    """How the bridge gets the residual's Jacobian: ``"jacfwd"`` (``torch.func.jacfwd``) for the
    nearest lookup; ``"double_vjp"`` (:func:`ssao_torch.bridge.jacobian_double_vjp`, the same
    columns from reverse passes) for the bilinear one, since ``grid_sample`` has no forward-mode AD
    and neither has the kornia bilateral blur."""
    return "jacfwd" if cfg.fit.lookup == "nearest" and cfg.ssao.blur != "bilateral" else "double_vjp"


# ------------------------------------------------------------------------------ evaluation
@torch.no_grad()
def evaluate_params(values: dict[str, float], views: ViewSet, cfg: ExperimentConfig) -> tuple[dict, torch.Tensor]:
    """Hard (tau = 0) metrics with the shipped lookup ``cfg.ssao.eval_lookup``.

    Args:
        values: relative parameter values ``{radius, bias, power, strength}`` (floats).
        views: the views to evaluate.
        cfg: the experiment.

    Returns:
        ``(metrics, ao)``: ``metrics`` = :func:`ssao_torch.metrics.evaluate` over all views pooled
        plus ``"per_scene"`` (the same per scene) and ``"loss"`` (the configured loss);
        ``ao`` the ``(B, 1, H, W)`` rendered AO.
    """
    dt = views.reference.dtype
    vals = {k: torch.tensor(float(values[k]), dtype=dt, device=views.reference.device) for k in PARAM_NAMES}
    ao = render(vals, views, cfg, tau=0.0, lookup=cfg.ssao.eval_lookup)
    ref, m = views.reference.to(ao.dtype), views.mask
    out = evaluate(ao, ref, m)
    out["loss"] = float(image_loss(cfg.fit.loss, ao, ref, m))
    out["per_scene"] = {}
    for sc in dict.fromkeys(views.scenes):
        idx = torch.tensor([i for i, s in enumerate(views.scenes) if s == sc], device=ao.device)
        out["per_scene"][sc] = evaluate(ao[idx], ref[idx], m[idx])
    return out, ao


@torch.no_grad()
def hard_loss_trace(outcome: FitOutcome, views: ViewSet, cfg: ExperimentConfig, *, max_points: int | None = None,
                    space: ParamSpace | None = None) -> list[dict]:
    """The hard (tau = 0, shipped lookup) loss of the iterates in ``outcome.history``.

    Args:
        outcome: a :class:`FitOutcome`.
        views: the views (normally the training views).
        cfg: the experiment (its ``fit.params`` must be those of the fit).
        max_points: evaluate at most this many iterates (evenly spaced, the last always
            included); ``None``: all distinct iterates.

    Returns:
        One dict per evaluated iterate: ``eval``, ``time_s``, ``hard_loss``, ``theta``.
    """
    space = space or ParamSpace.from_config(cfg)
    hist = outcome.history
    if not hist:
        return []
    idx = list(range(len(hist)))
    if max_points is not None and len(idx) > max_points:
        step = (len(idx) - 1) / max(max_points - 1, 1)
        idx = sorted({round(i * step) for i in range(max_points)} | {len(hist) - 1})
    out, seen = [], {}
    dt = views.reference.dtype
    for i in idx:
        h = hist[i]
        key = tuple(h["theta"])
        if key not in seen:
            th = torch.tensor(h["theta"], dtype=dt, device=views.reference.device)
            seen[key] = float(objective(th, space, views, cfg, tau=0.0, lookup=cfg.ssao.eval_lookup))
        out.append({"eval": h["eval"], "time_s": h["time_s"], "hard_loss": seen[key], "theta": h["theta"]})
    return out


def time_to_within(trace: list[dict], target: float) -> dict | None:
    """First entry of a :func:`hard_loss_trace` with ``hard_loss <= target`` (``None`` if never)."""
    for t in trace:
        if t["hard_loss"] <= target:
            return t
    return None


# ------------------------------------------------------------------------------ the run
@dataclass
class FitResult:
    """What :func:`run_fit` returns (the same content as ``RUN_DIR/params.json``).

    Attributes:
        status: ``"completed"`` or ``"interrupted"``.
        values: fitted relative values ``{radius, bias, power, strength}`` (radius/bias ÷ d).
        metrics: ``{"baseline"|"fitted": {"train"|"test": metrics}}`` (hard, shipped lookup).
        outcome: the :class:`FitOutcome` (history included).
        info: the ``params.json`` dict.
        out_dir: the run folder; ``params_path``, ``report_path``: files in it.
    """

    status: str
    values: dict
    metrics: dict
    outcome: FitOutcome
    info: dict
    out_dir: Path
    params_path: Path
    report_path: Path


def _versions() -> dict:
    from importlib import metadata

    from . import __version__

    v = {"ssao_torch": __version__, "python": platform.python_version(), "platform": platform.platform()}
    for pkg in ("torch", "numpy", "kornia", "jax", "optimistix", "equinox", "embreex", "trimesh"):
        try:
            v[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            v[pkg] = None
    return v


def _param_block(values: dict, space: ParamSpace | None = None) -> dict:
    out = {"radius_over_d": values["radius"], "bias_over_d": values["bias"], "power": values["power"],
           "strength": values["strength"]}
    if space is not None:
        out["fitted_parameters"] = list(space.fitted)
    return out


def _absolute(values: dict, distances: dict) -> dict:
    return {sc: {"d": d, "radius": values["radius"] * d, "bias": values["bias"] * d, "power": values["power"],
                 "strength": values["strength"]} for sc, d in distances.items()}


class RunFolderError(ValueError):
    """A run folder :func:`run_fit` refuses as given: a path that is a file, a non-empty folder
    without ``resume=True``/``overwrite=True``, both at once, or ``overwrite=True`` on a folder that
    holds no run. The message is one line naming the folder and what to do."""


#: Files a run writes into its folder (``views/`` holds the PNG panels); ``overwrite=True``
#: removes exactly these (and the temporaries of an interrupted write), nothing else.
RUN_FILES = ("params.json", "report.md", "loss_curve.png", "checkpoint.pt", "fit.log")
_RUN_MARKERS = ("params.json", "checkpoint.pt", "fit.log")


def _is_run_temp(name: str) -> bool:
    # _io.atomic_write's temporaries (".<name>.<random>.tmp<suffix>") and the old fixed ones
    import re

    return bool(re.fullmatch(r"\..+\.tmp(\.[A-Za-z0-9]+)?", name)) or name.endswith((".pt.tmp", ".json.tmp"))


def _prepare_run_folder(out: Path, *, resume: bool, overwrite: bool) -> list[Path]:
    """Check ``out`` against ``resume``/``overwrite`` and create it; returns the previous run's
    files removed (``overwrite=True``). Raises :class:`RunFolderError`."""
    if not isinstance(resume, bool) or not isinstance(overwrite, bool):
        raise TypeError(f"resume, overwrite: expected bools, got {type(resume).__name__}, {type(overwrite).__name__}")
    if resume and overwrite:
        raise RunFolderError(f"run folder {out}: resume=True continues it and overwrite=True replaces it; "
                             f"pass one of them")
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"run folder {out}: exists and is not a folder; choose another path")
    out.mkdir(parents=True, exist_ok=True)
    entries = sorted(out.iterdir())
    if not entries or resume:
        return []
    if not overwrite:
        raise RunFolderError(f"run folder {out} is not empty ({len(entries)} entries); pass resume=True to continue "
                             f"it or overwrite=True to replace it (CLI: --resume / --overwrite)")
    if not any((out / m).is_file() for m in _RUN_MARKERS):
        raise RunFolderError(f"run folder {out}: overwrite=True, but it holds no run ({', '.join(_RUN_MARKERS)} "
                             f"missing); refusing to delete anything in it, choose an empty or new folder")
    removed = []
    for p in entries:
        if p.is_file() and (p.name in RUN_FILES or _is_run_temp(p.name)):
            removed.append(p)
    views = out / "views"
    if views.is_dir() and not views.is_symlink():
        removed += [p for p in sorted(views.iterdir()) if p.is_file() and (p.suffix == ".png" or _is_run_temp(p.name))]
    for p in removed:
        p.unlink()
    if views.is_dir() and not views.is_symlink() and not any(views.iterdir()):
        views.rmdir()
    return removed


def _panel_names(split: str, vs: ViewSet) -> list[str]:
    """``<split>_<scene>_<view>`` stems of the view panels (scene names checked: no paths)."""
    return [check_stem(f"{split}_{sc}_{v}", f"view panel name (split {split!r}, scene {sc!r}, view {v})")
            for sc, v in zip(vs.scenes, vs.views)]


def run_fit(config, out_dir, *, resume: bool = False, overwrite: bool = False, progress: bool = True, callback=None,
            dataset: Dataset | None = None, device=None, panels: bool = True, hard_trace_points: int = 25) -> FitResult:
    """The whole pipeline: data set (cached) → fit → evaluation → run folder.

    Args:
        config: an :class:`ExperimentConfig`, a TOML path or a bundled config name (``"demo"``).
        out_dir: the run folder (created). It receives ``params.json`` (fitted radius/bias/power/
            strength as multiples of d and absolute per scene; S, kernel seed/shape, range check,
            blur, lookups; hard-algorithm metrics before/after on train and test views; the
            config, seed and versions; status), ``views/<split>_<scene>_<view>.png`` panels, a
            loss-curve plot ``loss_curve.png``, ``report.md``, ``fit.log`` and ``checkpoint.pt``,
            each written atomically (a temporary file, then a rename: an interrupted write never
            leaves a half file). Panel names are built from scene names, which must be file-name
            stems (:func:`ssao_torch._io.check_stem`): nothing is written outside ``out_dir``.
        resume: continue from ``out_dir/checkpoint.pt`` (same config required; a folder without
            one starts from scratch).
        overwrite: replace the previous run in a non-empty ``out_dir``: its files
            (:data:`RUN_FILES`, ``views/*.png``) are removed first; other files are kept.
        progress: show tqdm progress bars.
        callback: passed to :func:`fit` (``callback(step, theta)`` after each step).
        dataset: a prebuilt :class:`~ssao_torch.dataset.Dataset` (default: :func:`build_dataset`).
        device: torch device of the data set when it is built here.
        panels: write the PNG panels.
        hard_trace_points: iterates re-evaluated with the hard algorithm for the loss plot.

    Returns:
        :class:`FitResult`. A Ctrl-C during the optimisation (or the loss-curve trace) still writes
        a valid run folder with ``"status": "interrupted"`` and the best parameters so far.

    Raises:
        RunFolderError: ``out_dir`` is a file, or a non-empty folder and neither ``resume`` nor
            ``overwrite`` is set (or both are), or ``overwrite`` names a folder without a run.
        CheckpointError: ``resume=True`` and ``checkpoint.pt`` is unusable (see :func:`fit`).
        ValueError: a scene name that is not a file-name stem (with ``panels=True``).
    """
    cfg = load_config(config)
    out = Path(out_dir)
    removed = _prepare_run_folder(out, resume=resume, overwrite=overwrite)
    handler = logging.FileHandler(path_under(out, "fit.log"))
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    log.addHandler(handler)
    if log.level == logging.NOTSET or log.level > logging.INFO:
        log.setLevel(logging.INFO)
    try:
        if overwrite and removed:
            log.warning("overwriting existing run folder %s (removed %d files of the previous run)", out, len(removed))
        torch.manual_seed(cfg.seed)
        t0 = time.perf_counter()
        data = dataset if dataset is not None else build_dataset(cfg, device=device)
        t_data = time.perf_counter() - t0
        splits = [(sp, vs) for sp, vs in (("train", data.train), ("test", data.test)) if vs is not None]
        names = {sp: _panel_names(sp, vs) for sp, vs in splits} if panels else {}  # before any work
        log.info("data set: %d train views, %d test views (%.1f s)", data.train.batch_size,
                 0 if data.test is None else data.test.batch_size, t_data)
        space = ParamSpace.from_config(cfg)
        outcome = fit(cfg, data.train, checkpoint=path_under(out, "checkpoint.pt"), resume=resume, progress=progress,
                      callback=callback)
        status = outcome.status
        base = baseline_params()
        metrics = {"baseline": {}, "fitted": {}}
        imgs = {}
        for split, vs in splits:
            mb, aob = evaluate_params(base, vs, cfg)
            mf, aof = evaluate_params(outcome.values, vs, cfg)
            metrics["baseline"][split], metrics["fitted"][split] = mb, mf
            imgs[split] = (vs, aob, aof)
        try:
            trace = hard_loss_trace(outcome, data.train, cfg, max_points=hard_trace_points, space=space)
        except KeyboardInterrupt:  # only the loss plot's hard points are lost; resume recomputes them
            log.warning("interrupted while tracing the hard loss: the loss curve has no hard-loss points")
            status, trace = "interrupted", []
        info = {
            "name": cfg.name,
            "status": status,
            "seed": cfg.seed,
            "fitted": _param_block(outcome.values, space),
            "baseline": _param_block(base),
            "fitted_absolute": _absolute(outcome.values, data.distances),
            "baseline_absolute": _absolute(base, data.distances),
            "distance_over_scale": cfg.reference.distance,
            "ssao": {"samples": cfg.ssao.samples, "kernel_seed": cfg.ssao.kernel_seed,
                     "kernel_shape": cfg.ssao.kernel_shape, "range_check": cfg.ssao.range_check,
                     "blur": cfg.ssao.blur, "eval_lookup": cfg.ssao.eval_lookup, "eval_tau": 0.0,
                     "fit_lookup": cfg.fit.lookup},
            "fit": {"loss": cfg.fit.loss, "tau_start": cfg.fit.tau_start, "tau_end": cfg.fit.tau_end,
                    "tau_schedule": cfg.fit.tau_schedule},
            "metrics": metrics,
            "metrics_note": "hard algorithm (tau = 0) with ssao.eval_lookup, mean over covered pixels of all views",
            "optimizer": {"name": outcome.optimizer, "n_evals": outcome.n_evals, "steps": outcome.steps,
                          "wall_time_s": outcome.wall_time_s, "messages": outcome.messages,
                          "theta": outcome.theta},
            "hard_loss_trace": [{k: t[k] for k in ("eval", "time_s", "hard_loss")} for t in trace],
            "reference_noise_mae": float((data.train.stderr[data.train.mask]).mean()),
            "dataset_time_s": t_data,
            "views": {"train": [f"{s}:{v}" for s, v in zip(data.train.scenes, data.train.views)],
                      "test": [] if data.test is None else [f"{s}:{v}" for s, v in zip(data.test.scenes, data.test.views)]},
            "config": cfg.to_dict(),
            "config_source": cfg.source,
            "versions": _versions(),
        }
        params_path = atomic_write_text(path_under(out, "params.json"), json.dumps(info, indent=2))
        from .report import plot_loss_curve, save_panels, write_markdown

        images = []
        if panels:
            views_dir = path_under(out, "views")
            for split, (vs, aob, aof) in imgs.items():
                ps = save_panels(vs.reference, aob, aof, vs.mask, names[split], views_dir)
                images += [p.relative_to(out).as_posix() for p in ps]
        plot_loss_curve(outcome.history, path_under(out, "loss_curve.png"), hard_trace=trace,
                        title=f"{cfg.name}: {outcome.optimizer}, loss {cfg.fit.loss}")
        report_path = write_markdown(info, path_under(out, "report.md"), images=images, loss_plot="loss_curve.png")
        ft, bt = metrics["fitted"].get("test") or metrics["fitted"]["train"], \
            metrics["baseline"].get("test") or metrics["baseline"]["train"]
        log.info("%s: MAE baseline %.4f -> fitted %.4f (%s views); report %s", cfg.name, bt["mae"], ft["mae"],
                 "test" if "test" in metrics["fitted"] else "train", report_path)
        return FitResult(status, outcome.values, metrics, outcome, info, out, params_path, report_path)
    finally:
        log.removeHandler(handler)
        handler.close()
