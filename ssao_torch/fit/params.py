r"""The fitter's parametrisation: an unconstrained vector ``θ`` ↔ relative SSAO settings.

The four fitted settings are multiples of each view's reference distance ``d`` (radius, bias)
or absolute (power, strength), so that scenes of different size share one parameter set::

    radius   = d · exp(θ_r)          (> 0, no upper cap)
    bias     = d · softplus(θ_b)     (≥ 0 in practice, > 0 mathematically; can approach 0)
    power    = exp(θ_p)              (> 0, no upper cap)
    strength = exp(θ_k)              (> 0; ao' = 1 − k (1 − ao), not clamped)

(θ is clamped to ±:data:`THETA_MAX` first, a guard against solver steps that would overflow.)
Only the names in ``fit.params`` are optimised; the others stay at their starting value
(``fit.init``, default the baseline). **Baseline**: LearnOpenGL's defaults scaled to the
reference distance, :meth:`SSAOSettings.scaled(d) <ssao_torch.settings.SSAOSettings.scaled>`
(radius = d, bias = 0.05·d, power = 1, strength = 1), with the same S, kernel and blur.
:meth:`ParamSpace.settings` builds the per-view :class:`~ssao_torch.settings.SSAOSettings`.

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
from .config import PARAMS, ExperimentConfig

__all__ = ["PARAM_NAMES", "INIT_GRID", "THETA_MAX", "baseline_params", "encode_params", "decode_params",
           "ParamSpace"]

PARAM_NAMES = PARAMS
#: ``fit.init_grid``: candidate starting values per parameter (relative), all combinations over the
#: fitted parameters, each also with its start value (from the baseline: 3 × 4 × 4 = 48 hard SSAO
#: evaluations for radius, bias, power)
INIT_GRID = MappingProxyType({"radius": (0.5, 1.0, 2.0), "bias": (0.02, 0.1, 0.25), "power": (0.5, 1.0, 2.0, 4.0),
             "strength": (0.5, 1.0)})
#: θ is clamped to [−THETA_MAX, THETA_MAX] before decoding (e^12 ≈ 1.6·10⁵: never a real optimum)
THETA_MAX = 12.0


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
        out[k] = inv_softplus(v) if k == "bias" else math.log(v)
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

    @staticmethod
    def settings(values: dict, distance: torch.Tensor, fixed: SSAOSettings) -> SSAOSettings:
        """Relative ``values`` (0-d tensors or floats) and the views' ``(B,)`` reference distances →
        the per-view :class:`~ssao_torch.settings.SSAOSettings` (radius = d·value, bias = d·value:
        ``(B,)`` tensors; power, strength as given), the rest from ``fixed``."""
        d = distance
        v = {k: torch.as_tensor(values[k], dtype=d.dtype, device=d.device) for k in PARAM_NAMES}
        return fixed.replace(radius=d * v["radius"], bias=d * v["bias"], power=v["power"], strength=v["strength"])
