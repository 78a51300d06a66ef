"""Differentiable GTAO: XeGTAO's main pass (Intel's ``XeGTAO.hlsli``, ``XeGTAO_MainPass``) in torch.

Ground-truth-based ambient occlusion (Jimenez et al. 2016, *Practical Real-Time Strategies for
Accurate Indirect Occlusion*, Algorithm 1) as Intel's XeGTAO implements it: per pixel, ``slices``
directions over the half circle (rotated by a per-pixel noise), ``steps`` samples per side of each
slice, spaced by ``SampleDistributionPower``; each side keeps its highest horizon cosine, samples
fading towards the side's *low horizon* ``cos(n ± π/2)`` over the last ``FalloffRange`` of the
effective radius ``Radius · RadiusMultiplier``; the cosine-weighted visibility of the arc between
the two horizons is integrated analytically against the normal projected into the slice, averaged
over the slices and raised to ``FinalValuePower`` (floored at 0.03; the working term may overshoot
1 and is kept below ``XE_GTAO_OCCLUSION_TERM_SCALE`` = 1.5, the range XeGTAO stores it in).

The settings (:class:`GTAOSettings`) carry XeGTAO's names (``snake_case``), defaults and ranges.

Conventions (converted once, at the input)
-------------------------------------------
XeGTAO works in a **+Z-forward** view space (x right, y up, ``z`` = positive linear depth) with
D3D screen coordinates (``(0, 0)`` = top-left corner, pixel centres at ``(i + 0.5)/size``). This
repository's view space looks down −Z (OpenGL), row 0 is the top, pixel centres at +0.5, OpenGL
projection, NCHW. The conversion, done once on the inputs:

* depth ``z = −position.z`` (or the given linear depth), XeGTAO's ``viewspaceZ``;
* normals ``(n.x, n.y, −n.z)`` (the mirror image; all quantities of the pass are dot products and
  lengths, and its one cross product only enters through a projection that does not depend on its
  sign, so the mirrored pass is the same pass);
* screen position of pixel ``(i, j)``: ``((j + 0.5)/W, (i + 0.5)/H)`` — D3D's, as the rows are
  already top-down;
* ``NDCToViewMul = (2/P00, −2/P11)``, ``NDCToViewAdd = ((P02 − 1)/P00, (1 + P12)/P11)`` from the
  OpenGL ``proj`` (XeGTAO: ``(2 tan½fovx, −2 tan½fovy)``, ``(−tan½fovx, tan½fovy)``; the
  ``P02``/``P12`` terms add off-centre projections, 0 for symmetric ones). Skewed projections
  (``P01``, ``P10``, ``P03``, ``P13`` ≠ 0) are refused.

Documented deviations from the literal HLSL
--------------------------------------------
* **No depth MIPs**: every sample reads the full-resolution depth (XeGTAO's MIP chain and
  ``DepthMIPSamplingOffset`` are a bandwidth optimisation; on full resolution the result is the
  exact main pass without it). ``lookup="nearest"`` is XeGTAO's (offsets rounded to whole
  pixels with round-half-even, point sampler): the texel at the rounded offset, clamped to the
  image (the HLSL's clamp sampler), read by index; ``"bilinear"`` skips the rounding and reads
  bilinear depth through ``grid_sample`` (border padding: the clamp sampler; gradients through
  the sample positions, e.g. to ``sample_distribution_power``).
* **No denoiser and no bent normals** (``DenoisePasses``: use :mod:`ssao_torch.blur`; the edges
  output exists only for XeGTAO's denoiser). Normals come from the G-buffer (not generated
  in place). Depths are FP32: the centre is pulled by ``viewspaceZ *= 0.99999``
  (``XE_GTAO_FP32_DEPTHS``).
* **Noise**: ``noise="hilbert"`` is XeGTAO's sample ``SpatioTemporalNoise`` (a Hilbert-curve index
  of level 6, ``+ 288 · noise_index``, driving the R2 sequence: 64×64 period); ``"tile4"`` the
  same on a 4×4 tile (the paper's 4×4 spatial rotation); ``"none"`` noise ``(0, 0)``.
* **Background** texels (``mask`` False) read as a far depth ``z_bg = 2^ceil(log2(z_max + 100 R
  + 1))`` per view (``R`` the effective radius): a sample there is out of range (weight 0), as a
  far plane would be; background pixels return 1.
* **Exact square root in FastACos**: XeGTAO's ``fast_acos`` multiplies by ``fast_sqrt(1 − |x|)``,
  the bit trick ``asfloat(0x1fbd1df5 + (asint(x) >> 1))`` (a few % error, piecewise linear in the
  float's bits); here and in the GLSL port it is ``sqrt`` (smooth, so its gradient is meaningful).
  Everything else follows ``XeGTAO_MainPass`` of ``XeGTAO.hlsli`` (GameTechDev/XeGTAO), including
  the ``lerp(projectedNormalVecLength, 1, 0.05)`` fudge, the thin-occluder falloff base, the R1
  step noise and the ``max(0.03, ·)`` floor / ``XE_GTAO_OCCLUSION_TERM_SCALE = 1.5`` packing range
  of the later XeGTAO versions.
* **Finite everywhere** (the HLSL can make NaN where a GPU's ``saturate``/``max`` swallow it):
  ``sqrt`` of ``1 − |x|`` in ``FastACos`` is taken of ``max(·, 0)``, the projected-normal length
  is divided as ``max(len, 1e-30)`` (a normal orthogonal to the slice plane: cos n = 0), ``pow``
  of a non-positive visibility gives the 0.03 floor, ``FalloffRange = 0`` is the hard edge
  ``[falloffBase < R]``. Square roots have a finite gradient at 0 (0 below ``_SQRT_EPS``).

Differentiability
-----------------
``tau > 0`` replaces each side's ``max`` over its horizon cosines (the low horizon and the
``steps`` samples) by a softmax-weighted mean ``Σ softmax(h/τ)·h`` (never above the max, so the
cosine stays in ``[−1, 1]``; ``tau`` in cosine units; ``tau = 0`` is the exact max). The falloff is
already piecewise linear. Gradients reach every continuous setting (``radius``,
``radius_multiplier``, ``falloff_range``, ``sample_distribution_power`` — through the positions,
so only with ``"bilinear"``; with ``"nearest"`` the rounded positions are piecewise constant —,
``thin_occluder_compensation``, ``final_value_power``) and the G-buffer (depth, normal).

Cost and memory: on the CPU (where :func:`ssao_torch._gtao_numba.usable`: Numba, plain float32 /
float64 tensors, eager, outside ``torch.func``) one fused Numba kernel runs the pass —
without a graph the values, with gradients the values and the hand-derived reverse below in the
same pass (:mod:`ssao_torch._gtao_numba`; equal to the torch path to rounding). Elsewhere (CUDA,
``SSAO_TORCH_NUMBA=0``) the pass runs in chunks of pixel rows with every slice (about ``2^16``
sample points per slice of a chunk on the CPU): the pixel- and slice-level work runs once per
pixel on the chunk's tensors, the samples one slice at a time — without a graph in place, into a
few reused buffers that stay in the CPU's cache (the same elementwise ops as with a graph: the
same values bit for bit). Nearest lookups read the texel of the rounded offset by index. With
gradients, the forward also runs each chunk's reverse pass by hand (:mod:`ssao_torch._gtao_chunk`:
every pixel's slice sum depends on its own depth and normal, the per-view settings and the depths
its samples read), each slice's part right after its samples, keeping per pixel the derivatives
to its depth, normal and the four settings inside the chunk, and — only with a depth gradient —
per sample the derivative to the depth it read and its lookup (texel index or grid point); the
backward is then ``g · J`` plus one ``index_add_`` (nearest; on the CPU the kernel module's fused
scatter) or ``grid_sampler_2d_backward`` (bilinear) per chunk (no recomputation). Memory is
``O(B·H·W)`` plus, with a depth gradient, at most 3 numbers per sample point (fwd+bwd at 1024²,
High: 0.27–0.30 GiB above the inputs).
Speed: README "GTAO, the guard band and the yardstick" (``benchmarks/bench_gtao.py``).

The autograd graph of the same chunk forward is the reference (``_gtao(..., backward="autograd")``,
chunks checkpointed once the whole graph would exceed 1 GiB); it is also the path inside
``torch.func`` transforms, under ``torch.compile`` with a graph to record (whole views, traced),
with forward-mode tangents (``lookup="nearest"`` only: ``grid_sample`` has no forward-mode
derivative) and with a gradient to ``proj``. Double backward (``create_graph=True``) recomputes
the chunks with autograd, so second derivatives are exact. :func:`gtao_loop` is the slow, literal
per-pixel loop.

``torch.compile``: ``gtao(..., validate=False)`` traces as one graph (``fullgraph=True``).
Without a graph to record, the chunks run in one opaque op (``ssao_torch::gtao_slice_sums``: on
the CPU the fused kernel, else the eager in-place loop — the values of an eager call) and the
rest of the call is compiled; inductor
compiling the chunk itself takes 1–2 minutes on a shared 2-core CPU (69–149 s, ``dynamic=True``;
a traced loop over the chunks multiplies that) for ~10 % less time per call at 512² (compiled
0.79× the eager call with the compiled chunk, 0.88× with the eager one, same run), so it is
opt-in (``_COMPILED_CHUNK``).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from ._checks import (as_batch_param, check_alloc, check_alloc_traced, check_bool, check_choice, check_finite,
                      check_mask, check_perspective, check_positive, check_same_device_dtype, check_shape,
                      compute_dtype, constant_result)
from ._math import finite_grid

__all__ = ["GTAOSettings", "GTAO", "gtao", "QUALITY_PRESETS", "LOOKUPS", "NOISES", "PARAM_NAMES",
           "hilbert_index", "gtao_noise"]

#: XeGTAO's quality levels → ``(slice_count, steps_per_slice)`` (``XeGTAO.hlsli``'s
#: ``XeGTAO_MainPass`` callers: Low 1×2, Medium 2×2, High 3×3, Ultra 9×3)
QUALITY_PRESETS = {"low": (1, 2), "medium": (2, 2), "high": (3, 3), "ultra": (9, 3)}
#: ``lookup``: ``"nearest"`` (XeGTAO: whole-pixel offsets, point sampler) or ``"bilinear"``
LOOKUPS = ("nearest", "bilinear")
#: ``noise``: ``"hilbert"`` (XeGTAO's sample), ``"tile4"`` (4×4 tile), ``"none"``
NOISES = ("hilbert", "tile4", "none")
#: the continuous settings (what the fitter may learn), XeGTAO's names in snake_case
PARAM_NAMES = ("radius", "radius_multiplier", "falloff_range", "sample_distribution_power",
               "thin_occluder_compensation", "final_value_power")

# constants of XeGTAO.hlsli (XeGTAO_MainPass, XeGTAO_FastACos)
_PI = 3.1415926535897932384626433832795
_PI_HALF = 1.5707963267948966192313216916398
_FAST_PI = 3.141593          # XeGTAO_FastACos's own PI / HALF_PI literals
_FAST_HALF_PI = 1.570796
_FAST_K = -0.156583
_CENTER_Z_SCALE = 0.99999    # XE_GTAO_FP32_DEPTHS
_PIXEL_TOO_CLOSE = 1.3       # pixelTooCloseThreshold
_R1 = 0.6180339887498948482  # R1 sequence step (stepBaseNoise)
_R2 = (0.75487766624669276005, 0.5698402909980532659114)   # R2 sequence (SpatioTemporalNoise)
_NOISE_TEMPORAL = 288        # index += 288 * (temporalIndex % 64)
_PROJ_NORMAL_FUDGE = 0.05    # projectedNormalVecLength = lerp(len, 1, 0.05)
_MIN_VISIBILITY = 0.03       # max(0.03, visibility)
_TERM_SCALE = 1.5            # XE_GTAO_OCCLUSION_TERM_SCALE: the working term is stored as saturate(v / 1.5)
_BG_MARGIN = 100.0           # background depth margin, in effective radii
_LEN_FLOOR = 1e-30           # projected-normal length floor (division)
_SQRT_EPS = 1e-30            # below it a square root's gradient is 0 (finite at 0)
_EXP_FLOOR = 60.0            # the relaxed max's exponents are floored at −60 (no subnormal exp; _smooth_max)
_POINTS_CPU = 2 ** 16        # sample points per chunk (CPU: the chunk's tensors stay in cache)
_POINTS_OTHER = 2 ** 24
_GRAPH_BUDGET = 2 ** 30         # below this estimated autograd graph (1 GiB), chunks are not checkpointed
_GRAPH_TENSORS = 45          # sample-sized tensors autograd keeps per sample point (estimate)

#: the float settings and their rule: (rule, XeGTAO's default, XeGTAO's UI range)
_RULES = {
    "radius": "> 0",
    "radius_multiplier": "> 0",
    "falloff_range": "[0, 1]",
    "sample_distribution_power": "> 0",
    "thin_occluder_compensation": ">= 0",
    "final_value_power": ">= 0",
}


def _check_float(value, name: str, rule: str):
    """A float (checked against ``rule``) or a ``()``/``(B,)`` real tensor (values checked in :func:`gtao`)."""
    if isinstance(value, torch.Tensor):
        if value.dim() > 1:
            raise ValueError(f"{name}: expected a float or a tensor of shape () or (B,), got shape {tuple(value.shape)}")
        if value.is_complex() or not value.is_floating_point():
            raise TypeError(f"{name}: expected a real floating-point tensor, got dtype {value.dtype}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name}: expected a float or a tensor of shape () or (B,), got {type(value).__name__}")
    try:
        v = float(value)
    except OverflowError:
        raise ValueError(f"{name}: expected a finite float, got an int of {value.bit_length()} bits") from None
    if not math.isfinite(v):
        raise ValueError(f"{name}: expected a finite float, got {v}")
    if not _rule_ok(v, rule):
        raise ValueError(f"{name}: expected {rule}, got {v}")
    return v


def _rule_ok(v, rule: str):
    """``v`` (float or tensor) satisfies ``rule`` (elementwise for tensors)."""
    if rule == "> 0":
        return v > 0
    if rule == ">= 0":
        return v >= 0
    return (v >= 0) & (v <= 1) if isinstance(v, torch.Tensor) else 0 <= v <= 1


def _check_count(value, name: str, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name}: expected an int in [{lo}, {hi}], got {type(value).__name__}")
    if not lo <= value <= hi:
        raise ValueError(f"{name}: expected an int in [{lo}, {hi}], got {value}")
    return value


@dataclass(frozen=True, eq=False)
class GTAOSettings:
    """Every setting of XeGTAO's main pass (:func:`gtao`), with XeGTAO's names and defaults.

    Immutable (derive variants with :meth:`replace`); float settings may be floats or ``()`` /
    ``(B,)`` tensors with gradients (how the fitter and :class:`GTAO` differentiate them).
    Equality is identity; compare :meth:`to_dict` outputs.

    Attributes (XeGTAO's ``GTAOSettings`` in ``XeGTAO.h``; default, valid range here, XeGTAO's UI range):
        radius: ``Radius``, view-space (world) units, ``> 0``. Default 0.5 (XeGTAO). XeGTAO's
            ray-traced reference uses ray length = ``Radius``; :meth:`scaled` sets it to ``d``.
        radius_multiplier: ``RadiusMultiplier``, ``> 0`` (UI 0.3–3.0). Default 1.457 (XeGTAO's
            auto-tuned value). Effective radius ``R = radius · radius_multiplier``.
        falloff_range: ``FalloffRange``, ``[0, 1]``. Default 0.615. A sample's weight falls
            linearly from 1 to 0 over the last ``falloff_range · R`` of ``R``; 0 = hard edge.
        sample_distribution_power: ``SampleDistributionPower``, ``> 0`` (UI 1–3). Default 2.0.
            Step ``k`` of ``N`` sits at ``((k + noise)/N)^power`` of the screen radius.
        thin_occluder_compensation: ``ThinOccluderCompensation``, ``>= 0`` (UI 0–0.7). Default
            0.0. The sample's view-z difference is scaled by ``1 + c`` in the falloff distance.
        final_value_power: ``FinalValuePower``, ``>= 0`` (UI 0.5–5). Default 2.2. Output
            ``max(0.03, visibility ^ power)``.
        quality: ``QualityLevel`` as a name, one of :data:`QUALITY_PRESETS` (``"low"`` 1×2,
            ``"medium"`` 2×2, ``"high"`` 3×3, ``"ultra"`` 9×3 slices × steps). Default ``"high"``
            (XeGTAO's default level 2).
        slice_count, steps_per_slice: explicit counts (1–64 and 1–32) overriding the preset;
            ``None`` = the preset's. After construction both hold the values in use.
        noise: one of :data:`NOISES`. Default ``"hilbert"`` (XeGTAO's sample application).
        noise_index: XeGTAO's ``NoiseIndex`` (temporal index, ``frame % 64`` with TAA), 0–63.
            Default 0 (no TAA).
        lookup: one of :data:`LOOKUPS`. Default ``"nearest"`` (XeGTAO).
        tau: temperature of the per-side max (cosine units), ``>= 0``; 0 = the exact max
            (XeGTAO). Default 0. Not differentiated.

    ``DenoisePasses`` and ``DepthMIPSamplingOffset`` are not settings here (no denoiser, no depth
    MIPs: see the module docstring).

    >>> s = GTAOSettings(quality="ultra")
    >>> s.slice_count, s.steps_per_slice, s.radius_multiplier
    (9, 3, 1.457)
    >>> GTAOSettings(falloff_range=1.5)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: falloff_range: expected [0, 1], got 1.5
    """

    radius: float | torch.Tensor = 0.5
    radius_multiplier: float | torch.Tensor = 1.457
    falloff_range: float | torch.Tensor = 0.615
    sample_distribution_power: float | torch.Tensor = 2.0
    thin_occluder_compensation: float | torch.Tensor = 0.0
    final_value_power: float | torch.Tensor = 2.2
    quality: str = "high"
    slice_count: int | None = None
    steps_per_slice: int | None = None
    noise: str = "hilbert"
    noise_index: int = 0
    lookup: str = "nearest"
    tau: float = 0.0

    def __post_init__(self):
        for name, rule in _RULES.items():
            object.__setattr__(self, name, _check_float(getattr(self, name), name, rule))
        check_choice(self.quality, "quality", tuple(QUALITY_PRESETS))
        ps, pt = QUALITY_PRESETS[self.quality]
        object.__setattr__(self, "slice_count",
                           ps if self.slice_count is None else _check_count(self.slice_count, "slice_count", 1, 64))
        object.__setattr__(self, "steps_per_slice", pt if self.steps_per_slice is None
                           else _check_count(self.steps_per_slice, "steps_per_slice", 1, 32))
        check_choice(self.noise, "noise", NOISES)
        _check_count(self.noise_index, "noise_index", 0, 63)
        check_choice(self.lookup, "lookup", LOOKUPS)
        tau = self.tau
        if isinstance(tau, torch.Tensor):
            if tau.numel() != 1:
                raise ValueError(f"tau: expected a scalar, got a tensor of shape {tuple(tau.shape)}")
            tau = float(tau.detach())
        if isinstance(tau, bool) or not isinstance(tau, (int, float)):
            raise TypeError(f"tau: expected a float >= 0, got {type(tau).__name__}")
        if not (math.isfinite(float(tau)) and tau >= 0):
            raise ValueError(f"tau: expected a finite float >= 0, got {tau}")
        object.__setattr__(self, "tau", float(tau))

    def replace(self, **changes) -> "GTAOSettings":
        """A copy with ``changes`` (re-validated). Changing ``quality`` resets the counts to the
        new preset unless they are given too."""
        if "quality" in changes:
            changes.setdefault("slice_count", None)
            changes.setdefault("steps_per_slice", None)
        return dataclasses.replace(self, **changes)

    @classmethod
    def scaled(cls, distance: float, **changes) -> "GTAOSettings":
        """XeGTAO's defaults with ``radius = distance`` (world units): the reference's ray length
        (XeGTAO's ``ReferenceRTAOConstants`` uses ``Radius``), the rest as given."""
        d = _check_float(distance, "distance", "> 0")
        if isinstance(d, torch.Tensor):
            raise TypeError("distance: expected a float > 0, got a tensor")
        return cls(**{"radius": d, **changes})

    @property
    def effective_radius(self):
        """``radius · radius_multiplier`` (world units)."""
        return self.radius * self.radius_multiplier

    def to_dict(self) -> dict:
        """JSON-ready: every field, tensors as floats (scalars) or lists (per view)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                v = v.detach().cpu().tolist()
            out[f.name] = v
        out["estimator"] = "gtao"
        return out

    @classmethod
    def from_dict(cls, d: dict) -> "GTAOSettings":
        """Inverse of :meth:`to_dict` (unknown keys are a ``ValueError`` naming them)."""
        if not isinstance(d, dict):
            raise TypeError(f"d: expected a dict, got {type(d).__name__}")
        d = dict(d)
        est = d.pop("estimator", "gtao")
        if est != "gtao":
            raise ValueError(f"estimator: expected 'gtao', got {est!r}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"d: unknown GTAO setting(s) {unknown}; expected some of {sorted(names)}")
        for k in PARAM_NAMES:
            if isinstance(d.get(k), list):
                d[k] = torch.tensor(d[k], dtype=torch.float64)
        return cls(**d)


# ----------------------------------------------------------------------------------------------
# noise (XeGTAO's sample: Hilbert curve index driving R2)
# ----------------------------------------------------------------------------------------------

def hilbert_index(x: int, y: int, level: int = 6) -> int:
    """XeGTAO's ``HilbertIndex(posX, posY)`` for a ``2^level`` square (level 6: 64×64), literally."""
    width = 1 << level
    x, y = x % width, y % width
    index = 0
    cur = width // 2
    while cur > 0:
        rx = 1 if (x & cur) > 0 else 0
        ry = 1 if (y & cur) > 0 else 0
        index += cur * cur * ((3 * rx) ^ ry)
        if ry == 0:
            if rx == 1:
                x = width - 1 - x
                y = width - 1 - y
            x, y = y, x
        cur //= 2
    return index


@functools.lru_cache(maxsize=4)
def _hilbert_table(kind: str) -> tuple:
    """The Hilbert index of each pixel of one period (rows = y): 64×64 (``"hilbert"``) or 4×4
    (``"tile4"``, a level-2 curve)."""
    level = 6 if kind == "hilbert" else 2
    n = 1 << level
    return tuple(tuple(hilbert_index(x, y, level) for x in range(n)) for y in range(n))


@constant_result
def _hilbert_tensor(kind: str) -> torch.Tensor:
    """:func:`_hilbert_table` as a float32 ``(n, n)`` tensor (exact: indices < 2^12); a graph
    constant under ``torch.compile`` (it depends on ``kind`` only)."""
    return torch.tensor(_hilbert_table(kind), dtype=torch.float32)


def _noise_from_table(table: torch.Tensor, height, width, noise_index) -> torch.Tensor:
    """The R2 map of :func:`gtao_noise` from the period's Hilbert table, in tensor ops only, so
    that the same code runs eagerly and traced with symbolic ``height``, ``width`` and
    ``noise_index`` (one compiled graph for every resolution and temporal index).

    ``index · R2`` is formed exactly in float64 (a product of two float32 numbers is exact there)
    and rounded once to float32: the correctly rounded float32 product, whether or not a compiler
    fuses it with the ``+ 0.5`` (no FMA can change it)."""
    n = table.shape[0]
    idx = table.repeat((height + n - 1) // n, (width + n - 1) // n)[:height, :width]  # (x mod n, y mod n)
    idx = idx + _NOISE_TEMPORAL * noise_index  # noise_index: 0..63 (checked by GTAOSettings)
    a = torch.tensor(_R2, dtype=torch.float32, device=table.device).double()
    v = (idx[..., None].double() * a).float() + 0.5
    return v - torch.floor(v)


def gtao_noise(height: int, width: int, kind: str = "hilbert", noise_index: int = 0, *,
               dtype=torch.float32, device=None) -> torch.Tensor:
    """Per-pixel ``(noiseSlice, noiseSample)`` of XeGTAO's ``SpatioTemporalNoise``: ``(H, W, 2)``.

    ``frac(0.5 + index · (0.7548776662, 0.5698402910))`` in float32 (the HLSL's ``float2``), with
    ``index`` the Hilbert index of ``(x mod 64, y mod 64)`` (``"hilbert"``) or of ``(x mod 4, y mod
    4)`` on a level-2 curve (``"tile4"``) plus ``288 · noise_index``; ``"none"`` is all zero.
    Pixel ``(i, j)`` (row i from the top) is XeGTAO's ``pixCoord = (j, i)``.
    """
    check_choice(kind, "noise", NOISES)
    if kind == "none":
        return torch.zeros(height, width, 2, dtype=dtype, device=device)
    return _noise_from_table(_hilbert_tensor(kind), height, width, noise_index).to(dtype=dtype, device=device)


@functools.lru_cache(maxsize=8)
def _noise(height: int, width: int, kind: str, noise_index: int, dtype, device: str) -> torch.Tensor:
    """:func:`gtao_noise` of the pass, cached (built in a few ms per 512² call; the pass only reads
    it, never in place, and it depends on nothing but these arguments). Built outside inference
    mode: a first call under ``torch.inference_mode()`` would otherwise cache an inference tensor,
    which a later call with gradients cannot save for its backward."""
    with torch.inference_mode(False), torch.no_grad():
        return gtao_noise(height, width, kind, noise_index, dtype=dtype, device=device)


def _traced_noise(height, width, kind: str, noise_index, dtype, device) -> torch.Tensor:
    """:func:`gtao_noise` under ``torch.compile``: the period's table is a graph constant, the
    rest is traced (symbolic sizes and ``noise_index`` allowed: no recompile per frame index)."""
    if kind == "none":
        return torch.zeros(height, width, 2, dtype=dtype, device=device)
    return _noise_from_table(_hilbert_tensor(kind).to(device), height, width, noise_index).to(dtype)


# ----------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------

def _split_input(x, normal, proj, mask):
    """Both forms → ``(depth (B,1,H,W), normal, proj, mask, name of the depth argument)``."""
    from .gbuffer import GBuffer, unpack_gbuffer

    if isinstance(x, GBuffer):
        position, normal, proj, mask = unpack_gbuffer(x, normal, proj, mask)
        return -position[:, 2:3], normal, proj, mask, "position"
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"position: expected a GBuffer or a (B, 3, H, W) position / (B, 1, H, W) depth tensor, "
                        f"got {type(x).__name__}")
    if x.dim() == 4 and x.shape[1] == 1:
        return x, normal, proj, mask, "depth"
    check_shape(x, "position", ("B", 3, "H", "W"), floating=True)
    return -x[:, 2:3], normal, proj, mask, "position"


def _proj_consts(proj: torch.Tensor, B: int, like: torch.Tensor, validate: bool = True):
    """``(B, 4, 4)`` OpenGL perspective → ``(B, 4)``: NDCToViewMul.xy, NDCToViewAdd.xy (XeGTAO).
    ``validate=False``: the value checks (perspective, no skew) are skipped (shapes still checked)."""
    if not isinstance(proj, torch.Tensor):
        raise TypeError(f"proj: expected a torch.Tensor of shape (4, 4) or ({B}, 4, 4), got {type(proj).__name__}")
    if proj.dim() == 2:
        check_shape(proj, "proj", (4, 4), floating=True)
        proj = proj[None]
    elif not (proj.dim() == 3 and proj.shape[0] in (1, B) and proj.shape[1:] == (4, 4)):
        raise ValueError(f"proj: expected shape (4, 4), (1, 4, 4) or ({B}, 4, 4), got {tuple(proj.shape)}")
    check_same_device_dtype(like, "the image tensors", proj=proj)
    if validate:
        check_perspective(proj, "proj")
        skew = proj[:, [0, 1, 0, 1], [1, 0, 3, 3]].detach()
        if bool((skew != 0).any()):
            raise ValueError(f"proj: expected P01 = P10 = P03 = P13 = 0 (no skew or shift, as XeGTAO assumes), got "
                             f"{skew[0].tolist()}")
    proj = proj.expand(B, 4, 4)
    p00, p11, p02, p12 = proj[:, 0, 0], proj[:, 1, 1], proj[:, 0, 2], proj[:, 1, 2]
    return torch.stack((2.0 / p00, -2.0 / p11, (p02 - 1.0) / p00, (1.0 + p12) / p11), dim=1)


class _Prepared:
    """Validated inputs in the compute dtype (attributes documented in :func:`_prepare`)."""

    __slots__ = ("depth", "normal", "consts", "covered", "params", "slices", "steps", "lookup", "tau", "noise",
                 "out_dtype")


def _prepare(settings, x, normal, proj, mask, validate: bool = True) -> _Prepared:
    """Validate and convert the inputs of :func:`gtao`. ``validate=False`` skips the value checks
    (finite and positive depth, non-zero normals, a perspective projection without skew, the
    settings' tensor values: each a device→host read); types, shapes, devices and dtypes are
    always checked. Under ``torch.compile`` the memory estimate is then a trace-time constant
    and, with ``validate=False``, the noise is traced (:func:`_traced_noise`), so
    ``fullgraph=True`` traces the call."""
    check_bool(validate, "validate")
    if not isinstance(settings, GTAOSettings):
        raise TypeError(f"settings: expected a GTAOSettings, got {type(settings).__name__}")
    depth, normal, proj, mask, dname = _split_input(x, normal, proj, mask)
    dims = check_shape(depth, dname if dname == "depth" else "position", ("B", 1, "H", "W"), floating=True)
    B, H, W = dims["B"], dims["H"], dims["W"]
    if min(B, H, W) < 1:
        raise ValueError(f"{dname}: expected B, H, W >= 1, got shape {tuple(depth.shape)}")
    check_shape(normal, "normal", (B, 3, H, W), floating=True)
    check_same_device_dtype(depth, dname, normal=normal)
    out_dtype = depth.dtype
    cdt = compute_dtype(depth.dtype)
    covered = depth > 0 if mask is None else check_mask(mask, (B, H, W), depth)
    pts = B * H * W * settings.slice_count * settings.steps_per_slice * 2
    nbytes = B * H * W * 200 * cdt.itemsize + min(pts, _POINTS_OTHER) * 60 * cdt.itemsize
    if torch.compiler.is_compiling():  # sizes may be symbolic: not in the message
        check_alloc_traced(nbytes, f"{dname}/quality ({settings.slice_count} x {settings.steps_per_slice} slices x "
                           "steps)", str(depth.device))
    else:
        check_alloc(nbytes, f"{dname}/quality ({B} view(s) of {W} x {H} pixels, {settings.slice_count} x "
                            f"{settings.steps_per_slice} slices x steps)", device=depth.device)
    consts = _proj_consts(proj, B, depth, validate).to(cdt)
    like = depth.to(cdt)
    if validate:
        _check_values(settings, depth, normal, covered, like, dname, B)
    params = {name: as_batch_param(getattr(settings, name), name, B, like=like) for name in _RULES}
    p = _Prepared()
    p.depth, p.normal, p.consts, p.covered, p.params = like, normal.to(cdt), consts, covered, params
    p.slices, p.steps, p.lookup, p.tau = settings.slice_count, settings.steps_per_slice, settings.lookup, settings.tau
    if torch.compiler.is_compiling() and not validate:  # (with the value checks' graph breaks, the cached
        # eager table as before: a graph constant live across them trips a dynamo bug in torch 2.13)
        p.noise = _traced_noise(H, W, settings.noise, settings.noise_index, cdt, depth.device)
    else:
        p.noise = _noise(H, W, settings.noise, settings.noise_index, cdt, str(depth.device))
    p.out_dtype = out_dtype
    return p


def _check_values(settings, depth, normal, covered, like, dname: str, B: int) -> None:
    """The value checks of :func:`_prepare` (``validate=True``)."""
    check_finite(depth, dname, where=covered)
    check_finite(normal, "normal", where=covered)
    dd = depth.detach()
    if bool(((dd <= 0) & covered).any()):
        raise ValueError(f"{dname}: expected a positive linear depth (view z < 0) on covered pixels, got "
                         f"{int(((dd <= 0) & covered).sum())} pixel(s) at or behind the eye")
    nd = normal.detach().to(like.dtype)
    n2 = (nd * nd).sum(1, keepdim=True)
    bad = covered & ~((n2 > 0) & (n2 < math.inf))
    if bool(bad.any()):
        raise ValueError(f"normal: expected non-zero normals of finite length on covered pixels, got "
                         f"{int(bad.sum())} zero-length (or overflowing)")
    for name, rule in _RULES.items():
        t = as_batch_param(getattr(settings, name), name, B, like=like)
        if not _opaque(t):
            td = t.detach()
            if not bool(torch.isfinite(td).all()):
                raise ValueError(f"{name}: expected finite values, got {td.tolist()}")
            if not bool(_rule_ok(td, rule).all()):
                raise ValueError(f"{name}: expected {rule}, got {td.tolist()}")


def _opaque(t: torch.Tensor) -> bool:
    if torch.compiler.is_compiling():
        return True
    return bool(torch._C._functorch.is_functorch_wrapped_tensor(t))


def _background_depth(depth, covered, eff_radius) -> torch.Tensor:
    """``(B, 1, 1, 1)`` far depth for background texels (detached, a power of two per view)."""
    zmax = torch.where(covered, depth.detach(), torch.zeros((), dtype=depth.dtype, device=depth.device)).amax(
        dim=(1, 2, 3))
    v = zmax + _BG_MARGIN * eff_radius.detach() + 1.0
    return torch.exp2(torch.ceil(torch.log2(v))).reshape(-1, 1, 1, 1)


# ----------------------------------------------------------------------------------------------
# the pass (vectorised): helpers
# ----------------------------------------------------------------------------------------------

def _safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """``sqrt(max(x, _SQRT_EPS))``: finite value and gradient at 0 (the gradient is 0 below the floor)."""
    return torch.sqrt(x.clamp_min(_SQRT_EPS))


def _fast_acos(x: torch.Tensor) -> torch.Tensor:
    """XeGTAO_FastACos: ``res = (−0.156583|x| + π/2)·sqrt(1 − |x|)``; ``x >= 0 ? res : π − res``."""
    a = x.abs()
    res = (_FAST_K * a + _FAST_HALF_PI) * _safe_sqrt(1.0 - a)
    return torch.where(x >= 0, res, _FAST_PI - res)


def _smooth_max(low: torch.Tensor, vals: torch.Tensor, dim: int, tau: float, keep: dict | None = None,
                ip: bool = False) -> torch.Tensor:
    """``max(low, max_dim vals)`` (tau = 0) or the softmax-weighted mean ``Σ softmax(v/τ) v`` of
    ``low`` and ``vals`` along ``dim`` (never above the max, so it stays in the values' range).

    ``tau > 0`` is evaluated as ``m + Σ e·(v − m) / Σ e`` with ``e = exp((v − m)/τ)``, ``m`` the
    exact max (a detached constant: the result does not depend on the shift, so no gradient flows
    through it): the low horizon's term is kept apart from the samples' (no concatenation), one
    ``exp`` per candidate, ``e = 1`` at the max (the denominator is ``>= 1``), and candidates tied
    with the max contribute exactly 0 to the correction (so a tie, e.g. a sample out of range at
    the low horizon, gives the max exactly and well-conditioned gradients at tiny ``τ``). The
    exponent is floored at ``−_EXP_FLOOR`` and a weight below ``e^−60`` of the max's is then set to
    exactly 0 (below ``−87`` float32's ``exp`` turns subnormal, which costs the CPU 20–80× a normal
    ``exp``, as at small ``τ``; a weight *kept* at ``e^−60`` instead would make the result depend on
    the detached shift, and its gradient would grow like ``e^−60/τ`` as ``τ → 0``; at most
    ``~1e−26`` on the result; the candidates are cosines, so the floor is only applied below
    ``τ = 2.5/60``). ``ip``: the same ops, in place
    where they can be (no graph, also with ``keep``): the same values bit for bit. ``keep``: receives ``e`` of the
    samples (``e_smp``, the shape of ``vals``), of the low horizon (``e_low``), ``1 / Σ e``
    (``inv_den``), ``m`` (``m``) and the correction ``Σ e·(v − m) / Σ e`` (``corr``) (those three
    of the result's shape with ``dim`` kept) for a hand backward."""
    if tau == 0.0:
        return torch.maximum(low.squeeze(dim), vals.amax(dim=dim))
    inv_tau = 1.0 / tau
    m = torch.maximum(low.detach(), vals.detach().amax(dim=dim, keepdim=True))   # no gradient or tangent
    # the candidates are cosines (|v − m| <= 2 up to rounding): the floor can only act below τ = 2.5/60
    floor = _EXP_FLOOR * tau < 2.5
    if ip or (keep is not None and not torch.is_grad_enabled()):      # no graph: in place
        d = torch.sub(vals, m)
        e = torch.mul(d, inv_tau)
        d_low = torch.sub(low, m)
        e_low = torch.mul(d_low, inv_tau)
        if floor:  # weights below e^-60 are exactly 0 (see the docstring)
            f, f_low = (e > -_EXP_FLOOR).to(e.dtype), (e_low > -_EXP_FLOOR).to(e.dtype)
            e.clamp_min_(-_EXP_FLOOR), e_low.clamp_min_(-_EXP_FLOOR)
        e.exp_(), e_low.exp_()
        if floor:
            e.mul_(f), e_low.mul_(f_low)
        den = e.sum(dim=dim, keepdim=True).add_(e_low)
        corr = d.mul_(e).sum(dim=dim, keepdim=True).addcmul_(e_low, d_low).div_(den)
        if keep is None:
            return corr.add_(m).squeeze(dim)
        keep.update(e_smp=e, e_low=e_low, inv_den=den.reciprocal_(), m=m, corr=corr)
        return (corr + m).squeeze(dim)
    d = vals - m
    d_low = low - m
    e, e_low = torch.mul(d, inv_tau), torch.mul(d_low, inv_tau)
    if floor:  # weights below e^-60 are exactly 0 (see the docstring)
        f, f_low = (e > -_EXP_FLOOR).to(e.dtype).detach(), (e_low > -_EXP_FLOOR).to(e.dtype).detach()
        e, e_low = torch.exp(e.clamp_min(-_EXP_FLOOR)) * f, torch.exp(e_low.clamp_min(-_EXP_FLOOR)) * f_low
    else:
        e, e_low = torch.exp(e), torch.exp(e_low)
    den = e.sum(dim=dim, keepdim=True) + e_low
    corr = torch.addcmul(torch.mul(d, e).sum(dim=dim, keepdim=True), e_low, d_low) / den
    if keep is not None:
        keep.update(e_smp=e, e_low=e_low, inv_den=1.0 / den, m=m, corr=corr.detach())
    return (corr + m).squeeze(dim)


def _chunk_sum(tex, depth, normal, noise, consts, effr, fr, sdp, thin, slice_ids, rows, H: int, W: int,
               slices: int, steps: int, lookup: str, tau: float, hard_edge: bool | None,
               keep: dict | None = None, on_slice=None, lean: bool = False) -> torch.Tensor:
    """Σ over the slices ``slice_ids`` of ``projectedNormalVecLength · (iarc0 + iarc1)`` for the
    pixel rows ``rows = (r0, r1)``: ``(B, r1 − r0, W)``.

    ``tex``: ``(B, 1, H, W)`` sample depths (background = far); ``depth``/``normal``: the block's
    ``(B, 1, h, W)`` / ``(B, 3, h, W)`` (XeGTAO space, normalised); ``noise``: ``(h, W, 2)``;
    ``consts``: ``(B, 4)``; ``effr, fr, sdp, thin``: ``(B,)``. ``hard_edge``: ``False`` when every
    ``falloff_range > 0`` (known on the host), ``None`` when unknown (both branches, selected).
    ``keep``: a dict that receives the chunk's intermediates (the hand-derived backward of
    :mod:`ssao_torch._gtao_chunk` reads them; the values are the same with or without it).

    ``lean``: with ``keep`` (no graph), the sample positions' chain runs in place and is not kept
    (:func:`_horizons`; for a hand reverse that needs no derivative through the positions).
    ``on_slice``: with ``keep``, a callable ``on_slice(k, hc_k, h0_k, h1_k, keep_k)`` run right
    after the samples of the chunk's ``k``-th slice (its horizons ``(B, 2, 1, h, W)``, ``h0, h1``
    ``(B, 1, h, W)`` and its sample-level intermediates, while they are in cache): the hand
    backward's per-slice reverse; ``keep`` then holds the pixel- and slice-level ones only.

    Without a graph or ``keep`` (eager) the samples run one slice at a time in place (reused
    buffers, :func:`_horizons`): the same elementwise ops, so the same values bit for bit.
    The sample's view position uses ``NDCToViewMul·screen + NDCToViewAdd = k ± Mul·offset/size``
    (``k`` the pixel's, the offset in pixels).
    """
    r0, r1 = rows
    h = r1 - r0
    B = depth.shape[0]
    dt, dev = depth.dtype, depth.device
    # pixel-level, shape (B, 1, 1, h, W)  [dims: view, slice, step, row, col]
    pv = lambda t: t.reshape(B, 1, 1, 1, 1)
    mx, my, ax, ay = (pv(consts[:, k]) for k in range(4))
    u = ((torch.arange(W, device=dev, dtype=dt) + 0.5) * (1.0 / W)).view(1, 1, 1, 1, W)
    v = ((torch.arange(r0, r1, device=dev, dtype=dt) + 0.5) * (1.0 / H)).view(1, 1, 1, h, 1)
    z = depth.reshape(B, 1, 1, h, W) * _CENTER_Z_SCALE
    kx, ky = mx * u + ax, my * v + ay
    cx, cy, cz = kx * z, ky * z, z
    inv_c = 1.0 / _safe_sqrt(cx * cx + cy * cy + cz * cz)
    vx, vy, vz = -cx * inv_c, -cy * inv_c, -cz * inv_c
    nx, ny, nz = (normal[:, k].reshape(B, 1, 1, h, W) for k in range(3))
    R = pv(effr)
    ssr = R / (z * (mx * (1.0 / W)))                     # screenspaceRadius (pixels)
    min_s = _PIXEL_TOO_CLOSE / ssr
    n_slice = noise[..., 0].reshape(1, 1, 1, h, W)
    n_sample = noise[..., 1].reshape(1, 1, 1, h, W)
    # slice-level (B, K, 1, h, W)
    K = len(slice_ids)
    ks = torch.tensor(slice_ids, device=dev, dtype=dt).view(1, K, 1, 1, 1)
    phi = (ks + n_slice) / slices * _PI
    cphi, sphi = torch.cos(phi), torch.sin(phi)
    dv = cphi * vx + sphi * vy
    ox, oy, oz = cphi - dv * vx, sphi - dv * vy, -dv * vz            # orthoDirectionVec
    axx, axy, axz = oy * vz - oz * vy, oz * vx - ox * vz, ox * vy - oy * vx   # cross(ortho, viewVec)
    ainv = 1.0 / _safe_sqrt(axx * axx + axy * axy + axz * axz)
    axx, axy, axz = axx * ainv, axy * ainv, axz * ainv
    nda = nx * axx + ny * axy + nz * axz
    px, py, pz = nx - axx * nda, ny - axy * nda, nz - axz * nda    # projectedNormalVec
    sign_n = torch.sign(ox * px + oy * py + oz * pz)
    plen2 = px * px + py * py + pz * pz
    plen = _safe_sqrt(plen2)
    pdv = px * vx + py * vy + pz * vz
    cos_q = pdv / plen.clamp_min(_LEN_FLOOR)
    cos_n = cos_q.clamp(0.0, 1.0)
    n_ang = sign_n * _fast_acos(cos_n)
    low = torch.stack((torch.cos(n_ang + _PI_HALF), torch.cos(n_ang - _PI_HALF)), dim=1)   # (B, 2, K, 1, h, W)
    # step-level (B, K, T, h, W): screen offsets in pixels (s · omega)
    js = torch.arange(steps, device=dev, dtype=dt).view(1, 1, steps, 1, 1)
    sn = n_sample + (ks + js * steps) * _R1
    sn = sn - torch.floor(sn)
    base = (js + sn) / steps
    bp = base ** pv(sdp)
    s = bp + min_s
    s_ssr = s * ssr
    offx, offy = s_ssr * cphi, s_ssr * (-sphi)                        # s · omega (pixels)
    if lookup == "nearest":
        offx, offy = torch.round(offx), torch.round(offy)
    # sample-level (B, 2, K, T, h, W) [dims: view, side (+ / − offset), slice, step, row, col]. In place
    # (``ip``: nothing records a graph or keeps intermediates) one slice at a time, the same ops into
    # reused buffers: the same values bit for bit, and a slice's few live buffers stay in the CPU's cache
    ip = keep is None and _no_graph(tex, depth, normal, consts, effr, fr, sdp, thin)
    pix = (u, v, kx, ky, cx, cy, cz, vx, vy, vz, R, mx, my)
    plen_f = plen + _PROJ_NORMAL_FUDGE * (1.0 - plen)
    n_ang_s, cos_n_s, plen_f = n_ang[:, :, 0], cos_n[:, :, 0], plen_f[:, :, 0]
    sin_n = torch.sin(n_ang_s)
    if keep is not None:
        keep.update(z=z, kx=kx, ky=ky, vx=vx, vy=vy, vz=vz, R=R, ssr=ssr, min_s=min_s, cphi=cphi, sphi=sphi,
                    axx=axx, axy=axy, axz=axz, px=px, py=py, pz=pz, sign_n=sign_n, plen2=plen2, plen=plen,
                    cos_q=cos_q, cos_n=cos_n_s, n_ang=n_ang_s, sin_n=sin_n, low=low, base=base, bp=bp, s=s,
                    plen_f=plen_f)
    if (ip or on_slice is not None) and K > 1:
        # one slice at a time (the same elementwise ops: the same values); on_slice(k, hc_k, h0_k, h1_k, keep_k)
        # sees each slice's horizons and, with keep, its sample-level intermediates while they are in cache
        hcs, h0s, h1s = [], [], []
        for k in range(K):
            kk = None if on_slice is None else {}
            hc_k = _horizons(tex, offx[:, k:k + 1], offy[:, k:k + 1], low[:, :, k:k + 1], pix, fr, thin, r0, H, W,
                             lookup, tau, hard_edge, ip, kk, lean)
            h0_k, h1_k = -_fast_acos(hc_k[:, 1]), _fast_acos(hc_k[:, 0])
            if on_slice is not None:
                on_slice(k, hc_k, h0_k, h1_k, kk)
            hcs.append(hc_k), h0s.append(h0_k), h1s.append(h1_k)
        hc, h0, h1 = torch.cat(hcs, dim=2), torch.cat(h0s, dim=1), torch.cat(h1s, dim=1)
    else:
        kk = keep if on_slice is None else {}
        hc = _horizons(tex, offx, offy, low, pix, fr, thin, r0, H, W, lookup, tau, hard_edge, ip, kk, lean)
        h0 = -_fast_acos(hc[:, 1])
        h1 = _fast_acos(hc[:, 0])
        if on_slice is not None:
            on_slice(0, hc, h0, h1, kk)
    iarc0 = (cos_n_s + 2.0 * h0 * sin_n - torch.cos(2.0 * h0 - n_ang_s)) / 4.0
    iarc1 = (cos_n_s + 2.0 * h1 * sin_n - torch.cos(2.0 * h1 - n_ang_s)) / 4.0
    if keep is not None:
        keep.update(hc=hc, h0=h0, h1=h1, iarc0=iarc0, iarc1=iarc1)
    return (plen_f * (iarc0 + iarc1)).sum(dim=1)


def _horizons(tex, offx, offy, low, pix, fr, thin, r0: int, H: int, W: int, lookup: str, tau: float,
              hard_edge: bool | None, ip: bool, keep: dict | None, lean: bool = False) -> torch.Tensor:
    """Each side's horizon cosine ``(B, 2, K, h, W)`` (the per-side max of :func:`_smooth_max` over
    the low horizon ``low (B, 2, K, 1, h, W)`` and the ``T`` samples at whole- or fractional-pixel
    offsets ``± (offx, offy)`` ``(B, K, T, h, W)`` of the pixel rows ``r0 ..``); ``pix``: the
    chunk's pixel-level tensors (:func:`_chunk_sum`). ``ip``: the in-place form (no graph, no
    ``keep``); ``keep`` receives the sample-level intermediates; ``lean`` (with ``keep``, no
    graph): the sample positions' chain in place, its tensors (``sz, qx, qy, dx, dy, dz, dist,
    arg_d``) kept as ``None`` — for a reverse that needs no derivative through the positions.
    The values are the same in every form."""
    u, v, kx, ky, cx, cy, cz, vx, vy, vz, R, mx, my = pix
    B, K, steps, h = offx.shape[0], offx.shape[1], offx.shape[2], offx.shape[3]
    dt, dev = offx.dtype, offx.device
    pv = lambda t: t.reshape(B, 1, 1, 1, 1)
    sgn = torch.tensor([1.0, -1.0], device=dev, dtype=dt).view(1, 2, 1, 1, 1, 1)
    e = lambda t: t.unsqueeze(1)                                      # against the side dim
    if lookup == "nearest":
        idx = _texel_index(offx, offy, r0, B, H, W)                   # the exact texel (as the HLSL's point sampler)
        sz = tex.reshape(-1).index_select(0, idx.reshape(-1)).view(B, 2, K, steps, h, W)
        grid = None
    else:
        idx = None
        gx = (2.0 * u - 1.0).unsqueeze(1) + sgn * (offx * (2.0 / W)).unsqueeze(1)
        gy = (2.0 * v - 1.0).unsqueeze(1) + sgn * (offy * (2.0 / H)).unsqueeze(1)
        grid = torch.stack((gx, gy), dim=-1).reshape(B, 2 * K * steps * h, W, 2)
        sz = F.grid_sample(tex, finite_grid(grid) if torch.is_grad_enabled() else grid, mode="bilinear",
                           padding_mode="border", align_corners=False).reshape(B, 2, K, steps, h, W)
    hx, hy = e(mx) * 0.5, e(my) * 0.5
    # the sample's NDCToViewMul · screen + NDCToViewAdd = k ± Mul · offset / size (kx, ky: the pixel's)
    qx = _pm(kx, offx * (mx * (1.0 / W)), ip)
    qy = _pm(ky, offy * (my * (1.0 / H)), ip)
    # ThinOccluderCompensation 0 (XeGTAO's default; known on the host): the falloff distance is the
    # sample distance, dxy2 + dz2 · 1 = dxy2 + dz2 bit for bit — reused without a graph (with one,
    # autograd needs the separate node for the gradient to thin_occluder_compensation)
    no_thin = (ip or keep is not None) and thin.device.type == "cpu" and not _opaque(thin) and \
        bool((thin == 0).all())
    tk = e(pv(thin)) + 1.0
    lean = lean and keep is not None and not torch.is_grad_enabled()
    if ip or lean:
        # in place (lean: with keep, for a hand reverse that needs no sample positions — what it reads,
        # arg_f, fbase, dz2 and the rest below, is kept; the position chain is not): the same ops
        dx = qx.mul_(sz).sub_(e(cx))                                  # sample − centre (view space)
        dy = qy.mul_(sz).sub_(e(cy))
        dz = sz.sub_(e(cz))
        dz2 = dz * dz
        dxy2 = torch.mul(dx, dx).addcmul_(dy, dy)
        if lean:
            arg_d = dxy2 + dz2
            dist = _safe_sqrt(arg_d)
            shc_raw = dx.mul_(e(vx)).addcmul_(dy, e(vy)).addcmul_(dz, e(vz)).div_(dist)
            arg_f = arg_d if no_thin else torch.addcmul(dxy2, dz2, tk * tk)
            fbase = dist if no_thin else _safe_sqrt(arg_f)
            sz = qx = qy = dx = dy = dz = dist = arg_d = None           # overwritten / not read by the reverse
        else:
            dist = torch.add(dxy2, dz2).clamp_min_(_SQRT_EPS).sqrt_()
            shc_raw = dx.mul_(e(vx)).addcmul_(dy, e(vy)).addcmul_(dz, e(vz)).div_(dist)
            fbase = dist if no_thin else dxy2.addcmul_(dz2, tk * tk).clamp_min_(_SQRT_EPS).sqrt_()
            del dy, dz, dist, dz2
    else:
        dx = qx * sz - e(cx)
        dy = qy * sz - e(cy)
        dz = sz - e(cz)
        dz2 = dz * dz
        dxy2 = torch.addcmul(dx * dx, dy, dy)
        arg_d = dxy2 + dz2
        dist = _safe_sqrt(arg_d)
        shc_raw = torch.addcmul(torch.addcmul(dx * e(vx), dy, e(vy)), dz, e(vz)) / dist
        arg_f = arg_d if no_thin else torch.addcmul(dxy2, dz2, tk * tk)
        fbase = dist if no_thin else _safe_sqrt(arg_f)
    Re, fr_abs = e(R), e(pv(fr)) * e(R)
    if hard_edge is False:
        inv_fr = 1.0 / fr_abs
        if ip:
            wgt = torch.sub(Re, fbase, out=fbase).mul_(inv_fr).clamp_(0.0, 1.0)
        else:
            q = (Re - fbase) * inv_fr
            wgt = q.clamp(0.0, 1.0)
        pos = None
    else:
        pos = fr_abs > 0
        den = torch.where(pos, fr_abs, torch.ones_like(fr_abs))
        q = (Re - fbase) / den
        inv_fr = 1.0 / den
        soft = q.clamp(0.0, 1.0)
        wgt = torch.where(pos, soft, (fbase < Re).to(dt))
    if ip:
        shc = shc_raw.sub_(low).mul_(wgt).add_(low)                   # lerp(low, shc, weight)
        del wgt
    else:
        diff = shc_raw - low
        shc = low + wgt * diff
    hc = _smooth_max(low, shc, 3, tau, keep, ip)                     # (B, 2, K, h, W)
    if keep is not None:
        keep.update(sgn=sgn, grid=grid, idx=idx, sz=sz, hx=hx, hy=hy, qx=qx, qy=qy, dx=dx, dy=dy, dz=dz, dz2=dz2,
                    dxy2=dxy2, dist=dist, arg_d=arg_d, arg_f=arg_f, diff=diff, shc_raw=shc_raw, tk=tk, fbase=fbase,
                    fr_b=e(pv(fr)), q=q, inv_fr=inv_fr, pos=pos, wgt=wgt, shc=shc)
    return hc


def _no_graph(*ts) -> bool:
    """Nothing records a graph or a tangent through ``ts`` in eager mode (the chunk may run in place)."""
    if torch.compiler.is_compiling() or _in_functorch():
        return False
    if torch.is_grad_enabled() and any(t.requires_grad for t in ts):
        return False
    return not any(_has_tangent(t) for t in ts)


def _pm(k: torch.Tensor, off: torch.Tensor, ip: bool) -> torch.Tensor:
    """``(B, 2, K, T, h, W)``: ``k + off`` (side 0) and ``k − off`` (side 1); ``k`` a pixel-level
    ``(B, 1, 1, h or 1, W or 1)``, ``off`` ``(B, K, T, h, W)``. ``ip``: written into one new buffer
    (the same values as the stack)."""
    if not ip:
        return torch.stack((k + off, k - off), dim=1)
    out = off.new_empty((off.shape[0], 2) + tuple(off.shape[1:]))
    torch.add(k, off, out=out[:, 0])
    torch.sub(k, off, out=out[:, 1])
    return out


def _texel_index(offx: torch.Tensor, offy: torch.Tensor, r0: int, B: int, H: int, W: int) -> torch.Tensor:
    """``(B, 2, K, T, h, W)`` flat index (int32; int64 from 2^31 texels) into ``tex.reshape(-1)`` (``(B, 1, H, W)`` row-major)
    of the texel at whole-pixel offset ``± (offx, offy)`` (``(B, K, T, h, W)``, rounded) from pixel
    ``(r0 + i, j)``, clamped to the image (the clamp sampler's border): XeGTAO's point sample.

    The exact texel (integer arithmetic in floating point: exact for index ranges below 2^24 in
    float32, float64 above); ``grid_sample``'s nearest mode reaches the same texel through a
    rounded grid coordinate. Piecewise constant: computed without a graph."""
    with torch.no_grad():
        ox, oy = offx.detach(), offy.detach()
        if B * H * W >= 2 ** 24 and ox.dtype != torch.float64:
            ox, oy = ox.double(), oy.double()
        K, T, h = ox.shape[1], ox.shape[2], ox.shape[3]
        j = torch.arange(W, device=ox.device, dtype=ox.dtype)
        i = torch.arange(r0, r0 + h, device=ox.device, dtype=ox.dtype).view(h, 1)
        ip = not (_in_functorch() or torch.compiler.is_compiling())     # in place / out= have no vmap rules
        col = _pm(j, ox, ip)
        row = _pm(i, oy, ip)
        if ip:
            flat = row.clamp_(0, H - 1).mul_(W).add_(col.clamp_(0, W - 1))
        else:
            flat = row.clamp(0, H - 1) * W + col.clamp(0, W - 1)
        if B > 1:
            flat = flat + torch.arange(B, device=ox.device, dtype=ox.dtype).view(B, 1, 1, 1, 1, 1) * (H * W)
        return flat.int() if B * H * W < 2 ** 31 else flat.long()     # int32: a cheaper conversion, half the memory


def _fade(depth, consts, effr, W: int) -> torch.Tensor:
    """``saturate((10 − screenspaceRadius)/100) · 0.5`` per pixel: ``(B, 1, H, W)``."""
    B = depth.shape[0]
    z = depth * _CENTER_Z_SCALE
    ssr = effr.view(B, 1, 1, 1) / (z * (consts[:, 0].view(B, 1, 1, 1) * (1.0 / W)))
    return ((10.0 - ssr) / 100.0).clamp(0.0, 1.0) * 0.5


def _plan(p: _Prepared, chunk, B: int, H: int, W: int, *, per_slice: bool = False, whole: bool = False):
    """Chunks: lists of slice ids × row ranges. Automatic (``chunk=None``): every slice of a block
    of rows (the pixel- and slice-level work runs once per pixel, on tensors of all the chunk's
    slices), the rows chosen so that a chunk holds about ``_POINTS_*`` sample points —
    ``per_slice``: one slice of it (the in-place forward, which runs the samples one slice at a
    time); fewer slices per chunk only where one row of all of them would exceed that. ``whole``:
    every row in one chunk, the slices split only above ``_POINTS_OTHER`` points (under
    ``torch.compile`` with a graph)."""
    K, T = p.slices, p.steps
    if whole and chunk is None:
        kc = max(1, min(K, _POINTS_OTHER // (B * H * W * T * 2)))
        return [(list(range(k0, min(K, k0 + kc))), (0, H)) for k0 in range(0, K, kc)]
    target = _POINTS_CPU if p.depth.device.type == "cpu" else _POINTS_OTHER
    row_pts = B * W * T * 2                                   # sample points of one row of one slice
    if chunk is None:
        kc = K if per_slice else max(1, min(K, target // row_pts))
    else:
        if isinstance(chunk, bool) or not isinstance(chunk, int):
            raise TypeError(f"chunk: expected an int >= 1 (slices per chunk) or None, got {type(chunk).__name__}")
        if chunk < 1:
            raise ValueError(f"chunk: expected an int >= 1 (slices per chunk) or None, got {chunk}")
        kc = min(chunk, K)
    rows = max(1, min(H, target // (row_pts * (1 if per_slice else kc)))) if chunk is None else H
    out = []
    for k0 in range(0, K, kc):
        ids = list(range(k0, min(K, k0 + kc)))
        for r0 in range(0, H, rows):
            out.append((ids, (r0, min(H, r0 + rows))))
    return out


def _in_functorch() -> bool:
    return not torch.compiler.is_compiling() and torch._C._functorch.peek_interpreter_stack() is not None


#: how gradients of the pass are computed: "analytic" (:class:`ssao_torch._gtao_chunk._GTAOPass`: the
#: forward keeps per-pixel Jacobians, hand-derived) or "autograd" (the reference: autograd's graph of
#: each chunk, checkpointed above ``_GRAPH_BUDGET``)
BACKWARDS = ("analytic", "autograd")


def _has_tangent(x) -> bool:
    """True if ``x`` carries a forward-mode tangent (``torch.func.jvp``, :mod:`torch.autograd.forward_ad`)."""
    return isinstance(x, torch.Tensor) and torch.autograd.forward_ad.unpack_dual(x).tangent is not None


def _hard_edge(setting, fr: torch.Tensor, validate: bool) -> bool | None:
    """The falloff branch for :func:`_chunk_sum`: ``False`` when every ``falloff_range`` is known to
    be ``> 0`` (the cheaper soft-edge form only), ``None`` when one may be ``<= 0`` or is unknown
    (both branches, selected per view). A Python-number setting is decided on the host for free; a
    tensor one is read (one host read, part of the checks) only with ``validate`` outside
    ``torch.compile`` and ``torch.func`` — ``validate=False`` makes no host sync."""
    if not isinstance(setting, torch.Tensor):
        return None if float(setting) <= 0 else False
    if not validate or _opaque(fr):  # (_opaque: also under torch.compile)
        return None
    return None if bool((fr.detach() <= 0).any()) else False


def _gtao(settings: GTAOSettings, x, normal=None, proj=None, *, mask=None, chunk=None,
          return_visibility: bool = False, backward: str = "analytic", validate: bool = True):
    p = _prepare(settings, x, normal, proj, mask, validate)
    depth, covered = p.depth, p.covered
    B, _, H, W = depth.shape
    one = torch.ones((), dtype=depth.dtype, device=depth.device)
    effr = p.params["radius"] * p.params["radius_multiplier"]
    z_bg = _background_depth(depth, covered, effr)
    d_c = torch.where(covered, depth, one)                           # background: dummy finite centre
    tex = torch.where(covered, depth, z_bg)
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=depth.dtype, device=depth.device).view(1, 3, 1, 1)
    nrm = torch.where(covered, p.normal, ez)
    nrm = nrm / torch.sqrt((nrm * nrm).sum(1, keepdim=True))
    nrm = nrm * torch.tensor([1.0, 1.0, -1.0], dtype=depth.dtype, device=depth.device).view(1, 3, 1, 1)  # → +Z fwd
    fr, sdp, thin = (p.params[k] for k in ("falloff_range", "sample_distribution_power", "thin_occluder_compensation"))
    check_choice(backward, "backward", BACKWARDS)
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in (tex, d_c, nrm, effr, fr, sdp, thin))
    hard_edge = _hard_edge(settings.falloff_range, fr, validate)
    plan = _plan(p, chunk, B, H, W, per_slice=not grad and not _in_functorch() and not torch.compiler.is_compiling())
    # the hand-derived backward (per-pixel Jacobians from the forward) unless a torch.func transform,
    # torch.compile, a forward-mode tangent or a gradient to the projection needs autograd's graph;
    # with a depth gradient it keeps 3 numbers per sample point until the backward, so above
    # _GRAPH_BUDGET of those the checkpointed autograd path (bounded memory) is taken instead
    n_points = B * H * W * p.slices * p.steps * 2
    kept_bytes = 3 * n_points * depth.element_size() if tex.requires_grad else 0
    analytic = grad and backward == "analytic" and not _in_functorch() and not torch.compiler.is_compiling() and \
        not p.consts.requires_grad and kept_bytes <= _GRAPH_BUDGET and \
        not any(_has_tangent(t) for t in (tex, d_c, nrm, effr, fr, sdp, thin, p.consts))
    if not grad and _kernel_usable(tex, d_c, nrm, p.consts, effr, fr, sdp, thin, p.noise):
        # no graph, eager, on the CPU: the fused Numba kernel (every slice, step and side of a pixel in
        # one pass; the values of the chunks below to rounding, ssao_torch._gtao_numba)
        from . import _gtao_numba

        total = _gtao_numba.slice_sums(tex, d_c, nrm, p.noise, p.consts, effr, fr, sdp, thin, H, W, p.slices,
                                       p.steps, p.lookup, p.tau, hard_edge is False,
                                       _noise_period(settings.noise))[:, None]
        return _finish(p, total, d_c, effr, covered, one, W, return_visibility)
    if torch.compiler.is_compiling():
        if not (grad or torch.is_grad_enabled() and p.consts.requires_grad):
            # nothing to record: one opaque op — the CPU kernel, else an eager loop over the chunks (see
            # _gtao_sums_opaque; a traced chunk costs inductor 1-2 minutes on a 2-core CPU, a traced loop
            # its multiple)
            inner = _plan(p, chunk, B, H, W, per_slice=not _COMPILED_CHUNK)
            kc, rows = len(inner[0][0]), inner[0][1][1] - inner[0][1][0]
            total = _gtao_sums_opaque(tex, d_c, nrm, p.noise, p.consts, effr, fr, sdp, thin, H, W, p.slices, p.steps,
                                      p.lookup, p.tau, rows, kc, hard_edge is False,
                                      _noise_period(settings.noise))[:, None]
            return _finish(p, total, d_c, effr, covered, one, W, return_visibility)
        # with a graph: whole views (a traced loop over row blocks multiplies the compile time)
        plan = _plan(p, chunk, B, H, W, whole=True)
    if analytic:
        plan = _plan(p, chunk, B, H, W, per_slice=True)         # the hand reverse runs one slice at a time too
        from ._gtao_chunk import pass_sums

        total = pass_sums(tex, d_c, nrm, effr, fr, sdp, thin, p.noise, p.consts, plan, H, W, p.slices, p.steps,
                          p.lookup, p.tau, hard_edge, _noise_period(settings.noise))[:, None]
        return _finish(p, total, d_c, effr, covered, one, W, return_visibility)
    # checkpoint the chunks (recompute in backward) unless the whole graph is small
    graph_bytes = n_points * _GRAPH_TENSORS * depth.element_size()
    use_ckpt = grad and not _in_functorch() and graph_bytes > _GRAPH_BUDGET
    blocks = []
    for ids, (r0, r1) in plan:
        args = (tex, d_c[:, :, r0:r1], nrm[:, :, r0:r1], p.noise[r0:r1], p.consts, effr, fr, sdp, thin)
        fn = (lambda *a, _ids=ids, _r=(r0, r1): _chunk_sum(*a, _ids, _r, H, W, p.slices, p.steps, p.lookup, p.tau,
                                                            hard_edge))
        blocks.append(((r0, r1), checkpoint(fn, *args, use_reentrant=False) if use_ckpt else fn(*args)))
    # assemble rows, summing slice chunks
    by_rows: dict = {}
    for rr, val in blocks:
        by_rows[rr] = val if rr not in by_rows else by_rows[rr] + val
    total = torch.cat([by_rows[k] for k in sorted(by_rows)], dim=1)[:, None]      # (B, 1, H, W)
    return _finish(p, total, d_c, effr, covered, one, W, return_visibility)


#: inside :func:`_gtao_sums_opaque` (``torch.compile``, no graph, several chunks): ``True`` runs each
#: chunk through :func:`_compiled_chunk` (inductor's fused chunk), ``False`` through the eager,
#: in-place :func:`_chunk_sum` (the default: on a shared 2-core CPU inductor takes 1–2 minutes to
#: compile the chunk, for ~10 % less time per call at 512²; see :func:`_gtao_sums_opaque`)
_COMPILED_CHUNK = False
#: the backend of :func:`_compiled_chunk`
_CHUNK_BACKEND = "inductor"


@torch.library.custom_op("ssao_torch::gtao_slice_sums", mutates_args=())
def _gtao_sums_opaque(tex: torch.Tensor, d_c: torch.Tensor, nrm: torch.Tensor, noise: torch.Tensor,
                      consts: torch.Tensor, effr: torch.Tensor, fr: torch.Tensor, sdp: torch.Tensor,
                      thin: torch.Tensor, H: int, W: int, slices: int, steps: int, lookup: str, tau: float,
                      rows: int, kc: int, soft_edge: bool, period: int) -> torch.Tensor:
    """The pass's slice sums ``(B, H, W)`` without a graph, as one op that ``torch.compile`` does
    not trace into: an eager loop over the chunks (blocks of ``rows`` pixel rows × ``kc`` slices;
    inputs as :func:`_chunk_sum`'s, whole images), each through the eager in-place
    :func:`_chunk_sum` (one slice's samples at a time in reused buffers: the values of an eager
    call bit for bit) or, with ``_COMPILED_CHUNK``, :func:`_compiled_chunk`. Used under
    ``torch.compile`` whenever nothing needs a gradient: compiling the chunk costs inductor 1–2
    minutes on a shared 2-core CPU (69–149 s, 20×14 or 512², ``dynamic=True``; a traced loop over
    the chunks multiplies that), while it saves ~10 % of a call's time at 512²
    (``benchmarks/bench_gtao.py --compile --compiled-chunk``); the surrounding graph (inputs,
    background, visibility, power) is traced and compiled. ``soft_edge``: every ``falloff_range``
    is known to be ``> 0`` (:func:`_hard_edge`; else both branches are computed — no value is read
    on the host here). On the CPU, where :func:`ssao_torch._gtao_numba.usable`, the fused Numba
    kernel computes the sums instead (called outside dynamo's frame hook, as the eager no-grad
    forward does; ``period``: the noise's period in rows, :func:`_noise_period`)."""
    out = _numba_sums_outside_dynamo()(tex, d_c, nrm, noise, consts, effr, fr, sdp, thin, H, W, slices, steps, lookup,
                                       tau, soft_edge, period)
    if out is not None:
        return out
    fn = _compiled_chunk() if _COMPILED_CHUNK else _chunk_sum
    hard_edge = False if soft_edge else None
    B = d_c.shape[0]
    total = d_c.new_zeros(B, H, W)
    with torch.no_grad():
        for k0 in range(0, slices, kc):
            ids = list(range(k0, min(slices, k0 + kc)))
            for r0 in range(0, H, rows):
                r1 = min(H, r0 + rows)
                total[:, r0:r1] += fn(tex, d_c[:, :, r0:r1], nrm[:, :, r0:r1], noise[r0:r1], consts, effr, fr, sdp,
                                      thin, ids, (r0, r1), H, W, slices, steps, lookup, tau, hard_edge)
    return total


@_gtao_sums_opaque.register_fake
def _(tex, d_c, nrm, noise, consts, effr, fr, sdp, thin, H, W, slices, steps, lookup, tau, rows, kc, soft_edge,
      period):
    return d_c.new_empty(d_c.shape[0], H, W)


def _noise_period(kind: str) -> int:
    """The rows after which :func:`gtao_noise` of ``kind`` repeats: its Hilbert table's size (64
    for ``"hilbert"``, 4 for ``"tile4"``), 1 for ``"none"`` (the CPU kernel's tables hold one
    period)."""
    return 1 if kind == "none" else len(_hilbert_table(kind))


def _kernel_usable(*tensors) -> bool:
    """True if the fused Numba kernel (:mod:`ssao_torch._gtao_numba`) may compute a graph-free
    forward of these tensors: nothing records a graph or a tangent (:func:`_no_graph`) and
    :func:`ssao_torch._gtao_numba.usable` (checked without importing Numba when it is switched
    off)."""
    from . import _numba

    if not _numba.switched_on() or not _no_graph(*tensors):
        return False
    if any(t.device.type != "cpu" for t in tensors):
        return False
    from . import _gtao_numba

    return _gtao_numba.usable(*tensors)


def _numba_sums(tex, d_c, nrm, noise, consts, effr, fr, sdp, thin, H, W, slices, steps, lookup, tau, soft_edge,
                period):
    """The opaque op's sums from the Numba kernel, or ``None`` where it may not run (called through
    :func:`_numba_sums_outside_dynamo`: inside a compiled function's frames
    :func:`ssao_torch._numba.in_compiled_region` would keep Numba off)."""
    from . import _numba

    if not _numba.switched_on() or any(t.device.type != "cpu" for t in (tex, d_c, nrm)):
        return None
    from . import _gtao_numba

    if not _gtao_numba.usable(tex, d_c, nrm, noise, consts, effr, fr, sdp, thin):
        return None
    return _gtao_numba.slice_sums(tex, d_c, nrm, noise, consts, effr, fr, sdp, thin, H, W, slices, steps, lookup, tau,
                                  soft_edge, period)


@functools.cache
def _numba_sums_outside_dynamo():
    """:func:`_numba_sums` outside dynamo's frame hook (``torch.compiler.disable``, wrapped on first use)."""
    return torch.compiler.disable(_numba_sums)


@functools.cache
def _compiled_chunk():
    """:func:`_chunk_sum` compiled on its own (``dynamic=True``: one graph for every block of rows),
    for :func:`_gtao_sums_opaque` with ``_COMPILED_CHUNK``; built on first use."""
    return torch.compile(_chunk_sum, fullgraph=True, dynamic=True, backend=_CHUNK_BACKEND)


def _finish(p: _Prepared, total, d_c, effr, covered, one, W: int, return_visibility: bool):
    """The slice sums ``total (B, 1, H, W)`` → the visibility, its power, floor and packing range."""
    B = total.shape[0]
    vis = (_fade(d_c, p.consts, effr, W) + total) / p.slices
    fvp = p.params["final_value_power"].view(B, 1, 1, 1)
    pos = vis > 0
    vis_p = torch.where(pos, torch.where(pos, vis, one).clamp_min(1e-30) ** fvp, (fvp == 0).to(vis.dtype).expand_as(vis))
    ao = vis_p.clamp(_MIN_VISIBILITY, _TERM_SCALE)
    ao = torch.where(covered, ao, one).to(p.out_dtype)
    if return_visibility:
        return ao, torch.where(covered, vis, one).to(p.out_dtype)
    return ao


def gtao(x, settings: GTAOSettings | None = None, normal=None, proj=None, *, mask=None, chunk=None,
         return_visibility: bool = False, validate: bool = True):
    """XeGTAO's main pass on a G-buffer (see the module docstring): ``(B, 1, H, W)`` visibility.

    Forms: ``gtao(gbuffer, settings)`` (a :class:`~ssao_torch.gbuffer.GBuffer`: its
    ``position.z``, normal, mask and ``camera.proj``) or ``gtao(position_or_depth, settings,
    normal, proj)`` with tensors.

    Args:
        x: a GBuffer, a ``(B, 3, H, W)`` view-space position (only ``−z`` is read: the pass
            reconstructs positions from depth, as XeGTAO does) or a ``(B, 1, H, W)`` linear depth
            ``−z`` (world units, ``> 0`` on covered pixels).
        settings: a :class:`GTAOSettings` (default ``GTAOSettings()``: XeGTAO's defaults, which
            assume metres; use :meth:`GTAOSettings.scaled` for other scales).
        normal: ``(B, 3, H, W)`` view-space normals (repo convention; normalised here).
        proj: ``(4, 4)``/``(1, 4, 4)``/``(B, 4, 4)`` OpenGL perspective (no skew).
        mask: ``(B, 1, H, W)`` bool coverage (default: the GBuffer's mask, else ``depth > 0``).
        chunk: slices per chunk (``None``: automatic: blocks of rows with every slice, about
            ``2^16`` sample points per slice of a block on the CPU, the samples one slice at a
            time).
        return_visibility: also return the visibility before the power and the floor.
        validate: ``True`` (default): check the input *values* (finite, positive depth and
            finite, non-zero normals on covered pixels, a perspective ``proj`` without skew, the
            tensor settings' ranges): device→host reads. ``False`` skips them (types and shapes
            are still checked; invalid values then give undefined results): under
            ``torch.compile`` the call then traces as one graph (``fullgraph=True``). Under
            ``torch.compile`` without a graph to record, the chunks run in one opaque op (an
            eager loop over them, :func:`_gtao_sums_opaque`); with a graph (gradients), whole
            views in one chunk, traced (the autograd path).

    Returns:
        ``(B, 1, H, W)`` XeGTAO's working term in ``[0.03, 1.5]`` (1 = unoccluded; background 1),
        the input's dtype. As in XeGTAO the raw term overshoots 1 on tilted normals (``cos n + n
        sin n`` for an open slice: "can overshoot 1 but will later average out", the HLSL's
        comment; it is stored as ``saturate(v / 1.5)``, ``XE_GTAO_OCCLUSION_TERM_SCALE``).

    Raises:
        TypeError / ValueError naming the argument: wrong types/shapes, non-finite or
        out-of-range settings, non-finite depth/normal on covered pixels, zero normals, a depth
        ``<= 0`` on a covered pixel, a non-perspective or skewed ``proj``.

    >>> import torch
    >>> from ssao_torch.conventions import perspective
    >>> P = perspective(torch.tensor([60.0]), 1.0, 0.1, 10.0)
    >>> d = torch.full((1, 1, 8, 8), 2.0); n = torch.zeros(1, 3, 8, 8); n[:, 2] = 1.0
    >>> ao = gtao(d, GTAOSettings(radius=0.3), n, P)
    >>> ao.shape, bool((ao > 0.9).all())                 # a wall facing the camera: unoccluded
    (torch.Size([1, 1, 8, 8]), True)
    """
    settings = GTAOSettings() if settings is None else settings
    if isinstance(return_visibility, torch.Tensor) or not isinstance(return_visibility, bool):
        raise TypeError(f"return_visibility: expected a bool, got {type(return_visibility).__name__}")
    return _gtao(settings, x, normal, proj, mask=mask, chunk=chunk, return_visibility=return_visibility,
                 validate=validate)


# ----------------------------------------------------------------------------------------------
# module
# ----------------------------------------------------------------------------------------------

class GTAO(nn.Module):
    """:func:`gtao` as a Module that only stores its :class:`GTAOSettings` (no parameters: learn
    settings by passing tensors in the settings, as :mod:`ssao_torch.fit` does).

    ``forward(x, normal=None, proj=None, *, mask=None)`` = ``gtao(x, self.settings, normal, proj,
    mask=mask, chunk=self.chunk, validate=self.validate)`` (``validate=False``: no value checks, no
    host sync — for training loops and ``torch.compile(fullgraph=True)``; see :func:`gtao`).

    >>> GTAO(GTAOSettings(quality="low")).settings.slice_count
    1
    """

    def __init__(self, settings: GTAOSettings | None = None, *, chunk: int | None = None, validate: bool = True):
        super().__init__()
        settings = GTAOSettings() if settings is None else settings
        if not isinstance(settings, GTAOSettings):
            raise TypeError(f"settings: expected a GTAOSettings, got {type(settings).__name__}")
        self.settings = settings
        self.chunk = chunk
        self.validate = check_bool(validate, "validate")

    def extra_repr(self) -> str:
        s = self.settings
        return f"slices={s.slice_count}, steps={s.steps_per_slice}, lookup={s.lookup!r}, tau={s.tau}"

    def forward(self, x, normal=None, proj=None, *, mask=None):
        return gtao(x, self.settings, normal, proj, mask=mask, chunk=self.chunk, validate=self.validate)


# ----------------------------------------------------------------------------------------------
# slow oracle: XeGTAO_MainPass written literally, one pixel at a time (float64 Python)
# ----------------------------------------------------------------------------------------------

def _l_fast_acos(in_x: float) -> float:
    x = abs(in_x)
    res = _FAST_K * x + _FAST_HALF_PI
    res *= math.sqrt(max(1.0 - x, 0.0))
    return res if in_x >= 0 else _FAST_PI - res


def _l_saturate(x: float) -> float:
    return min(max(x, 0.0), 1.0)


def _l_lerp(a: float, b: float, t: float) -> float:
    return a + t * (b - a)


def _l_len(a) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def _l_dot(a, b) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _l_sign(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


def _l_max_relaxed(vals, tau: float) -> float:
    if tau == 0.0:
        return max(vals)
    m = max(vals)
    w = [math.exp((v - m) / tau) for v in vals]
    return sum(wi * v for wi, v in zip(w, vals)) / sum(w)


def gtao_loop(x, settings: GTAOSettings | None = None, normal=None, proj=None, *, mask=None, chunk=None,
              return_visibility: bool = False, validate: bool = True):
    """:func:`gtao` as XeGTAO's ``XeGTAO_MainPass`` written out per pixel (slow; for tests).

    Same signature, forms and result as :func:`gtao` (``chunk`` ignored); float64 Python on the CPU, the
    result in the input's dtype and device. The body follows the HLSL line by line (names kept)
    with the deviations documented in the module docstring; meant for images of a few hundred
    pixels.
    """
    settings = GTAOSettings() if settings is None else settings
    p = _prepare(settings, x, normal, proj, mask, validate)
    B, _, H, W = p.depth.shape
    dev = p.depth.device
    dbl = lambda t: t.detach().to("cpu", torch.float64)
    effr_t = p.params["radius"] * p.params["radius_multiplier"]
    zbg = _background_depth(p.depth, p.covered, effr_t).reshape(-1).tolist()
    D, N, C, cov = dbl(p.depth).tolist(), dbl(p.normal).tolist(), dbl(p.consts).tolist(), p.covered.cpu().tolist()
    prm = {k: dbl(v).tolist() for k, v in p.params.items()}
    noise = dbl(p.noise).tolist()
    slice_count, steps_per_slice, tau = p.slices, p.steps, p.tau
    out = torch.ones(B, 1, H, W, dtype=torch.float64)
    vis_out = torch.ones(B, 1, H, W, dtype=torch.float64)
    pixel_size = (1.0 / W, 1.0 / H)

    for b in range(B):
        ndc_mul, ndc_add = (C[b][0], C[b][1]), (C[b][2], C[b][3])
        ndc_mul_x_pixel_size = (ndc_mul[0] * pixel_size[0], ndc_mul[1] * pixel_size[1])

        def depth_at(sx: float, sy: float) -> float:
            """``sourceViewspaceDepth.SampleLevel(clamp sampler, (sx, sy), 0)`` (point or bilinear)."""
            if settings.lookup == "nearest":
                tx = min(max(math.floor(sx * W), 0), W - 1)
                ty = min(max(math.floor(sy * H), 0), H - 1)
                return D[b][0][ty][tx] if cov[b][0][ty][tx] else zbg[b]
            fx = min(max(sx * W - 0.5, 0.0), W - 1.0)
            fy = min(max(sy * H - 0.5, 0.0), H - 1.0)
            x0, y0 = math.floor(fx), math.floor(fy)
            ax_, ay_ = fx - x0, fy - y0
            acc = 0.0
            for yy, wy in ((y0, 1.0 - ay_), (y0 + 1, ay_)):
                for xx, wx in ((x0, 1.0 - ax_), (x0 + 1, ax_)):
                    if 0 <= yy < H and 0 <= xx < W and wy * wx != 0.0:
                        acc += wy * wx * (D[b][0][yy][xx] if cov[b][0][yy][xx] else zbg[b])
            return acc

        def view_pos(sx: float, sy: float, z: float):
            """XeGTAO_ComputeViewspacePosition."""
            return ((ndc_mul[0] * sx + ndc_add[0]) * z, (ndc_mul[1] * sy + ndc_add[1]) * z, z)

        effect_radius = prm["radius"][b] * prm["radius_multiplier"][b]
        sample_distribution_power = prm["sample_distribution_power"][b]
        thin_occluder_compensation = prm["thin_occluder_compensation"][b]
        falloff_range = prm["falloff_range"][b] * effect_radius
        falloff_from = effect_radius * (1.0 - prm["falloff_range"][b])
        final_value_power = prm["final_value_power"][b]

        for i in range(H):
            for j in range(W):
                if not cov[b][0][i][j]:
                    continue
                normalized_screen_pos = ((j + 0.5) * pixel_size[0], (i + 0.5) * pixel_size[1])
                viewspace_z = D[b][0][i][j]
                nn_ = N[b][0][i][j], N[b][1][i][j], -N[b][2][i][j]          # repo → +Z-forward
                ln = _l_len(nn_)
                viewspace_normal = (nn_[0] / ln, nn_[1] / ln, nn_[2] / ln)
                viewspace_z *= _CENTER_Z_SCALE
                pix_center_pos = view_pos(normalized_screen_pos[0], normalized_screen_pos[1], viewspace_z)
                lc = _l_len(pix_center_pos)
                view_vec = (-pix_center_pos[0] / lc, -pix_center_pos[1] / lc, -pix_center_pos[2] / lc)

                visibility = 0.0
                noise_slice, noise_sample = noise[i][j]
                pixel_dir_rb_viewspace_size_at_center_z = (viewspace_z * ndc_mul_x_pixel_size[0],
                                                           viewspace_z * ndc_mul_x_pixel_size[1])
                screenspace_radius = effect_radius / pixel_dir_rb_viewspace_size_at_center_z[0]
                visibility += _l_saturate((10 - screenspace_radius) / 100) * 0.5
                min_s = _PIXEL_TOO_CLOSE / screenspace_radius

                for slice_ in range(slice_count):
                    slice_k = (slice_ + noise_slice) / slice_count
                    phi = slice_k * _PI
                    cos_phi, sin_phi = math.cos(phi), math.sin(phi)
                    omega = (cos_phi * screenspace_radius, -sin_phi * screenspace_radius)
                    direction_vec = (cos_phi, sin_phi, 0.0)
                    dvv = _l_dot(direction_vec, view_vec)
                    ortho_direction_vec = tuple(direction_vec[k] - dvv * view_vec[k] for k in range(3))
                    o, vv = ortho_direction_vec, view_vec
                    axis = (o[1] * vv[2] - o[2] * vv[1], o[2] * vv[0] - o[0] * vv[2], o[0] * vv[1] - o[1] * vv[0])
                    la = _l_len(axis)
                    axis_vec = (axis[0] / la, axis[1] / la, axis[2] / la)
                    nda = _l_dot(viewspace_normal, axis_vec)
                    projected_normal_vec = tuple(viewspace_normal[k] - axis_vec[k] * nda for k in range(3))
                    sign_norm = _l_sign(_l_dot(ortho_direction_vec, projected_normal_vec))
                    projected_normal_vec_length = _l_len(projected_normal_vec)
                    cos_norm = _l_saturate(_l_dot(projected_normal_vec, view_vec)
                                           / max(projected_normal_vec_length, _LEN_FLOOR))
                    n = sign_norm * _l_fast_acos(cos_norm)
                    low_horizon_cos0 = math.cos(n + _PI_HALF)
                    low_horizon_cos1 = math.cos(n - _PI_HALF)
                    cands0, cands1 = [low_horizon_cos0], [low_horizon_cos1]

                    for step in range(steps_per_slice):
                        step_base_noise = float(slice_ + step * steps_per_slice) * _R1
                        step_noise = noise_sample + step_base_noise
                        step_noise -= math.floor(step_noise)
                        s = (step + step_noise) / steps_per_slice
                        s = s ** sample_distribution_power
                        s += min_s
                        sample_offset = (s * omega[0], s * omega[1])
                        if settings.lookup == "nearest":
                            sample_offset = (round(sample_offset[0]), round(sample_offset[1]))   # half to even
                        sample_offset = (sample_offset[0] * pixel_size[0], sample_offset[1] * pixel_size[1])
                        sp0 = (normalized_screen_pos[0] + sample_offset[0], normalized_screen_pos[1] + sample_offset[1])
                        sp1 = (normalized_screen_pos[0] - sample_offset[0], normalized_screen_pos[1] - sample_offset[1])
                        if settings.lookup == "nearest":  # the exact texel of the offset (no float floor ties)
                            oi = round(sample_offset[1] * H)
                            oj = round(sample_offset[0] * W)
                            t0 = (min(max(i + oi, 0), H - 1), min(max(j + oj, 0), W - 1))
                            t1 = (min(max(i - oi, 0), H - 1), min(max(j - oj, 0), W - 1))
                            SZ0 = D[b][0][t0[0]][t0[1]] if cov[b][0][t0[0]][t0[1]] else zbg[b]
                            SZ1 = D[b][0][t1[0]][t1[1]] if cov[b][0][t1[0]][t1[1]] else zbg[b]
                        else:
                            SZ0, SZ1 = depth_at(*sp0), depth_at(*sp1)
                        sample_pos0 = view_pos(sp0[0], sp0[1], SZ0)
                        sample_pos1 = view_pos(sp1[0], sp1[1], SZ1)
                        sample_delta0 = tuple(sample_pos0[k] - pix_center_pos[k] for k in range(3))
                        sample_delta1 = tuple(sample_pos1[k] - pix_center_pos[k] for k in range(3))
                        sample_dist0, sample_dist1 = _l_len(sample_delta0), _l_len(sample_delta1)
                        sample_horizon_vec0 = tuple(c / sample_dist0 for c in sample_delta0)
                        sample_horizon_vec1 = tuple(c / sample_dist1 for c in sample_delta1)
                        falloff_base0 = _l_len((sample_delta0[0], sample_delta0[1],
                                                sample_delta0[2] * (1 + thin_occluder_compensation)))
                        falloff_base1 = _l_len((sample_delta1[0], sample_delta1[1],
                                                sample_delta1[2] * (1 + thin_occluder_compensation)))
                        if falloff_range > 0:
                            falloff_mul = -1.0 / falloff_range
                            falloff_add = falloff_from / falloff_range + 1.0
                            weight0 = _l_saturate(falloff_base0 * falloff_mul + falloff_add)
                            weight1 = _l_saturate(falloff_base1 * falloff_mul + falloff_add)
                        else:  # FalloffRange = 0: the hard edge (the limit of the ramp)
                            weight0 = 1.0 if falloff_base0 < effect_radius else 0.0
                            weight1 = 1.0 if falloff_base1 < effect_radius else 0.0
                        shc0 = _l_dot(sample_horizon_vec0, view_vec)
                        shc1 = _l_dot(sample_horizon_vec1, view_vec)
                        shc0 = _l_lerp(low_horizon_cos0, shc0, weight0)
                        shc1 = _l_lerp(low_horizon_cos1, shc1, weight1)
                        cands0.append(shc0)
                        cands1.append(shc1)

                    horizon_cos0 = _l_max_relaxed(cands0, tau)
                    horizon_cos1 = _l_max_relaxed(cands1, tau)
                    projected_normal_vec_length = _l_lerp(projected_normal_vec_length, 1, _PROJ_NORMAL_FUDGE)
                    h0 = -_l_fast_acos(horizon_cos1)
                    h1 = _l_fast_acos(horizon_cos0)
                    iarc0 = (cos_norm + 2 * h0 * math.sin(n) - math.cos(2 * h0 - n)) / 4
                    iarc1 = (cos_norm + 2 * h1 * math.sin(n) - math.cos(2 * h1 - n)) / 4
                    local_visibility = projected_normal_vec_length * (iarc0 + iarc1)
                    visibility += local_visibility

                visibility /= slice_count
                vis_out[b, 0, i, j] = visibility
                if visibility > 0:
                    visibility = max(visibility, 1e-30) ** final_value_power
                else:
                    visibility = 1.0 if final_value_power == 0 else 0.0
                visibility = max(_MIN_VISIBILITY, visibility)
                visibility = min(visibility, _TERM_SCALE)      # XeGTAO_OutputWorkingTerm's packing range
                out[b, 0, i, j] = visibility
    out = out.to(dev, p.out_dtype)
    if return_visibility:
        return out, vis_out.to(dev, p.out_dtype)
    return out
