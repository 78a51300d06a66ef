r"""The fitter's parametrisation of GTAO (``[ssao] method = "gtao"``): unconstrained ``θ`` ↔ relative
:class:`~ssao_torch.gtao.GTAOSettings`.

The six continuous settings of XeGTAO (:data:`ssao_torch.gtao.PARAM_NAMES`), ``radius`` as a
multiple of each view's reference distance ``d`` so that scenes of different size share one set::

    radius                     = d · exp(θ)        (> 0)
    radius_multiplier          = exp(θ)            (> 0)
    falloff_range              = sigmoid(θ)        (0, 1)
    sample_distribution_power  = exp(θ)            (> 0)
    thin_occluder_compensation = softplus(θ)       (>= 0 in practice)
    final_value_power          = exp(θ)            (> 0)

**Baseline**: XeGTAO's defaults with ``radius = d`` (:meth:`GTAOSettings.scaled(d)
<ssao_torch.gtao.GTAOSettings.scaled>`: XeGTAO's reference ray length is ``Radius``).
:class:`GTAOParamSpace` has the interface of :class:`ssao_torch.fit.params.ParamSpace` (``fitted``,
``start``, ``scalars``, ``layout``, ``size``, ``theta0``, ``values``, ``values_float``,
``settings``), so the optimisers and the run use it unchanged.

>>> gtao_baseline_params()["radius_multiplier"]
1.457
>>> sp = GTAOParamSpace(("radius", "falloff_range"), gtao_baseline_params())
>>> {k: round(float(v), 4) for k, v in sp.values(sp.theta0(torch.float64)).items()}["falloff_range"]
0.615
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType

import torch
import torch.nn.functional as F

from .._math import inv_softplus
from ..gtao import PARAM_NAMES as GTAO_PARAMS
from ..gtao import GTAOSettings

__all__ = ["GTAO_PARAMS", "GTAO_INIT_GRID", "GTAO_SEARCH", "gtao_baseline_params", "encode_gtao", "decode_gtao",
           "GTAOParamSpace", "gtao_param_block", "gtao_values_from_block", "space_from_config", "settings_from_values"]

THETA_MAX = 12.0
#: ``fit.init_grid`` candidates per GTAO setting (relative values)
GTAO_INIT_GRID = MappingProxyType({"radius": (0.5, 1.0, 2.0), "radius_multiplier": (1.0, 1.457, 2.0),
                                   "falloff_range": (0.2, 0.615, 0.9), "sample_distribution_power": (1.0, 2.0, 3.0),
                                   "thin_occluder_compensation": (0.0, 0.35, 0.7), "final_value_power": (1.0, 2.2, 4.0)})
#: XeGTAO's auto-tune search ranges (``AutoTuneTool``, Vanilla.cpp): RadiusMultiplier and FalloffRange
GTAO_SEARCH = MappingProxyType({"radius_multiplier": (0.9, 2.0), "falloff_range": (0.0, 0.95)})


def gtao_baseline_params() -> dict[str, float]:
    """XeGTAO's defaults, ``radius`` relative to ``d`` (1.0)."""
    s = GTAOSettings.scaled(1.0)
    return {k: float(getattr(s, k)) for k in GTAO_PARAMS}


def encode_gtao(values: dict) -> dict[str, float]:
    """Relative values → unconstrained θ per name (``ValueError`` naming the value when out of range),
    clipped into the clamp's range (:func:`ssao_torch.fit.params.clip_start`: a start at XeGTAO's
    ``thin_occluder_compensation = 0`` or ``falloff_range`` 0 / 1 must still get a gradient)."""
    from .params import clip_start

    return {k: clip_start(v) for k, v in _encode_gtao(values).items()}


def _encode_gtao(values: dict) -> dict[str, float]:
    out = {}
    for k, v in values.items():
        if k not in GTAO_PARAMS:
            raise ValueError(f"values: unknown GTAO parameter {k!r}; expected names from {list(GTAO_PARAMS)}")
        v = float(v)
        if not math.isfinite(v):
            raise ValueError(f"values[{k!r}]: expected a finite value, got {v}")
        if k == "falloff_range":
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"values['falloff_range']: expected a value in [0, 1], got {v}")
            c = min(max(v, 1e-6), 1 - 1e-6)
            out[k] = math.log(c) - math.log1p(-c)
        elif k == "thin_occluder_compensation":
            if v < 0:
                raise ValueError(f"values['thin_occluder_compensation']: expected >= 0, got {v}")
            out[k] = inv_softplus(v)
        else:
            if v <= 0:
                raise ValueError(f"values[{k!r}]: expected > 0, got {v}")
            out[k] = math.log(v)
    return out


def decode_gtao(theta: dict) -> dict[str, torch.Tensor]:
    """Unconstrained θ per name (tensors) → relative values (differentiable)."""
    out = {}
    for k, t in theta.items():
        if k == "falloff_range":
            out[k] = torch.sigmoid(t)
        elif k == "thin_occluder_compensation":
            out[k] = F.softplus(t)
        else:
            out[k] = torch.exp(t)
    return out


