r"""The fitter's parametrisation: an unconstrained vector ``θ`` ↔ relative SSAO settings.

The four fitted scalars are multiples of each view's reference distance ``d`` (radius, bias)
or absolute (power, strength), so that scenes of different size share one parameter set::

    radius   = d · exp(θ_r)          (> 0, no upper cap)
    bias     = d · softplus(θ_b)     (≥ 0 in practice, > 0 mathematically; can approach 0)
    power    = exp(θ_p)              (> 0, no upper cap)
    strength = exp(θ_k)              (> 0; ao' = 1 − k (1 − ao), not clamped)

``fit.params`` may also name two per-sample tensors (:data:`TENSOR_PARAMS`):

* ``"kernel"`` — the ``S`` tangent-space offsets, 4 numbers ``(a, b, c, l)`` per sample::

      k_i = sigmoid(l_i) · n_i / |n_i|,   n_i = (a_i, b_i, exp(c_i))   (hemisphere kernel_shape)
                                          n_i = (a_i, b_i, c_i)        (sphere)

  so ``|k_i| < 1`` (inside the unit ball) and, for the hemisphere, ``z > 0`` always. The start is
  the configured kernel (``[ssao] kernel_pattern``/``kernel_seed``), encoded exactly up to rounding
  (lengths clipped to ``[1e-6, 1 − 1e-6]``, hemisphere ``z`` raised to ``1e-6``).
* ``"weights"`` — one weight per sample, ``w = S · softmax(θ_w)`` (``> 0``, mean 1; the estimator
  uses ``w / Σw``). The start is all ones.

Layout of ``θ``: the fitted scalars (in :data:`PARAM_NAMES` order), then the kernel block (``4S``,
sample-major ``(a, b, c, l)``), then the weights block (``S``); :meth:`ParamSpace.layout` gives the
slices. (θ is clamped to ±:data:`THETA_MAX` first, a guard against solver steps that would
overflow.) Only the names in ``fit.params`` are optimised; the other scalars stay at their starting
value (``fit.init``, default the baseline), an unfitted kernel is the configured one and unfitted
weights are ``None`` (all equal). **Baseline**: LearnOpenGL's defaults scaled to the reference
distance, :meth:`SSAOSettings.scaled(d) <ssao_torch.settings.SSAOSettings.scaled>` (radius = d,
bias = 0.05·d, power = 1, strength = 1), with the same S, kernel and blur.
:meth:`ParamSpace.settings` builds the per-view :class:`~ssao_torch.settings.SSAOSettings`.

Plain data (``params.json``): :func:`param_block` writes values (tensors as nested lists) and
:func:`values_from_block` reads them back, checked (:func:`check_kernel_values`,
:func:`check_weight_values`).

>>> baseline_params()
{'radius': 1.0, 'bias': 0.05, 'power': 1.0, 'strength': 1.0}
>>> {k: round(v, 6) for k, v in encode_params({"radius": 1.0, "power": 2.0}).items()}
{'radius': 0.0, 'power': 0.693147}
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType

import torch
import torch.nn.functional as F

from .._math import inv_softplus
from ..settings import SSAOSettings
from .config import PARAMS, SCALAR_PARAMS, TENSOR_PARAMS, ExperimentConfig

__all__ = ["PARAM_NAMES", "TENSOR_PARAMS", "ALL_PARAMS", "INIT_GRID", "THETA_MAX", "THETA_START", "clip_start", "baseline_params", "encode_params",
           "decode_params", "encode_kernel", "decode_kernel", "encode_weights", "decode_weights", "ParamSpace",
           "param_block", "values_from_block", "as_value_tensors", "check_kernel_values", "check_weight_values"]

#: the scalar parameters (every values dict has all four)
PARAM_NAMES = SCALAR_PARAMS
#: every name ``fit.params`` may hold: the scalars, then ``"kernel"`` and ``"weights"``
ALL_PARAMS = PARAMS
#: ``fit.init_grid``: candidate starting values per parameter (relative), all combinations over the
#: fitted parameters, each also with its start value (from the baseline: 3 × 4 × 4 = 48 hard SSAO
#: evaluations for radius, bias, power)
INIT_GRID = MappingProxyType({"radius": (0.5, 1.0, 2.0), "bias": (0.02, 0.1, 0.25), "power": (0.5, 1.0, 2.0, 4.0),
             "strength": (0.5, 1.0)})
#: θ is clamped to [−THETA_MAX, THETA_MAX] before decoding (e^12 ≈ 1.6·10⁵: never a real optimum)
THETA_MAX = 12.0
#: encoded starting points are clipped to ±THETA_START: inside the clamp, whose gradient is 0 outside
#: (a start at bias = 0 would encode to softplus⁻¹(1e-6) ≈ −13.8 and never move)
THETA_START = THETA_MAX - 2.0


def clip_start(theta: float) -> float:
    """An encoded starting value clipped to [−THETA_START, THETA_START] (see :data:`THETA_START`)."""
    return min(max(theta, -THETA_START), THETA_START)
#: the encoded kernel's lengths are clipped to [_LEN_EPS, 1 − _LEN_EPS], hemisphere z to >= _LEN_EPS
_LEN_EPS = 1e-6


def baseline_params() -> dict[str, float]:
    """The baseline as relative values: :meth:`SSAOSettings.scaled` at ``d = 1``, i.e.
    ``{radius: 1, bias: 0.05, power: 1, strength: 1}`` (radius/bias as multiples of d)."""
    s = SSAOSettings.scaled(1.0)
    return {k: float(getattr(s, k)) for k in PARAM_NAMES}


def encode_params(values: dict[str, float]) -> dict[str, float]:
    """Relative values (radius/d, bias/d, power, strength) → unconstrained θ per name."""
    out = {}
    for k, v in values.items():
        if k not in PARAM_NAMES:
            raise ValueError(f"values: unknown parameter {k!r}; expected names from {list(PARAM_NAMES)}")
        v = float(v)
        if not math.isfinite(v) or v < 0 or (v == 0 and k != "bias"):
            raise ValueError(f"values[{k!r}]: expected a finite value {'>= 0' if k == 'bias' else '> 0'}, got {v}")
        out[k] = clip_start(inv_softplus(v) if k == "bias" else math.log(v))
    return out


def decode_params(theta: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Unconstrained θ per name (tensors) → relative values (differentiable)."""
    return {k: (F.softplus(t) if k == "bias" else torch.exp(t)) for k, t in theta.items()}


