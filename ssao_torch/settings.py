"""Settings of the classic SSAO estimator: one frozen object that every consumer reads and writes.

:class:`SSAOSettings` holds every setting of :func:`ssao_torch.ssao.ssao` — the three constants of
the report (radius, bias, power), the optional strength, the sample kernel (size, shape, seed or
explicit offsets), the rotation noise, the range check, the depth lookup and the relaxation
temperature. The :class:`~ssao_torch.ssao.SSAO` module, the experiment config's ``[ssao]`` table,
the fitter's parametrisation and the shader exporter all go through it, so a setting, its valid
range and its default are declared here once (XeGTAO's ``GTAOSettings`` style).

Units: radius and bias are **world units** (the G-buffer's view space), power and strength are
dimensionless, ``tau`` is relative to the radius.

>>> s = SSAOSettings(radius=0.3, samples=16, range_check="hard")
>>> s.radius, s.samples, s.kernel_shape
(0.3, 16, 'hemisphere')
>>> s.replace(power=2.0).power
2.0
>>> SSAOSettings(samples=0)  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
ValueError: samples: expected an int >= 1, got 0

Validation: every field is checked when the object is made (``TypeError``/``ValueError`` naming the
field, the same messages as :func:`~ssao_torch.ssao.ssao`'s keywords). Tensor-valued
radius/bias/power/strength are checked for their shape here and for their values by
:func:`~ssao_torch.ssao.ssao` (which knows the batch size and must not sync a traced tensor).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import torch

from ._checks import check_choice, check_shape
from .kernel import KERNEL_PATTERNS, KERNEL_SHAPES, MAX_SAMPLES, _check_samples, _check_seed

__all__ = ["SSAOSettings", "RANGE_CHECKS", "LOOKUPS", "KERNEL_SHAPES", "KERNEL_PATTERNS", "MAX_SAMPLES",
           "SETTINGS_FORMAT"]

#: ``range_check``: ``"none"`` (no range check), ``"hard"`` (LearnOpenGL/the report's version 1:
#: ``|p.z − z_s| < radius``), ``"smooth"`` (LearnOpenGL's ``smoothstep(0, 1, radius / |p.z − z_s|)``)
RANGE_CHECKS = ("none", "hard", "smooth")
#: ``lookup``: ``"nearest"`` (``GL_NEAREST`` + ``CLAMP_TO_EDGE``, what the shader does) or
#: ``"bilinear"`` (``grid_sample`` with border padding: gradients through the sample positions)
LOOKUPS = ("nearest", "bilinear")
#: version of :meth:`SSAOSettings.to_dict`'s layout (``"format"`` key)
SETTINGS_FORMAT = 1

#: the float-or-tensor settings and their rule (what :func:`ssao` checks again on tensors)
_SCALARS = {"radius": "> 0", "bias": "finite", "power": ">= 0", "strength": ">= 0"}


def _check_scalar(value, name: str, rule: str) -> float | torch.Tensor:
    """A float (checked here against ``rule``: ``"> 0"``, ``">= 0"`` or ``"finite"``; returned as a
    ``float``) or a ``()``/``(B,)`` real tensor (returned as is: its values are checked by
    :func:`~ssao_torch.ssao.ssao`, which knows the batch). The messages are those that
    :func:`~ssao_torch._checks.check_positive` gives for the per-view values (a one-item list)."""
    if isinstance(value, torch.Tensor):
        if value.dim() > 1:
            raise ValueError(f"{name}: expected a float or a tensor of shape () or (B,), got shape "
                             f"{tuple(value.shape)}")
        if value.is_complex():
            raise TypeError(f"{name}: expected a real tensor, got dtype {value.dtype}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name}: expected a float or a tensor of shape () or (B,), got {type(value).__name__}")
    try:
        v = float(value)
    except OverflowError:  # an int beyond the float range
        raise ValueError(f"{name}: expected finite values, got an int of {value.bit_length()} bits") from None
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected finite values, got {[v]}")
    if (rule == "> 0" and not v > 0) or (rule == ">= 0" and not v >= 0):
        raise ValueError(f"{name}: expected {rule}, got {[v]}")
    return v


def _check_tau(tau) -> float:
    """``tau``: a float ``>= 0`` (a one-element tensor is read as its value: not differentiated)."""
    if isinstance(tau, torch.Tensor):
        if tau.numel() != 1:
            raise ValueError(f"tau: expected a scalar, got a tensor of shape {tuple(tau.shape)}")
        tau = float(tau.detach())
    if isinstance(tau, bool) or not isinstance(tau, (int, float)):
        raise TypeError(f"tau: expected a float >= 0, got {type(tau).__name__}")
    tau = float(tau)
    if not math.isfinite(tau) or tau < 0:
        raise ValueError(f"tau: expected a finite float >= 0, got {tau}")
    return tau


def _check_kernel(kernel) -> int:
    """An explicit ``(S, 3)`` floating kernel with ``1 <= S <=`` :data:`MAX_SAMPLES`; returns ``S``."""
    check_shape(kernel, "kernel", ("S", 3), floating=True)
    n = kernel.shape[0]
    if n < 1:
        raise ValueError(f"kernel: expected at least 1 sample (S >= 1), got shape {tuple(kernel.shape)}")
    if n > MAX_SAMPLES:
        raise ValueError(f"kernel: expected at most {MAX_SAMPLES} samples (MAX_SAMPLES), got shape "
                         f"{tuple(kernel.shape)}")
    return int(n)


def _opaque(t: torch.Tensor) -> bool:
    """True while compiling or for a ``torch.func``-wrapped tensor: its values cannot be read."""
    if torch.compiler.is_compiling():
        return True
    return bool(torch._C._functorch.is_functorch_wrapped_tensor(t))


def _check_weights(weights, samples: int) -> torch.Tensor:
    """Per-sample weights: a real ``(S,)`` floating tensor matching the kernel's ``S``, finite,
    ``>= 0`` and not all zero (the values are not read for a traced / ``torch.func``-wrapped tensor)."""
    if not isinstance(weights, torch.Tensor):
        raise TypeError(f"weights: expected a tensor of shape ({samples},) or None, got {type(weights).__name__}")
    if weights.is_complex() or not weights.is_floating_point():
        raise TypeError(f"weights: expected a real floating-point tensor, got dtype {weights.dtype}")
    if tuple(weights.shape) != (samples,):
        raise ValueError(f"weights: expected shape ({samples},) (one weight per kernel sample, S = {samples}), got "
                         f"{tuple(weights.shape)}")
    if not _opaque(weights):
        w = weights.detach()
        if not bool(torch.isfinite(w).all()):
            raise ValueError(f"weights: expected finite values, got {int((~torch.isfinite(w)).sum())} non-finite entries")
        if bool((w < 0).any()):
            raise ValueError(f"weights: expected values >= 0, got min {float(w.min())}")
        if not bool((w > 0).any()):
            raise ValueError("weights: expected at least one weight > 0, got all zero")
    return weights


@dataclass(frozen=True, eq=False)
class SSAOSettings:
    """Every setting of the classic (LearnOpenGL / Chapman) hemisphere SSAO estimator.

    Immutable: derive variants with :meth:`replace`. Float settings may also be tensors (``()``
    or one value per view ``(B,)``) that carry gradients — that is how the fitter and the
    :class:`~ssao_torch.ssao.SSAO` module differentiate through them. Equality is identity
    (tensors inside); compare :meth:`to_dict` outputs instead.

    Attributes:
        radius: sampling radius, world units, ``> 0``. Default ``0.5``: LearnOpenGL's ``radius``
            (Chapman's tutorial uses 1.0; scale it to the scene, e.g. the fitter uses ``d``).
        bias: depth bias, world units, any finite value (``>= 0`` in practice; fights the acne of
            the nearest lookup on slanted surfaces). Default ``0.025``: LearnOpenGL's ``bias``.
        power: exponent on ``1 − occlusion``, ``>= 0``. Default ``1.0`` (LearnOpenGL's fragment
            shader; its demo raises it to ``power`` as a uniform with the same default).
        strength: ``ao' = 1 − strength · (1 − ao)`` on covered pixels, ``>= 0`` (not clamped).
            Default ``1.0`` (off). Engines call it *intensity*.
        samples: kernel size ``S``, ``1 ≤ S ≤`` :data:`MAX_SAMPLES` (2²⁰, defined in
            :mod:`ssao_torch.kernel`), used when ``kernel`` is ``None`` (with an explicit kernel it
            is set to the kernel's ``S``). Default ``64``: LearnOpenGL's ``kernelSize``.
        kernel_shape: ``"hemisphere"`` (LearnOpenGL/Chapman: normal-oriented, ``z ≥ 0``, lengths
            ramped ``lerp(0.1, 1, (i/S)²)``) or ``"sphere"`` (Crytek's original full sphere).
            Default ``"hemisphere"``.
        kernel_seed: seed of the generated kernel and of the noise tile (``0 ≤ int < 2⁶²``; the
            ``seed=`` keyword of :func:`~ssao_torch.ssao.ssao`). Default 0.
        kernel: explicit ``(S, 3)`` tangent-space offsets in radii (overrides ``samples``,
            ``kernel_shape`` and the kernel part of ``kernel_seed``); ``None`` = generated.
        noise: explicit ``(4, 4, 3)`` rotation tile (pixel ``(i, j)`` uses ``noise[i % 4, j % 4]``,
            row 0 = top); ``None`` = generated from ``kernel_seed`` (LearnOpenGL: ``(±1, ±1, 0)``
            uniform).
        range_check: one of :data:`RANGE_CHECKS`. Default ``"smooth"`` (LearnOpenGL's final
            shader; the report's version 1 is ``"hard"``).
        lookup: one of :data:`LOOKUPS`. Default ``"bilinear"`` (differentiable in the sample
            positions); ``"nearest"`` is the shipped shader.
        tau: relaxation temperature of the hard steps, relative to ``radius``, ``>= 0``; 0 is the
            exact shader. Default 0. Not differentiated (a one-element tensor is read as a float).
        kernel_pattern: how the kernel is generated when ``kernel`` is ``None``, one of
            :data:`~ssao_torch.kernel.KERNEL_PATTERNS`: ``"random"`` (LearnOpenGL's draw from
            ``kernel_seed``), or the deterministic ``"fibonacci"``, ``"fibonacci_cosine"``,
            ``"hammersley"`` (low-discrepancy directions, Chapman's length ramp; see
            :func:`~ssao_torch.kernel.make_kernel`). Default ``"random"``. The noise tile comes from
            ``kernel_seed`` for every pattern.
        weights: per-sample weights ``(S,)``, finite, ``>= 0``, not all zero, or ``None`` (all
            equal): ``AO = (1 − Σ_k w_k occ_k / Σ_k w_k)^power``. Default ``None`` (today's
            estimator). Dimensionless; their scale does not matter (only ``w / Σw``).
    """

    radius: float | torch.Tensor = 0.5
    bias: float | torch.Tensor = 0.025
    power: float | torch.Tensor = 1.0
    strength: float | torch.Tensor = 1.0
    samples: int = 64
    kernel_shape: str = "hemisphere"
    kernel_seed: int = 0
    kernel: torch.Tensor | None = field(default=None, repr=False)
    noise: torch.Tensor | None = field(default=None, repr=False)
    range_check: str = "smooth"
    lookup: str = "bilinear"
    tau: float = 0.0
    kernel_pattern: str = "random"
    weights: torch.Tensor | None = field(default=None, repr=False)

    def __post_init__(self):
        for name, rule in _SCALARS.items():
            object.__setattr__(self, name, _check_scalar(getattr(self, name), name, rule))
        if self.kernel is not None:
            # an explicit kernel decides the sample count (``samples`` is then not read)
            object.__setattr__(self, "samples", _check_kernel(self.kernel))
        else:
            object.__setattr__(self, "samples", _check_samples(self.samples))
        check_choice(self.kernel_shape, "kernel_shape", KERNEL_SHAPES)
        object.__setattr__(self, "kernel_seed", _check_seed(self.kernel_seed, "kernel_seed"))
        check_choice(self.range_check, "range_check", RANGE_CHECKS)
        check_choice(self.lookup, "lookup", LOOKUPS)
        object.__setattr__(self, "tau", _check_tau(self.tau))
        if self.noise is not None:
            check_shape(self.noise, "noise", (4, 4, 3), floating=True)
        check_choice(self.kernel_pattern, "kernel_pattern", KERNEL_PATTERNS)
        if self.weights is not None:
            _check_weights(self.weights, self.samples)

    # -------------------------------------------------------------------------------- variants
    def replace(self, **changes) -> "SSAOSettings":
        """A copy with ``changes`` applied (re-validated). Setting ``samples``/``kernel_shape``/
        ``kernel_pattern`` drops an explicit ``kernel`` unless one is given too; a change of the
        sample count (``samples``, or a ``kernel`` of another ``S``) drops ``weights`` unless
        they are given too."""
        if any(k in changes for k in ("samples", "kernel_shape", "kernel_pattern")) and "kernel" not in changes:
            changes["kernel"] = None
        if "weights" not in changes and self.weights is not None:
            k = changes.get("kernel", self.kernel)
            n = k.shape[0] if isinstance(k, torch.Tensor) and k.dim() == 2 else changes.get("samples", self.samples)
            if n != self.samples:
                changes["weights"] = None
        return dataclasses.replace(self, **changes)

    @classmethod
    def scaled(cls, distance: float, **changes) -> "SSAOSettings":
        """LearnOpenGL's defaults scaled to a length ``distance`` (world units): ``radius =
        distance``, ``bias = distance · 0.025/0.5`` (the defaults' bias-to-radius ratio), the
        rest as given. The fitter's baseline is this with ``distance = d``."""
        d = _check_scalar(distance, "distance", "> 0")
        if isinstance(d, torch.Tensor):
            raise TypeError("distance: expected a float > 0, got a tensor")
        base = cls()
        return cls(**{"radius": d, "bias": d * (base.bias / base.radius), **changes})

    # -------------------------------------------------------------------------------- tensors
    def kernel_tensor(self, *, dtype=torch.float32, device=None) -> torch.Tensor:
        """The ``(S, 3)`` kernel: ``kernel`` if given, else generated (in float64, then cast, so
        every dtype sees the same offsets) from ``samples``/``kernel_shape``/``kernel_seed``/
        ``kernel_pattern``."""
        if self.kernel is not None:
            return self.kernel.to(dtype=dtype, device=device)
        from .kernel import make_kernel

        return make_kernel(self.samples, self.kernel_seed, self.kernel_shape, dtype=torch.float64,
                           pattern=self.kernel_pattern).to(dtype=dtype, device=device)

    def weights_tensor(self, *, dtype=torch.float32, device=None) -> torch.Tensor | None:
        """The ``(S,)`` per-sample weights as given (cast), or ``None`` (all equal)."""
        return None if self.weights is None else self.weights.to(dtype=dtype, device=device)

    def noise_tensor(self, *, dtype=torch.float32, device=None) -> torch.Tensor:
        """The ``(4, 4, 3)`` rotation tile: ``noise`` if given, else generated from ``kernel_seed``."""
        if self.noise is not None:
            return self.noise.to(dtype=dtype, device=device)
        from .kernel import noise_tile

        return noise_tile(self.kernel_seed, dtype=torch.float64).to(dtype=dtype, device=device)

    # -------------------------------------------------------------------------------- plain data
    def to_dict(self, *, include_tensors: bool = True) -> dict:
        """JSON-serialisable dict (``"format"`` = :data:`SETTINGS_FORMAT`). Tensor scalars become
        floats (a ``(B,)`` tensor a list); ``kernel``/``noise``/``weights`` nested lists (or ``None``;
        left out with ``include_tensors=False``)."""

        def plain(v):
            if isinstance(v, torch.Tensor):
                return v.detach().cpu().double().tolist()
            return v

        d = {"format": SETTINGS_FORMAT, "estimator": "ssao"}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("kernel", "noise", "weights") and not include_tensors:
                continue
            d[f.name] = plain(v)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SSAOSettings":
        """Inverse of :meth:`to_dict` (unknown keys, another estimator or format refused)."""
        if not isinstance(d, dict):
            raise TypeError(f"settings: expected a dict, got {type(d).__name__}")
        if d.get("estimator", "ssao") != "ssao":
            raise ValueError(f"settings: expected estimator 'ssao', got {d.get('estimator')!r}")
        if d.get("format", SETTINGS_FORMAT) != SETTINGS_FORMAT:
            raise ValueError(f"settings: expected format {SETTINGS_FORMAT}, got {d.get('format')!r}")
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k not in ("format", "estimator")}
        unknown = set(kw) - names
        if unknown:
            raise ValueError(f"settings: unknown key(s) {sorted(unknown)}; expected {sorted(names)}")
        for k in ("kernel", "noise", "weights"):
            if kw.get(k) is not None:
                kw[k] = torch.tensor(kw[k], dtype=torch.float64)
        for k in _SCALARS:
            if isinstance(kw.get(k), list):
                kw[k] = torch.tensor(kw[k], dtype=torch.float64)
        return cls(**kw)