@dataclass(frozen=True, eq=False)
class GTAOParamSpace:
    """Which GTAO settings are fitted (``fitted``, in :data:`GTAO_PARAMS` order) and the relative
    values of all six at the start (``start``)."""

    fitted: tuple[str, ...]
    start: dict

    def __post_init__(self):
        for k in self.fitted:
            if k not in GTAO_PARAMS:
                raise ValueError(f"fitted: unknown GTAO parameter {k!r}; expected names from {list(GTAO_PARAMS)}")
        missing = [k for k in GTAO_PARAMS if k not in self.start]
        if missing:
            raise ValueError(f"start: missing GTAO value(s) {missing}")
        object.__setattr__(self, "fitted", tuple(k for k in GTAO_PARAMS if k in self.fitted))

    @staticmethod
    def from_config(cfg) -> "GTAOParamSpace":
        """``fit.params`` (GTAO names) and ``fit.init`` over :func:`gtao_baseline_params`."""
        start = {**gtao_baseline_params(), **dict(cfg.fit.init)}
        return GTAOParamSpace(tuple(cfg.fit.params), start)

    kernel_shape = None
    samples = None

    @property
    def scalars(self) -> tuple[str, ...]:
        return self.fitted

    def layout(self) -> dict[str, slice]:
        return {k: slice(i, i + 1) for i, k in enumerate(self.fitted)}

    @property
    def size(self) -> int:
        return len(self.fitted)

    def theta0(self, dtype=torch.float32, device=None) -> torch.Tensor:
        enc = encode_gtao({k: self.start[k] for k in self.fitted})
        return torch.tensor([enc[k] for k in self.fitted], dtype=dtype, device=device)

    def values(self, theta: torch.Tensor) -> dict[str, torch.Tensor]:
        """``θ (P,)`` → the six relative values (0-d tensors; grad flows to θ)."""
        if not isinstance(theta, torch.Tensor) or theta.shape != (self.size,):
            got = tuple(theta.shape) if isinstance(theta, torch.Tensor) else type(theta).__name__
            raise ValueError(f"theta: expected shape ({self.size},) for parameters {list(self.fitted)}, got {got}")
        th = theta.clamp(-THETA_MAX, THETA_MAX)
        fitted = decode_gtao({k: th[i] for i, k in enumerate(self.fitted)})
        return {k: fitted[k] if k in fitted else torch.tensor(float(self.start[k]), dtype=theta.dtype,
                                                              device=theta.device) for k in GTAO_PARAMS}

    def values_float(self, theta) -> dict:
        return {k: float(v) for k, v in self.values(torch.as_tensor(theta, dtype=torch.float64)).items()}

    @staticmethod
    def settings(values: dict, distance: torch.Tensor, fixed: GTAOSettings) -> GTAOSettings:
        """Relative ``values`` and the views' ``(B,)`` distances → per-view :class:`GTAOSettings`
        (``radius = d · value``, a ``(B,)`` tensor; the other five as given), the rest from ``fixed``."""
        d = distance
        v = {k: torch.as_tensor(values[k], dtype=d.dtype, device=d.device) for k in GTAO_PARAMS}
        return fixed.replace(radius=d * v["radius"], **{k: v[k] for k in GTAO_PARAMS if k != "radius"})


def gtao_param_block(values: dict, space: GTAOParamSpace | None = None) -> dict:
    """``params.json``'s block for a GTAO run: ``radius_over_d`` and the other five by name."""
    out = {"estimator": "gtao", "radius_over_d": float(values["radius"])}
    out.update({k: float(values[k]) for k in GTAO_PARAMS if k != "radius"})
    if space is not None:
        out["fitted_parameters"] = list(space.fitted)
    return out


def gtao_values_from_block(block: dict, *, name: str = "fitted") -> dict:
    """Inverse of :func:`gtao_param_block` (checked; ``ValueError`` naming ``<name>.<key>``)."""
    if not isinstance(block, dict):
        raise ValueError(f"{name}: expected an object, got {type(block).__name__}")
    out = {}
    for k in GTAO_PARAMS:
        key = "radius_over_d" if k == "radius" else k
        if key not in block:
            raise ValueError(f"{name}: missing key {key!r}")
        v = block[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
            raise ValueError(f"{name}.{key}: expected a finite number, got {v!r}")
        out[k] = float(v)
    try:
        encode_gtao(out)
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None
    return out


def space_from_config(cfg):
    """The parameter space of ``cfg``'s estimator: :class:`GTAOParamSpace` for ``[ssao] method =
    "gtao"``, else :class:`ssao_torch.fit.params.ParamSpace`."""
    if getattr(cfg.ssao, "method", "ssao") == "gtao":
        return GTAOParamSpace.from_config(cfg)
    from .params import ParamSpace

    return ParamSpace.from_config(cfg)


def settings_from_values(values: dict, distance: torch.Tensor, fixed):
    """Per-view settings of either estimator from relative ``values`` (dispatch on ``fixed``'s type:
    :meth:`GTAOParamSpace.settings` for a :class:`GTAOSettings`, else
    :meth:`ssao_torch.fit.params.ParamSpace.settings`)."""
    if isinstance(fixed, GTAOSettings):
        return GTAOParamSpace.settings(values, distance, fixed)
    from .params import ParamSpace

    return ParamSpace.settings(values, distance, fixed)