# ---------------------------------------------------------------------------------- tensors
def check_kernel_values(kernel, name: str = "kernel", *, shape: str = "hemisphere", samples: int | None = None,
                        tol: float = 1e-6) -> torch.Tensor:
    """A kernel read from data: ``(S, 3)`` finite, inside the unit ball (``|k_i| <= 1 + tol``) and,
    for ``shape = "hemisphere"``, in the upper half (``z >= −tol``); ``S`` = ``samples`` if given.
    Returns it as a float64 tensor. ``ValueError`` naming ``name``."""
    try:
        k = torch.as_tensor(kernel, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name}: expected an (S, 3) array of numbers, got {type(kernel).__name__}") from None
    if k.dim() != 2 or k.shape[1] != 3 or k.shape[0] < 1:
        raise ValueError(f"{name}: expected shape (S, 3) with S >= 1, got {tuple(k.shape)}")
    if samples is not None and k.shape[0] != samples:
        raise ValueError(f"{name}: expected S = {samples} samples (shape ({samples}, 3)), got {tuple(k.shape)}")
    if not bool(torch.isfinite(k).all()):
        raise ValueError(f"{name}: expected finite values")
    n = k.norm(dim=1)
    if bool((n > 1 + tol).any()):
        i = int(n.argmax())
        raise ValueError(f"{name}: expected offsets inside the unit ball (|k| <= 1), got |k[{i}]| = {float(n[i]):.6g}")
    if shape == "hemisphere" and bool((k[:, 2] < -tol).any()):
        i = int(k[:, 2].argmin())
        raise ValueError(f"{name}: expected a hemisphere kernel (z >= 0), got k[{i}].z = {float(k[i, 2]):.6g}")
    return k


def check_weight_values(weights, name: str = "weights", *, samples: int | None = None) -> torch.Tensor:
    """Weights read from data: ``(S,)`` finite, ``>= 0``, not all zero (float64). ``ValueError``
    naming ``name``."""
    try:
        w = torch.as_tensor(weights, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{name}: expected an (S,) array of numbers, got {type(weights).__name__}") from None
    if w.dim() != 1 or w.shape[0] < 1:
        raise ValueError(f"{name}: expected shape (S,) with S >= 1, got {tuple(w.shape)}")
    if samples is not None and w.shape[0] != samples:
        raise ValueError(f"{name}: expected one weight per sample (shape ({samples},)), got {tuple(w.shape)}")
    if not bool(torch.isfinite(w).all()):
        raise ValueError(f"{name}: expected finite values")
    if bool((w < 0).any()):
        raise ValueError(f"{name}: expected weights >= 0, got min {float(w.min()):.6g}")
    if not bool((w > 0).any()):
        raise ValueError(f"{name}: expected at least one weight > 0, got all zero")
    return w


def encode_kernel(kernel: torch.Tensor, shape: str = "hemisphere") -> torch.Tensor:
    """``(S, 3)`` offsets (inside the unit ball; ``z >= 0`` for the hemisphere) → ``(S, 4)``
    unconstrained ``(a, b, c, l)`` (float64). Inverse of :func:`decode_kernel` up to the clipping
    of lengths to ``[1e-6, 1 − 1e-6]`` and of hemisphere ``z`` to ``>= 1e-6``."""
    k = check_kernel_values(kernel, "kernel", shape=shape)
    n = k.norm(dim=1, keepdim=True)
    d = torch.where(n > 0, k / n.clamp_min(1e-300), k.new_tensor([0.0, 0.0, 1.0]))
    ln = n[:, 0].clamp(_LEN_EPS, 1.0 - _LEN_EPS)
    logit = torch.log(ln) - torch.log1p(-ln)
    if shape == "hemisphere":
        c = torch.log(d[:, 2].clamp_min(_LEN_EPS))
        return torch.stack((d[:, 0], d[:, 1], c, logit), dim=1)
    return torch.stack((d[:, 0], d[:, 1], d[:, 2], logit), dim=1)


def decode_kernel(theta: torch.Tensor, shape: str = "hemisphere") -> torch.Tensor:
    """``(S, 4)`` unconstrained → ``(S, 3)`` offsets, differentiable (see the module docstring)."""
    a, b, c, l = theta.unbind(dim=1)
    z = torch.exp(c) if shape == "hemisphere" else c
    n = torch.stack((a, b, z), dim=1)
    norm = torch.sqrt((n * n).sum(dim=1, keepdim=True).clamp_min(1e-24))
    return torch.sigmoid(l)[:, None] * n / norm


def encode_weights(weights) -> torch.Tensor:
    """``(S,)`` weights ``>= 0`` (not all zero) → unconstrained ``(S,)`` (float64, mean 0); zero
    weights become ``1e-6`` of the mean."""
    w = check_weight_values(weights)
    w = w / w.mean()
    t = torch.log(w.clamp_min(_LEN_EPS))
    return t - t.mean()


def decode_weights(theta: torch.Tensor) -> torch.Tensor:
    """``(S,)`` unconstrained → ``S · softmax(θ)`` (``> 0``, mean 1), differentiable."""
    return theta.shape[0] * torch.softmax(theta, dim=0)


def as_value_tensors(values: dict, *, dtype=torch.float32, device=None) -> dict[str, torch.Tensor]:
    """Relative values as tensors: the four scalars as 0-d tensors (required), ``"kernel"``
    ``(S, 3)`` and ``"weights"`` ``(S,)`` when present (floats, nested lists or tensors)."""
    out = {k: torch.as_tensor(float(values[k]), dtype=dtype, device=device) for k in PARAM_NAMES}
    for k in TENSOR_PARAMS:
        if values.get(k) is not None:
            out[k] = torch.as_tensor(values[k], dtype=dtype, device=device)
    return out


# ---------------------------------------------------------------------------------- the space
@dataclass(frozen=True, eq=False)
class ParamSpace:
    """Which parameters are fitted (``fitted``, in :data:`ALL_PARAMS` order) and the values of all
    at the start (``start``: the four relative scalars; ``"kernel"`` an ``(S, 3)`` and
    ``"weights"`` an ``(S,)`` float64 tensor when fitted). ``kernel_shape`` decides the kernel's
    constraint (hemisphere: ``z > 0``)."""

    fitted: tuple[str, ...]
    start: dict
    kernel_shape: str = "hemisphere"

    def __post_init__(self):
        for k in self.fitted:
            if k not in ALL_PARAMS:
                raise ValueError(f"fitted: unknown parameter {k!r}; expected names from {list(ALL_PARAMS)}")
        for k in TENSOR_PARAMS:
            if k in self.fitted and self.start.get(k) is None:
                raise ValueError(f"start: {k!r} is fitted but has no start tensor")
        if "kernel" in self.fitted and "weights" in self.fitted and \
                self.start["kernel"].shape[0] != self.start["weights"].shape[0]:
            raise ValueError(f"start: kernel has {self.start['kernel'].shape[0]} samples, weights "
                             f"{self.start['weights'].shape[0]}")

    @staticmethod
    def from_config(cfg: ExperimentConfig) -> "ParamSpace":
        s = cfg.ssao.settings
        start = {**baseline_params(), **cfg.fit.init}
        if "kernel" in cfg.fit.params:
            start["kernel"] = s.kernel_tensor(dtype=torch.float64)
        if "weights" in cfg.fit.params:
            w = s.weights_tensor(dtype=torch.float64) if hasattr(s, "weights_tensor") else None
            start["weights"] = torch.ones(s.samples, dtype=torch.float64) if w is None else w
        return ParamSpace(tuple(p for p in ALL_PARAMS if p in cfg.fit.params), start, s.kernel_shape)

    @property
    def scalars(self) -> tuple[str, ...]:
        """The fitted scalars (the first entries of θ)."""
        return tuple(k for k in self.fitted if k in PARAM_NAMES)

    @property
    def samples(self) -> int | None:
        """S of the fitted kernel/weights (``None`` when neither is fitted)."""
        for k in TENSOR_PARAMS:
            if k in self.fitted:
                return int(self.start[k].shape[0])
        return None

    def layout(self) -> dict[str, slice]:
        """``{name: slice of θ}``: one entry per fitted scalar, ``4S`` for the kernel, ``S`` for the weights."""
        out, i = {}, 0
        for k in self.fitted:
            n = 1 if k in PARAM_NAMES else (4 if k == "kernel" else 1) * self.samples
            out[k] = slice(i, i + n)
            i += n
        return out

    @property
    def size(self) -> int:
        """``P``, the length of θ."""
        return sum(s.stop - s.start for s in self.layout().values())

    def theta0(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """``(P,)`` unconstrained starting vector."""
        enc = encode_params({k: self.start[k] for k in self.scalars})
        parts = [torch.tensor([enc[k] for k in self.scalars], dtype=torch.float64)]
        if "kernel" in self.fitted:
            parts.append(encode_kernel(self.start["kernel"], self.kernel_shape).reshape(-1))
        if "weights" in self.fitted:
            parts.append(encode_weights(self.start["weights"]))
        return torch.cat(parts).to(dtype=dtype, device=device)

    def values(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        """``θ (P,)`` → relative values: the four scalars (0-d tensors), plus ``"kernel"``
        ``(S, 3)`` / ``"weights"`` ``(S,)`` when fitted (grad flows to ``θ``)."""
        if not isinstance(theta, torch.Tensor) or theta.shape != (self.size,):
            got = tuple(theta.shape) if isinstance(theta, torch.Tensor) else type(theta).__name__
            raise ValueError(f"theta: expected shape ({self.size},) for parameters {list(self.fitted)}, got {got}")
        # a safeguard against solver steps to absurd values (exp overflow): |θ| <= THETA_MAX
        th = theta.clamp(-THETA_MAX, THETA_MAX)
        lay = self.layout()
        fitted = decode_params({k: th[lay[k].start] for k in self.scalars})
        out = {}
        for k in PARAM_NAMES:
            out[k] = fitted[k] if k in fitted else torch.tensor(float(self.start[k]), dtype=theta.dtype, device=theta.device)
        if "kernel" in lay:
            out["kernel"] = decode_kernel(th[lay["kernel"]].reshape(-1, 4), self.kernel_shape)
        if "weights" in lay:
            out["weights"] = decode_weights(th[lay["weights"]])
        return out

    def values_float(self, theta) -> dict:
        """:meth:`values` as plain data: floats for the scalars, nested lists for ``kernel``/``weights``."""
        t = torch.as_tensor(theta, dtype=torch.float64)
        out = {}
        for k, v in self.values(t).items():
            out[k] = float(v) if v.dim() == 0 else v.detach().cpu().tolist()
        return out

    @staticmethod
    def settings(values: dict, distance: torch.Tensor, fixed: SSAOSettings) -> SSAOSettings:
        """Relative ``values`` (0-d tensors or floats; optional ``"kernel"`` ``(S, 3)`` and
        ``"weights"`` ``(S,)``, tensors or nested lists) and the views' ``(B,)`` reference
        distances → the per-view :class:`~ssao_torch.settings.SSAOSettings` (radius = d·value,
        bias = d·value: ``(B,)`` tensors; power, strength as given; the kernel/weights replace
        ``fixed``'s), the rest from ``fixed``."""
        d = distance
        v = {k: torch.as_tensor(values[k], dtype=d.dtype, device=d.device) for k in PARAM_NAMES}
        extra = {}
        for k in TENSOR_PARAMS:
            if values.get(k) is not None:
                extra[k] = torch.as_tensor(values[k], dtype=d.dtype, device=d.device)
        return fixed.replace(radius=d * v["radius"], bias=d * v["bias"], power=v["power"], strength=v["strength"],
                             **extra)


# ---------------------------------------------------------------------------------- plain data
def param_block(values: dict, space: ParamSpace | None = None) -> dict:
    """``params.json``'s ``"fitted"``/``"baseline"`` block of relative values: ``radius_over_d``,
    ``bias_over_d``, ``power``, ``strength`` (floats), ``kernel`` (``S`` lists of 3 floats,
    tangent space, in radii) and ``weights`` (``S`` floats) when present, and ``fitted_parameters``
    (with ``space``). Drop-in for ``fit.run._param_block``; :func:`values_from_block` reads it."""
    out = {"radius_over_d": float(values["radius"]), "bias_over_d": float(values["bias"]),
           "power": float(values["power"]), "strength": float(values["strength"])}
    for k in TENSOR_PARAMS:
        v = values.get(k)
        if v is not None:
            out[k] = torch.as_tensor(v, dtype=torch.float64).detach().cpu().tolist()
    if space is not None:
        out["fitted_parameters"] = list(space.fitted)
    return out


def values_from_block(block: dict, *, name: str = "fitted", kernel_shape: str = "hemisphere",
                      samples: int | None = None) -> dict:
    """Inverse of :func:`param_block`: the values dict (floats; ``kernel``/``weights`` as float64
    tensors when present, checked: :func:`check_kernel_values` with ``kernel_shape``,
    :func:`check_weight_values`; ``samples`` = the expected S). ``ValueError`` naming
    ``<name>.<key>``."""
    if not isinstance(block, dict):
        raise ValueError(f"{name}: expected an object, got {type(block).__name__}")
    out = {}
    for key, k in (("radius_over_d", "radius"), ("bias_over_d", "bias"), ("power", "power"), ("strength", "strength")):
        if key not in block:
            if k == "strength":
                out[k] = 1.0
                continue
            raise ValueError(f"{name}: missing key {key!r}")
        v = block[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise ValueError(f"{name}.{key}: expected a finite number, got {v!r}")
        out[k] = float(v)
    if block.get("kernel") is not None:
        out["kernel"] = check_kernel_values(block["kernel"], f"{name}.kernel", shape=kernel_shape, samples=samples)
        samples = out["kernel"].shape[0]
    if block.get("weights") is not None:
        out["weights"] = check_weight_values(block["weights"], f"{name}.weights", samples=samples)
    return out
