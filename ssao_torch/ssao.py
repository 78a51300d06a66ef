"""Differentiable screen-space ambient occlusion (the LearnOpenGL / Crytek / Chapman shader).

Conventions (see :mod:`ssao_torch.conventions`): OpenGL view space (camera at the origin looking
down −Z, visible points have ``z < 0``), images ``(B, C, H, W)`` with row 0 at the top, ``proj`` the
column-vector OpenGL projection, shader ``uv = ndc.xy · 0.5 + 0.5`` with ``uv.y = 1`` at the top row.

Algorithm, for each covered pixel ``(i, j)`` with view-space position ``p``, normal ``n`` (normalised
here, as the shader does) and the ``S`` kernel offsets ``k`` (tangent space, units of ``radius``):

* ``r = noise[i % 4, j % 4]`` normalised; ``t = normalize(r − n (r·n))``, ``b = n × t``,
  ``TBN = [t, b, n]`` (columns); sample ``s = p + radius · TBN k``.
* ``c = proj (s, 1)``; ``uv = (c.xy / c.w) · 0.5 + 0.5``.
* ``z_s`` = the ``z`` of the G-buffer position (or ``−depth``) at ``uv``: ``lookup="nearest"`` is
  ``GL_NEAREST`` + ``CLAMP_TO_EDGE`` (texel ``(floor(uv.x·W), floor(uv.y·H))`` from the bottom,
  clamped), ``"bilinear"`` is ``grid_sample(..., padding_mode="border", align_corners=False)``.
* occluded ``= [z_s ≥ s.z + bias]``; range ``"none"`` = 1, ``"hard"`` = ``[|p.z − z_s| < radius]``,
  ``"smooth"`` = ``smoothstep(0, 1, radius / |p.z − z_s|)`` (1 at ``|p.z − z_s| = 0``).
* ``ao = (1 − Σ occluded · range / S) ^ power``, then ``1 − strength · (1 − ao)`` (strength 1:
  unchanged); background pixels get 1. 1 = unoccluded. With per-sample weights
  (``SSAOSettings.weights``, ``w ≥ 0``, not all zero): ``ao = (1 − Σ_k w_k occluded_k range_k /
  Σ_k w_k) ^ power`` (uniform weights: the same estimator; ``weights=None`` is evaluated without
  them, bit for bit the unweighted code). A shader applies them as a second constant array:
  ``occlusion += w[i] * (...)`` and ``1 − occlusion / Σw``.

Documented deviations from the literal GLSL (all are cases where GLSL yields NaN or garbage):

* **Background texels** never occlude. They are read as a constant depth ``z_bg`` far behind the
  scene: ``z_bg = −2^ceil(log2(d_max + (|k|_max + 100)·radius + |bias| + 1))`` with ``d_max``
  the largest covered depth of *that view* (a power of two, so it is locally constant in the inputs;
  per view, so a view's AO never depends on the other views in the batch; ``|k|_max`` is bounded
  by ``√3 · max |k|`` where its square overflows, and ``z_bg`` by ``−2^124`` in float32, so it is
  never ``−inf``).
  With ``"nearest"`` a background texel therefore fails both the depth test and the range check;
  with ``"bilinear"`` a sample whose footprint is partly on background reads a depth pulled toward
  ``z_bg``, so it occludes only while the background weight is below about 1 % (the same as a real
  depth buffer whose background lies far away), and it varies continuously.
* A zero-length noise vector or one parallel to ``n`` (``|r̂ − n(r̂·n)|² ≤ 1e-10``) uses the
  tangent ``normalize(a − n(a·n))`` with ``a = e_x`` if ``|n_x| < 0.9`` else ``e_y``.
* A sample at or behind the eye plane (``c.w < 1e-6``) is projected with ``c.w = 1e-6`` (it lands
  off-screen and is clamped to the border) instead of being mirrored by a negative ``w``.
* ``ao`` is computed as ``max(base, eps²) ^ power`` for ``base > 0`` (``eps`` the dtype's machine
  epsilon) and as ``0 ^ power`` (0, or 1 when ``power = 0``) for ``base <= 0``, so gradients stay
  finite at ``ao = 0`` and for ``power → 0``.

Differentiability: with ``tau > 0`` every hard step is replaced by a sigmoid whose temperature is
``tau · radius`` (``tau`` is **relative to the radius**, dimensionless): occluded
``= σ((z_s − s.z − bias) / (tau·radius))``, hard range ``= σ((radius − |p.z − z_s|) / (tau·radius))``.
``tau = 0`` evaluates the exact hard comparisons (float compares, the same as the shader) and the
relaxed values converge to them as ``tau → 0`` (except exactly on a tie, where σ gives ½).

Cost: the projection is folded into the frame (``c = P(p,1) + radius·(P·TBN)·k`` is linear in ``k``),
so each pixel keeps one ``4×4`` coefficient matrix (rows: grid x, grid y, w, biased view z) and a
chunk of ``C`` samples is four small GEMMs (eager) or a broadcast expression that inductor fuses
(under ``torch.compile``). Each view's pixels are processed in tiles and each tile's samples in
chunks (a step: about 2^18 sample points on the CPU, so its ~6 temporaries stay in cache; see
``_tile_pixels``); with gradients each view is an ``autograd.Function`` whose hand-derived backward
recomputes the steps (no per-sample tensor is kept between forward and backward), so memory is
``O(B·H·W)`` + one step in forward and backward. The backward
is itself differentiable (double backward works). When the position/depth that is looked up needs
no gradient (gradients to radius/bias/power, to the normals, to the kernel and the weights — the
fitting cases, the learned kernel included) the forward instead keeps each view's per-pixel
Jacobian (``18·s`` bytes per pixel) and, for the kernel / weights, its per-sample Jacobian (up to
``5·S·s`` bytes per pixel: d out / d the sample's clip x, y, w, biased z and its
``occluded · range``, kept while the batch's total is at most 1 GiB and a quarter of the memory
limit, else the chunks are recomputed as above); a plain backward is then one product per pixel
and an ``(S, N) @ (N, 4)`` product per view, no recomputation. Background pixels (masked at the
end) get a dummy coefficient (every sample at the screen centre, ``w = 1``), so no overflow of
their frame around the eye can reach a gradient (``0 · inf``). Inside ``torch.func`` transforms (``vmap``,
``jacrev``, ...) the plain autograd graph is used instead (memory ``O(B·H·W·S)``).
``grid_sample`` receives a step's samples as its batch (its CPU kernel parallelises over the batch);
with a gradient to the looked-up depth the lookup's backward takes them in thread-count batches of
rows (that many ``(1, 1, H, W)`` texture gradients per step, summed). The in-place paths compute their masks as float 0/1
and multiply (on the CPU a bool mask and ``torch.where`` cost several times a float op).

Host syncs: all value checks of a call are folded into one device→host read (``validate=True``,
the default); ``validate=False`` skips them (no sync). Under ``torch.compile`` the checks are
evaluated in the graph and that one read is an opaque op of it (``ssao_torch::value_checks``),
which raises the same errors: the call is one graph either way (``fullgraph=True`` captures it
with the checks on too; the generated kernel and noise are opaque ops drawn at run time and
cached, so changes of ``seed`` / ``samples`` need no new trace-time constant).

Entry point: :func:`ssao` in two forms, both running the same implementation — ``ssao(gbuffer,
settings)`` (a :class:`~ssao_torch.gbuffer.GBuffer` and an
:class:`~ssao_torch.settings.SSAOSettings`) and the keyword convenience ``ssao(position, normal,
proj, radius=..., samples=..., ...)``, which builds the settings object. :class:`SSAO` (the Module)
holds a settings object and learnable radius/bias/power; :func:`ssao_loop` is the slow
per-pixel oracle of the same semantics. The per-chunk kernel (projection, lookup, its two
backwards) lives in :mod:`ssao_torch._ssao_chunk`.
"""
from __future__ import annotations

import functools
import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ._checks import (_proj_status, as_batch_param, check_alloc, check_alloc_traced, check_bool, check_finite,
                      check_mask, check_perspective, check_positive, check_proj, check_same_device_dtype,
                      check_shape, compute_dtype, traced_error_path, value_checks_traced)
from ._math import inv_softplus
from ._ssao_chunk import _W_EPS, Product, _compiling, _in_functorch, _num_threads, occlusion_sums
from .conventions import pixel_centers_ndc
from .kernel import _check_seed, hemisphere_kernel, make_kernel, noise_tile, sphere_kernel
from .settings import LOOKUPS, RANGE_CHECKS, SSAOSettings

__all__ = [
    "ssao",
    "SSAO",
    "SSAOSettings",
    "position_from_depth",
    "hemisphere_kernel",
    "sphere_kernel",
    "noise_tile",
    "RANGE_CHECKS",
    "LOOKUPS",
]

#: the range of _tbn's power-of-two scaling exponent per compute dtype (float32 / float64; half
#: inputs are computed in float32): 2^e stays a normal number (a subnormal scale would flush to 0
#: with flush-denormal on), so the largest component lands in [1, 4)
_EXP2_RANGE = {torch.float32: (-126.0, 127.0), torch.float64: (-1022.0, 1023.0)}
_GS_EPS2 = 1e-10       # Gram–Schmidt: squared tangent length below which the fallback tangent is used
_BG_MARGIN = 100.0     # background depth margin, in radii
# sample points (chunk · tile pixels) per step of the chunk loop. On the CPU a step's ~6 live (chunk,
# tile) buffers then stay in the core's L2/L3 cache instead of streaming through memory for each of the
# ~20 elementwise passes (measured: the eager forward at 512², S = 32 takes 0.60× the time of the
# previous whole-image chunks, README "Benchmarks"); on other devices a step is large enough to fill
# the device.
_DEFAULT_POINTS_CPU = 2 ** 18
_DEFAULT_POINTS_OTHER = 2 ** 24
# whole-view chunks (under torch.compile with a graph, where tiles are not used): about this many
# sample points per chunk on the CPU (below glibc's mmap threshold, recycled buffers), and at least
# the thread count of samples (grid_sample parallelises over its batch)
_WHOLE_VIEW_POINTS_CPU = 2 ** 20

#: the keywords of :func:`ssao` that are settings (``seed`` is ``SSAOSettings.kernel_seed``)
_SETTING_KEYWORDS = ("radius", "bias", "power", "strength", "samples", "kernel", "noise", "seed", "kernel_shape",
                     "range_check", "lookup", "tau")


# ----------------------------------------------------------------------------------------------
# the two call forms → (settings, tensors)
# ----------------------------------------------------------------------------------------------

def _settings_from_keywords(given: dict) -> SSAOSettings:
    """The keyword form's settings: :class:`SSAOSettings` defaults, overridden by the keywords given."""
    if "seed" in given:
        given["kernel_seed"] = _check_seed(given.pop("seed"))     # named "seed", as the keyword
    if given.get("kernel") is not None:
        given.pop("samples", None)                                 # an explicit kernel: samples unread
    return SSAOSettings(**given)


def _resolve_settings(settings, keywords: dict) -> SSAOSettings:
    """``settings`` (an :class:`SSAOSettings`) or one built from the setting ``keywords`` that are
    not ``None``; both at once is a ``TypeError``."""
    given = {k: v for k, v in keywords.items() if v is not None}
    if settings is None:
        return _settings_from_keywords(given)
    if not isinstance(settings, SSAOSettings):
        raise TypeError(f"settings: expected an SSAOSettings, got {type(settings).__name__}")
    if given:
        raise TypeError(f"settings: got an SSAOSettings and the setting keyword(s) {', '.join(given)}; pass one "
                        f"or the other (settings.replace(...) derives a variant)")
    return settings


def _resolve_call(x, normal, proj, settings, keywords: dict, mask):
    """Both forms of :func:`ssao` → ``(settings, position, normal, proj, mask)``."""
    from .gbuffer import GBuffer, unpack_gbuffer

    if isinstance(normal, SSAOSettings):
        if settings is not None:
            raise TypeError("settings: given twice (as the second argument and as settings=)")
        if not isinstance(x, GBuffer):
            raise TypeError("normal: expected a tensor (the form ssao(position, normal, proj, ...)), got an "
                            "SSAOSettings; its form is ssao(gbuffer, settings) or settings=")
        settings, normal = normal, None
    settings = _resolve_settings(settings, keywords)
    if isinstance(x, GBuffer):
        return (settings, *unpack_gbuffer(x, normal, proj, mask))
    return settings, x, normal, proj, mask


# ----------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------

def _wrapped(t: torch.Tensor) -> bool:
    """True for a tensor wrapped by a ``torch.func`` transform (its values cannot be inspected)."""
    return not _compiling() and bool(torch._C._functorch.is_functorch_wrapped_tensor(t))


def _generated_kernel(samples: int, seed: int, shape: str, dtype, device, pattern: str = "random") -> torch.Tensor:
    """:func:`~ssao_torch.kernel.make_kernel`; under ``torch.compile`` one opaque op of the graph
    (:func:`_kernel_op`: a ``torch.Generator`` cannot be traced, and drawing it eagerly would be a
    graph break). Drawn at run time (cached: a copy per call), so a change of
    ``samples`` / ``seed`` that dynamo makes symbolic (automatic dynamic) needs no recompile and
    works under ``fullgraph=True`` (a graph constant made while tracing cannot take a symbolic
    seed, and one live across a graph break trips a dynamo bug, torch 2.13: "not in co_names")."""
    if _compiling():
        return _kernel_op(samples, seed, shape, pattern, dtype, device)
    return make_kernel(samples, seed, shape, dtype=dtype, device=device, pattern=pattern)


def _generated_noise(seed: int, dtype, device) -> torch.Tensor:
    """:func:`~ssao_torch.kernel.noise_tile`; under ``torch.compile`` one opaque op
    (:func:`_noise_op`), as :func:`_generated_kernel`."""
    if _compiling():
        return _noise_op(seed, dtype, device)
    return noise_tile(seed, dtype=dtype, device=device)


@torch.library.custom_op("ssao_torch::generated_kernel", mutates_args=())
def _kernel_op(samples: int, seed: int, shape: str, pattern: str, dtype: torch.dtype,
               device: torch.device) -> torch.Tensor:
    """:func:`~ssao_torch.kernel.make_kernel` as an op of a compiled graph (``(samples, 3)``; a
    copy of the cached draw: the compiled code may reuse an output's buffer)."""
    return _cached_kernel(samples, seed, shape, pattern, dtype, device).clone()


@_kernel_op.register_fake
def _(samples, seed, shape, pattern, dtype, device):
    return torch.empty(samples, 3, dtype=dtype, device=device)


@torch.library.custom_op("ssao_torch::generated_noise", mutates_args=())
def _noise_op(seed: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """:func:`~ssao_torch.kernel.noise_tile` as an op of a compiled graph (``(4, 4, 3)``, a copy)."""
    return _cached_noise(seed, dtype, device).clone()


@_noise_op.register_fake
def _(seed, dtype, device):
    return torch.empty(4, 4, 3, dtype=dtype, device=device)


@functools.lru_cache(maxsize=8)
def _cached_kernel(samples, seed, shape, pattern, dtype, device) -> torch.Tensor:
    """The last few kernels of the ops above (a draw costs ~0.1 ms per call, a copy ~5 µs)."""
    return make_kernel(samples, seed, shape, dtype=dtype, device=device, pattern=pattern)


@functools.lru_cache(maxsize=8)
def _cached_noise(seed, dtype, device) -> torch.Tensor:
    return noise_tile(seed, dtype=dtype, device=device)


def _on_cpu(device=None) -> bool:
    return device is None or torch.device(device).type == "cpu"


def _points_per_step(device=None) -> int:
    return _DEFAULT_POINTS_CPU if _on_cpu(device) else _DEFAULT_POINTS_OTHER


def _whole_views(*tensors) -> bool:
    """True under ``torch.compile`` with a graph to record: the chunk loop then runs over whole
    views (a traced loop over tiles would multiply the compile time), in chunks of samples."""
    return _compiling() and torch.is_grad_enabled() and any(
        isinstance(t, torch.Tensor) and t.requires_grad for t in tensors)


def _check_chunk(chunk, samples: int, n_pixels: int, device=None, whole: bool = False) -> int:
    """The samples per chunk: ``chunk`` checked, or (``None``) all of them (the pixels are tiled,
    :func:`_tile_pixels`) unless that exceeds a step's point budget; for whole views (``whole``,
    :func:`_whole_views`) about :data:`_WHOLE_VIEW_POINTS_CPU` / ``H·W`` on the CPU (at least the
    thread count), :data:`_DEFAULT_POINTS_OTHER` / ``H·W`` elsewhere."""
    if chunk is None:
        if not whole:
            return max(1, min(samples, _points_per_step(device)))
        if not _on_cpu(device):
            return max(1, min(samples, _DEFAULT_POINTS_OTHER // n_pixels))
        return max(1, min(samples, max(_num_threads(), _WHOLE_VIEW_POINTS_CPU // n_pixels)))
    if isinstance(chunk, bool) or not isinstance(chunk, int):
        raise TypeError(f"chunk: expected an int >= 1 or None, got {type(chunk).__name__}")
    if chunk < 1:
        raise ValueError(f"chunk: expected an int >= 1 or None, got {chunk}")
    return min(chunk, samples)


def _tile_pixels(chunk: int, n_pixels: int, device=None, tex_grad: bool = False, whole: bool = False,
                 tex_pixels: int | None = None) -> int:
    """Pixels per tile of the chunk loop: a step (``chunk`` samples × this many pixels) takes about
    :data:`_DEFAULT_POINTS_CPU` sample points on the CPU (:data:`_DEFAULT_POINTS_OTHER` elsewhere),
    at least one pixel and at most the view (``whole``: the view). With a gradient to the looked-up
    depth (``tex_grad``: positions or depth) a step covers at least ``tex_pixels`` (the texture's
    ``H·W``; default ``n_pixels``) sample points: each step's texture gradient is a whole
    ``(1, 1, H, W)`` image, so it then costs at most as much as the step itself (a fixed small step
    would make the backward quadratic in the image size)."""
    if whole:
        return n_pixels
    t = _points_per_step(device) // chunk
    if tex_grad:
        t = max(t, -(-(n_pixels if tex_pixels is None else tex_pixels) // chunk))
    return max(1, min(n_pixels, t))


class _Prepared(NamedTuple):
    """What :func:`_prepare` returns: validated tensors in the compute dtype."""

    position: torch.Tensor             # (B, 3, H, W)
    normal: torch.Tensor               # (B, 3, H, W)
    proj: torch.Tensor                 # (B, 4, 4)
    radius: torch.Tensor               # (B,)
    bias: torch.Tensor                 # (B,)
    power: torch.Tensor                # (B,)
    strength: torch.Tensor | None      # (B,), or None for the float 1 (no-op: not even evaluated)
    kernel: torch.Tensor               # (S, 3)
    weights: torch.Tensor | None       # (S,) per-sample weights, or None (uniform: the plain sum)
    noise: torch.Tensor                # (4, 4, 3)
    covered: torch.Tensor              # (B, 1, H, W) bool
    depth: torch.Tensor | None         # (B, 1, H, W)
    range_check: str
    lookup: str
    tau: float
    pixels: torch.Tensor | None = None  # (B, M) int64 row-major pixel indices, or None (every pixel)
    # under torch.compile with validate=True: the 0-d one of the traced value checks
    # (_check_values_traced), multiplied into the outputs by _finish; else None
    checked: torch.Tensor | None = None


def _check_pixels(pixels, B: int, H: int, W: int, like: torch.Tensor) -> torch.Tensor | None:
    """``pixels`` of :func:`ssao`: ``None``, or a ``(B, M)`` integer tensor on ``like``'s device →
    int64 (metadata only: the index range is a value check, :func:`_value_flags`)."""
    if pixels is None:
        return None
    if not isinstance(pixels, torch.Tensor):
        raise TypeError(f"pixels: expected a (B, M) integer tensor of row-major pixel indices or None, got "
                        f"{type(pixels).__name__}")
    if pixels.dtype.is_floating_point or pixels.dtype.is_complex or pixels.dtype == torch.bool:
        raise TypeError(f"pixels: expected an integer dtype (row-major pixel indices y * W + x), got {pixels.dtype}")
    if pixels.dim() != 2 or pixels.shape[0] != B or pixels.shape[1] < 1:
        raise ValueError(f"pixels: expected shape (B, M) = ({B}, M >= 1), got {tuple(pixels.shape)}")
    if pixels.device != like.device:
        raise ValueError(f"pixels: expected device {like.device} (as position), got {pixels.device}")
    return pixels.long()


def _prepare(settings: SSAOSettings, position, normal, proj, mask=None, depth=None, chunk=False,
             validate: bool = True, pixels=None) -> _Prepared:
    """Validate the tensors (the settings object validated its own fields; tensor-valued
    radius/bias/power/strength get their value checks here) and normalise them (see :func:`ssao`).

    The returned float tensors are in the compute dtype (:func:`~ssao_torch._checks.compute_dtype`:
    float32 for half inputs; the casts are differentiable, so gradients reach the half inputs).
    Unless ``chunk`` is ``False`` the memory estimate (:func:`_ssao_bytes`, for that ``chunk``
    argument of :func:`ssao`) is checked right after the shapes, before any value check reads
    (or materialises) the images.

    Types, shapes, devices and dtypes are always checked (host-side metadata, no sync). The value
    checks (finite inputs on covered pixels, non-zero normals, a non-singular perspective, radius
    > 0, power/strength >= 0, finite kernel/noise/weights) cost **one** host sync together
    (:func:`_check_values`; under ``torch.compile`` :func:`_check_values_traced`, the same read as
    one op of the graph, no graph break); ``validate=False`` skips them (no device→host sync at all)."""
    s = settings
    dims = check_shape(position, "position", ("B", 3, "H", "W"), floating=True)
    B, H, W = dims["B"], dims["H"], dims["W"]
    if min(B, H, W) < 1:
        raise ValueError(f"position: expected B, H, W >= 1, got shape {tuple(position.shape)}")
    check_shape(normal, "normal", (B, 3, H, W), floating=True)
    check_same_device_dtype(position, "position", normal=normal)
    pixels = _check_pixels(pixels, B, H, W, position)

    if depth is not None:
        check_shape(depth, "depth", (B, 1, H, W), floating=True)
        check_same_device_dtype(position, "position", depth=depth)
    if chunk is not False:
        S = s.samples
        tens = [t for t in (s.radius, s.bias, s.power, s.strength) if isinstance(t, torch.Tensor)]
        n_points = H * W if pixels is None else pixels.shape[1]
        C = _check_chunk(chunk, S, n_points, position.device,
                         _whole_views(position, normal, proj, s.kernel, s.weights, depth, *tens))
        nbytes = _ssao_bytes(position, normal, proj, tens, s.kernel, depth, s.lookup, C, S, n_points)
        if _compiling():  # the sizes may be symbolic (dynamo's automatic dynamic): not formatted
            check_alloc_traced(nbytes, "position/samples/chunk (views, pixels, samples, chunk)", str(position.device))
        else:
            check_alloc(nbytes, f"position/samples/chunk ({B} view(s) of {W} x {H} pixels, {S} samples, chunk {C})",
                        device=position.device)
    proj = _check_proj_shape(proj, B, position)
    covered = position[:, 2:3] < 0 if mask is None else check_mask(mask, (B, H, W), position)
    cdt = compute_dtype(position.dtype)
    if cdt != position.dtype:
        position, normal, proj = position.to(cdt), normal.to(cdt), proj.to(cdt)
        depth = None if depth is None else depth.to(cdt)
    radius = as_batch_param(s.radius, "radius", B, like=position)
    bias = as_batch_param(s.bias, "bias", B, like=position)
    power = as_batch_param(s.power, "power", B, like=position)
    strength = None
    if isinstance(s.strength, torch.Tensor) or s.strength != 1.0:
        strength = as_batch_param(s.strength, "strength", B, like=position)
    if s.kernel is None:
        kernel = _generated_kernel(s.samples, s.kernel_seed, s.kernel_shape, position.dtype, position.device,
                                   s.kernel_pattern)
    else:
        if s.kernel.device != position.device:
            raise ValueError(f"kernel: expected device {position.device} (as position), got {s.kernel.device}")
        kernel = s.kernel.to(position.dtype)
    weights = _check_weights(s.weights, kernel.shape[0], position)
    if s.noise is None:
        noise = _generated_noise(s.kernel_seed, position.dtype, position.device)
    else:
        if s.noise.device != position.device:
            raise ValueError(f"noise: expected device {position.device} (as position), got {s.noise.device}")
        noise = s.noise.to(position.dtype)
    prep = _Prepared(position, normal, proj, radius, bias, power, strength, kernel, weights, noise, covered, depth,
                     s.range_check, s.lookup, s.tau, pixels)
    if validate and _compiling():
        prep = prep._replace(checked=_check_values_traced(prep, mask, explicit_kernel=s.kernel is not None,
                                                          explicit_noise=s.noise is not None))
    elif validate:
        _check_values(prep, explicit_kernel=s.kernel is not None, explicit_noise=s.noise is not None)
    return prep


def _check_proj_shape(proj, B: int, like: torch.Tensor) -> torch.Tensor:
    """``proj``'s type, shape, device and dtype (:func:`~ssao_torch._checks.check_proj` without its
    value checks, which :func:`_check_values` folds into its one host sync) → ``(B, 4, 4)``."""
    if not isinstance(proj, torch.Tensor):
        raise TypeError(f"proj: expected a torch.Tensor of shape (4, 4) or ({B}, 4, 4), got {type(proj).__name__}")
    if proj.dim() == 2:
        check_shape(proj, "proj", (4, 4), floating=True)
        proj = proj[None]
    elif proj.dim() == 3 and proj.shape[0] in (1, B) and proj.shape[1:] == (4, 4):
        check_shape(proj, "proj", (None, 4, 4), floating=True)
    else:
        raise ValueError(f"proj: expected shape (4, 4), (1, 4, 4) or ({B}, 4, 4), got {tuple(proj.shape)}")
    check_same_device_dtype(like, "the image tensors", proj=proj)
    return proj.expand(B, 4, 4)


def _value_flags(p: _Prepared, explicit_kernel: bool, explicit_noise: bool) -> list:
    """0-d bool tensors, one per value rule of :func:`ssao`'s inputs (``True`` = violated), computed
    on the device without a host sync. Parameters wrapped by ``torch.func`` are skipped (their
    values cannot be inspected)."""
    finite, persp, nonsing, _ = _proj_status(p.proj)
    flags = [~(finite & persp & nonsing).all()]
    cov = p.covered
    # NaN/inf on covered pixels: x · 0 is 0 for a finite x and NaN otherwise, so the masked sum of
    # those products is NaN exactly when a covered entry is not finite (two passes instead of
    # isfinite's four). Normals: a non-finite one fails the length rule too (NaN/inf length), as
    # does a zero one (a half normal whose squared length underflows is fine in float32).
    for t in (p.position,) + (() if p.depth is None else (p.depth,)):
        z = t.detach().mul(0.0).sum(1, keepdim=True)
        flags.append(torch.isnan(torch.where(cov, z, 0.0).sum()))
    nd = p.normal.detach()
    nlen2 = _channel_dot(nd, nd)
    flags.append((cov & ~((nlen2 > 0) & (nlen2 < math.inf))).any())
    for t, allow_zero in ((p.radius, False), (p.bias, None), (p.power, True), (p.strength, True)):
        if t is None or _wrapped(t):
            continue
        t = t.detach()
        bad = ~torch.isfinite(t)
        if allow_zero is not None:
            bad = bad | ((t < 0) if allow_zero else (t <= 0))
        flags.append(bad.any())
    if explicit_kernel and not _wrapped(p.kernel):
        flags.append((~torch.isfinite(p.kernel.detach())).any())
    if p.weights is not None and not _wrapped(p.weights):
        w = p.weights.detach()
        flags.append((~torch.isfinite(w) | (w < 0)).any() | ~(w > 0).any())
    if explicit_noise and not _wrapped(p.noise):
        flags.append((~torch.isfinite(p.noise.detach())).any())
    if p.pixels is not None:
        flags.append(_bad_pixels(p.pixels, p.position).any())
    return flags


def _bad_pixels(pixels: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
    """``(B, M)`` bool: entries of ``pixels`` outside ``[0, H·W)``."""
    n = position.shape[2] * position.shape[3]
    return (pixels < 0) | (pixels >= n)


def _check_values(p: _Prepared, *, explicit_kernel: bool, explicit_noise: bool) -> None:
    """Every value check of :func:`ssao` with **one** host sync: the rules are evaluated on the
    device (:func:`_value_flags`) and read back together; only when one is violated do the
    individual checks run again (more syncs, on the error path only) to raise the first error in
    the documented order (proj, position, normal, depth, zero normals, radius, bias, power,
    strength, kernel, weights, noise, pixels)."""
    flags = _value_flags(p, explicit_kernel, explicit_noise)
    if not bool(torch.stack(flags).any()):       # the one host sync of a valid call
        return
    _raise_value_error(p, explicit_kernel=explicit_kernel, explicit_noise=explicit_noise)


def _check_values_traced(p: _Prepared, mask, *, explicit_kernel: bool, explicit_noise: bool) -> torch.Tensor:
    """:func:`_check_values` under ``torch.compile``: the rules are evaluated in the graph
    (:func:`_value_flags`) and read by one opaque op (:func:`~ssao_torch._checks.value_checks_traced`,
    the same single host read), so the call stays one graph (``fullgraph=True`` works with the
    checks on). On a violation that op raises the same error as the eager checks
    (:func:`_raise_value_error`, registered under this module's name). Returns the op's 0-d one, which
    :func:`_finish` multiplies into the outputs. ``mask``: the caller's mask or ``None`` (the
    coverage is rebuilt on the error path only, so the graph need not materialise it for the op)."""
    bad = torch.stack(_value_flags(p, explicit_kernel, explicit_noise)).any()
    tensors = [p.position, p.normal, p.proj, p.radius, p.bias, p.power, p.strength,
               p.kernel if explicit_kernel else None, p.weights, p.noise if explicit_noise else None, mask, p.depth,
               p.pixels]
    return value_checks_traced(bad, tensors, __name__, dtype=p.position.dtype)


@traced_error_path(__name__)
def _raise_value_error_traced(tensors: list) -> None:
    """The error path of :func:`_check_values_traced` (run eagerly by its op, on the detached
    tensors of the call): the :class:`_Prepared` rebuilt (the kernel / noise only when explicit;
    the range check, lookup and tau, which no check reads, as placeholders), then
    :func:`_raise_value_error`."""
    position, normal, proj, radius, bias, power, strength, kernel, weights, noise, mask, depth, pixels = tensors
    covered = position[:, 2:3] < 0 if mask is None else mask
    p = _Prepared(position, normal, proj, radius, bias, power, strength, kernel, weights, noise, covered, depth,
                  "smooth", "bilinear", 0.0, pixels)
    _raise_value_error(p, explicit_kernel=kernel is not None, explicit_noise=noise is not None)


def _raise_value_error(p: _Prepared, *, explicit_kernel: bool, explicit_noise: bool) -> None:
    """The error path of the folded value checks (one of the rules was violated): the individual
    checks in the documented order, the first failing one raises (more host syncs, on the error
    path only; returns if none fails)."""
    check_perspective(p.proj, "proj")
    cov = p.covered
    check_finite(p.position, "position", where=cov)
    check_finite(p.normal, "normal", where=cov)
    if p.depth is not None:
        check_finite(p.depth, "depth", where=cov)
    nd = p.normal.detach()
    nlen2 = _channel_dot(nd, nd)
    bad_n = cov & ~((nlen2 > 0) & (nlen2 < math.inf))
    if bool(bad_n.any()):
        raise ValueError(f"normal: expected non-zero normals of finite length on covered pixels, got "
                         f"{int(bad_n.sum())} zero-length (or overflowing)")
    if not _wrapped(p.radius):
        check_positive(p.radius, "radius")
    if not _wrapped(p.bias):
        check_finite(p.bias, "bias")
    if not _wrapped(p.power):
        check_positive(p.power, "power", allow_zero=True)
    if p.strength is not None and not _wrapped(p.strength):
        check_positive(p.strength, "strength", allow_zero=True)
    if explicit_kernel and not _wrapped(p.kernel):
        check_finite(p.kernel, "kernel")
    if p.weights is not None and not _wrapped(p.weights):
        _check_weight_values(p.weights)
    if explicit_noise and not _wrapped(p.noise):
        check_finite(p.noise, "noise")
    if p.pixels is not None:
        bad = _bad_pixels(p.pixels, p.position)
        if bool(bad.any()):
            H, W = p.position.shape[2:]
            raise ValueError(f"pixels: expected row-major pixel indices in [0, H * W) = [0, {H * W}) "
                             f"({W} x {H} pixels), got {int(bad.sum())} outside, e.g. {int(p.pixels[bad][0])}")


def _check_weights(weights, S: int, position) -> torch.Tensor | None:
    """Per-sample kernel weights: ``None`` or a real floating ``(S,)`` tensor on ``position``'s
    device (type, shape and device; the values — finite, ``>= 0``, not all zero — are checked by
    :func:`_check_values`); returned in ``position``'s (compute) dtype."""
    if weights is None:
        return None
    if not isinstance(weights, torch.Tensor):
        raise TypeError(f"weights: expected a tensor of shape ({S},) or None, got {type(weights).__name__}")
    if not weights.is_floating_point():
        raise TypeError(f"weights: expected a floating tensor, got dtype {weights.dtype}")
    if tuple(weights.shape) != (S,):
        raise ValueError(f"weights: expected shape ({S},) (one weight per kernel sample, S = {S}), got shape "
                         f"{tuple(weights.shape)}")
    if weights.device != position.device:
        raise ValueError(f"weights: expected device {position.device} (as position), got {weights.device}")
    return weights.to(position.dtype)


def _check_weight_values(weights: torch.Tensor) -> None:
    """``weights``' values: finite, ``>= 0`` and not all zero (host syncs: the error path of
    :func:`_check_values`, and the Module's constructor)."""
    check_finite(weights, "weights")
    wd = weights.detach()
    if bool((wd < 0).any()):
        raise ValueError(f"weights: expected values >= 0, got {int((wd < 0).sum())} negative")
    if not bool((wd > 0).any()):
        raise ValueError("weights: expected at least one weight > 0, got all zero")


def _ssao_bytes(position, normal, proj, params, kernel, depth, lookup: str, chunk: int, samples: int,
                n_points: int | None = None) -> int:
    """Estimated peak bytes of :func:`ssao` (inputs excluded), ``s`` = bytes of the compute dtype:

    * per pixel of the ``B·H·W`` batch: ``20·s`` without a graph (frame, coefficients, lookup
      texture, outputs); with one ``115·s`` (bilinear) or ``40·s`` (nearest): what autograd keeps;
    * per sample point of one step (``chunk`` samples × a tile of :func:`_tile_pixels` pixels, one
      view at a time): ``14·s`` without a graph,
      ``22·s`` with one (the recomputation in backward), plus 8 bytes of texel indices (nearest).

    Measured with whole-view chunks (float32, 1 thread, 1024², ``chunk`` 1 and 16): 66 + 49·chunk
    B/pixel bilinear and 52 + 39·chunk nearest without a graph; 448 + 66·chunk and 147 + 66·chunk
    with one (the tiled loop: 1024², S = 64, fwd+bwd with position gradients peaked at a median
    0.43 GiB above the inputs over 5 processes, range 0.38–0.63, against an estimate of 0.54). Inside
    ``torch.func`` transforms it assumes the whole kernel is one chunk (the plain-graph fallback;
    conservative for the forward-mode path, which runs one chunk at a time). Not counted: the
    per-sample Jacobian kept for kernel / weights gradients (``_ssao_chunk._SampleJacobian``, up to
    ``5·S·s`` bytes per pixel), which is kept only within its own budget (1 GiB and a quarter of
    the limit; else the chunks are recomputed in backward). ``n_points``: the pixels evaluated per
    view (default ``H·W``; ``pixels=`` of :func:`ssao`: its ``M``, the per-pixel terms still whole
    images)."""
    B, _, H, W = position.shape
    n_points = H * W if n_points is None else n_points
    s = compute_dtype(position.dtype).itemsize
    grad = torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad
                                           for t in (position, normal, proj, kernel, depth, *params))
    if _in_functorch():
        chunk, grad = samples, True
    base = (115 if lookup == "bilinear" else 40) if grad else 20
    per_sample = (22 if grad else 14) * s + (8 if lookup == "nearest" else 0)
    tex_grad = grad and any(isinstance(t, torch.Tensor) and t.requires_grad for t in (position, depth))
    tile = n_points if _in_functorch() else _tile_pixels(chunk, n_points, position.device, tex_grad,
                                                         _compiling() and grad, H * W)
    return B * H * W * base * s + chunk * tile * per_sample + samples * 64  # + the kernel and its (1, k) rows


# ----------------------------------------------------------------------------------------------
# shared pieces (used by the fast path and the reference loop)
# ----------------------------------------------------------------------------------------------

def _background_z(position, tex_z, covered, radius, bias, kernel) -> torch.Tensor:
    """The constant view z that each view's background texels read as: ``(B, 1, 1, 1)``, detached,
    negative powers of two. Per view, so a view's result never depends on the rest of the batch."""
    B = position.shape[0]
    zero = position.new_zeros(())
    d_pos = torch.where(covered, -position[:, 2:3].detach(), zero).amax(dim=(1, 2, 3))
    d_tex = torch.where(covered, -tex_z.detach(), zero).amax(dim=(1, 2, 3))
    kd = kernel.detach()
    kmax = kd.norm(dim=1).amax()
    # a finite kernel whose squared norm overflows (offsets ~1e20 in float32): the bound √3 · max |k|
    kmax = torch.where(torch.isfinite(kmax), kmax, kd.abs().amax() * math.sqrt(3.0))
    margin = (kmax + _BG_MARGIN) * radius.detach().reshape(-1).expand(B) + bias.detach().abs().reshape(-1).expand(B)
    v = torch.maximum(d_pos, d_tex).clamp_min(0) + margin + 1.0
    # never −inf (a background texel of −inf makes NaN in bilinear weights and in every derivative):
    # at most 2^(max exponent − 4), 2^124 in float32
    top = float(math.floor(math.log2(torch.finfo(v.dtype).max)) - 3)
    return -torch.exp2(torch.ceil(torch.log2(v)).clamp_max(top)).reshape(B, 1, 1, 1)


def _channel_dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Channel (dim 1) dot product of ``(B, 3, H, W)`` tensors → ``(B, 1, H, W)`` (faster than a dim-1 reduction)."""
    return a[:, 0:1] * b[:, 0:1] + a[:, 1:2] * b[:, 1:2] + a[:, 2:3] * b[:, 2:3]


def _noise_image(noise: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """``(4, 4, 3)`` tile → ``(1, 3, H, W)`` with pixel (i, j) = ``noise[i % 4, j % 4]`` (the tile
    repeated and cropped: a copy, no gather)."""
    return noise.permute(2, 0, 1).repeat(1, -(-H // 4), -(-W // 4))[:, :H, :W][None]


def _unit_noise(noise: torch.Tensor) -> torch.Tensor:
    """The ``(4, 4, 3)`` noise tile with each vector normalised (a zero vector stays zero): the
    pixels' Gram–Schmidt seeds of :func:`_tbn`."""
    q0, q1, q2 = noise.unbind(-1)                                                    # (4, 4) each
    r2 = q0 * q0 + q1 * q1 + q2 * q2
    return noise / torch.sqrt(torch.where(r2 > 0, r2, torch.ones_like(r2)))[..., None]


def _tbn(normal: torch.Tensor, covered: torch.Tensor, noise: torch.Tensor):
    """Per-pixel frame ``(t, b, n)``: three tuples of three ``(B, H, W)`` components (x, y, z);
    background pixels get a dummy frame. Written per component (no channel slices: their
    backward would zero-fill a full ``(B, 3, H, W)`` gradient per slice); the noise vectors are
    normalised on their ``4 × 4`` tile before it is repeated over the image. The two branch
    selections (``|n_x| < 0.9``, Gram–Schmidt or fallback tangent) are exact blends with a 0/1
    weight (``torch.lerp`` returns either end exactly, up to the sign of a zero; both ends are finite), the normalisations
    multiply by ``rsqrt`` (on the CPU a bool ``torch.where`` or a divide costs several multiplies)."""
    _, _, H, W = normal.shape
    ez = normal.new_tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
    n0, n1, n2 = torch.where(covered, normal, ez).unbind(1)
    # scaled by a power of two (detached) to a largest component in [1, 2) (at the dtype's extremes [1, 4))
    # before the normalisation:
    # the unit normal is the same bit for bit, but |n|² no longer overflows or underflows (float32
    # normals longer than ~1e19 or shorter than ~1e-19; the backward of rsqrt overflowed from ~1e-13)
    with torch.no_grad():
        m = torch.maximum(torch.maximum(n0.abs(), n1.abs()), n2.abs())
        lo, hi = _EXP2_RANGE.get(n0.dtype, _EXP2_RANGE[torch.float32])
        k = torch.exp2(torch.floor(torch.log2(m)).neg_().clamp_(lo, hi))
    n0, n1, n2 = n0 * k, n1 * k, n2 * k
    il = torch.rsqrt(n0 * n0 + n1 * n1 + n2 * n2)
    n0, n1, n2 = n0 * il, n1 * il, n2 * il
    rh = _unit_noise(noise)
    r0, r1, r2_ = _noise_image(rh, H, W)[0].unbind(0)                               # (H, W) each
    d = r0 * n0 + r1 * n1 + r2_ * n2
    t0, t1, t2 = r0 - n0 * d, r1 - n1 * d, r2_ - n2 * d
    tl2 = t0 * t0 + t1 * t1 + t2 * t2
    ok = (tl2 > _GS_EPS2).to(n0.dtype)                                               # 0/1
    # fallback tangent normalize(a − n (a·n)), a = e_x if |n_x| < 0.9 else e_y (|a − n (a·n)|² =
    # 1 − (a·n)² >= 0.19: finite)
    sel = (n0.abs() < 0.9).to(n0.dtype)                                              # 0/1
    an = torch.lerp(n1, n0, sel)                                                     # a · n
    f0, f1, f2 = sel - n0 * an, (1.0 - sel) - n1 * an, -(n2 * an)
    fl = torch.rsqrt(f0 * f0 + f1 * f1 + f2 * f2)
    st = torch.rsqrt(tl2.clamp_min(_GS_EPS2))      # finite where the fallback is taken (weight 0 there)
    t0, t1, t2 = (torch.lerp(fc * fl, tc * st, ok) for tc, fc in ((t0, f0), (t1, f1), (t2, f2)))
    b = (n1 * t2 - n2 * t1, n2 * t0 - n0 * t2, n0 * t1 - n1 * t0)                   # n × t
    return (t0, t1, t2), b, (n0, n1, n2)


def _frame(normal: torch.Tensor, covered: torch.Tensor, noise: torch.Tensor):
    """:func:`_tbn`; with a graph to record for the normal on the CPU, through the fused backward
    of :mod:`ssao_torch._frame_numba` (the same values; imported only then, so that ``import
    ssao_torch`` does not import Numba)."""
    if normal.requires_grad and torch.is_grad_enabled() and not _compiling() and normal.device.type == "cpu":
        from . import _frame_numba

        return _frame_numba.tbn(_tbn, _unit_noise, normal, covered, noise, _GS_EPS2)
    return _tbn(normal, covered, noise)


def _coefficients(position, normal, covered, noise, proj, radius, bias, pixels=None) -> Product:
    """Per-pixel folded projection ``(B, 4, 4, N)`` = [row, homogeneous kernel coord, pixel]
    (``N = H·W``, or with ``pixels (B, M)`` those ``M`` pixels' columns), as its factors: a
    :class:`ssao_torch._ssao_chunk.Product` ``(M (B, 16, 14), X (B, 14, N))`` whose
    :meth:`~ssao_torch._ssao_chunk.Product.coefficients` is that tensor.

    For a kernel offset ``k`` (with ``k_h = (1, k)``), ``Σ_m k_h[m] A[b, :, m, pix]`` gives the rows
    ``(c.x, −c.y, c.w, s.z + bias)``: the grid_sample coordinates before the divide (``ndc_to_grid``
    folded into the row signs), the clip w and the sample's biased view-space z.
    """
    B, _, H, W = position.shape
    cov = covered.flatten(1).to(position.dtype)                                      # (B, N) 0/1
    p = torch.where(covered, position, position.new_zeros(())).flatten(2)            # (B, 3, N)
    frame = [c.flatten(1) * cov for v in _frame(normal, covered, noise) for c in v]  # 9 × (B, N), 0 on background
    ez = proj.new_tensor([0.0, 0.0, 1.0, 0.0]).expand(B, 1, 4)
    Q = torch.cat((proj[:, 0:1], -proj[:, 1:2], proj[:, 3:4], ez), dim=1)            # (B, 4, 4)
    Q3 = Q[:, :, :3]
    shift = torch.cat((Q[:, :3, 3], bias.view(B, 1)), dim=1)                         # (B, 4): bias on the z row
    rQ3 = radius.view(B, 1, 1) * Q3
    # one product A = M · X, X = (p, t, b, n, covered, 1 − covered) (B, 14, N); M (B, 16, 14) holds
    # Q3 (for p) and radius · Q3 (for t, b, n) on the block diagonal (row r · 4 + m), the shift in the
    # covered column of the m = 0 rows and, in the background column, the dummy's w = 1: background
    # pixels (masked at the end, so they never reach the result) get every sample at the screen
    # centre with clip w = 1, whatever the kernel — their dummy frame around the eye would otherwise
    # project to w <= 0 and, with huge kernel offsets, overflow into inf · 0 = NaN derivatives that
    # autograd sums into the radius / kernel gradients
    z3, z1 = Q.new_zeros(()).expand(B, 4, 3), Q.new_zeros(()).expand(B, 4, 1)
    e_w = Q.new_tensor([0.0, 0.0, 1.0, 0.0]).view(1, 4, 1).expand(B, 4, 1)
    M = torch.stack((torch.cat((Q3, z3, z3, z3, shift[:, :, None], e_w), dim=2),      # [b, r, m, column]
                     torch.cat((z3, rQ3, z3, z3, z1, z1), dim=2),                     # (no in-place writes:
                     torch.cat((z3, z3, rQ3, z3, z1, z1), dim=2),                     # vmap-safe)
                     torch.cat((z3, z3, z3, rQ3, z1, z1), dim=2)), dim=2)
    X = torch.stack((*p.unbind(1), *frame, cov, 1.0 - cov), dim=1)                   # (B, 14, N)
    if pixels is not None:
        X = X.gather(2, pixels[:, None].expand(B, 14, pixels.shape[1]))                # (B, 14, M)
    return Product(M.view(B, 16, 14), X)            # M's layout: _ssao_chunk.M_SUPPORT


def _safe_pow(base: torch.Tensor, power: torch.Tensor) -> torch.Tensor:
    pos = base > 0
    eps2 = torch.finfo(base.dtype).eps ** 2
    bc = torch.where(pos, base.clamp_min(eps2), torch.ones_like(base))
    zero_val = (power == 0).to(base.dtype).expand_as(base)
    return torch.where(pos, bc ** power, zero_val)



def _finish(occ: torch.Tensor, p: _Prepared, out_dtype, return_occlusion: bool):
    """``(B, H, W)`` occlusion sums → the ``(B, 1, H, W)`` result of :func:`ssao`: the power, the
    strength (``1 − strength · (1 − ao)``, after the power), 1 on background pixels. With
    ``p.pixels (B, M)``: ``(B, 1, M)`` sums → ``(B, 1, M)``."""
    S = p.kernel.shape[0]
    if p.weights is None:
        ao = _safe_pow(1.0 - occ / S, p.power.view(-1, 1, 1))
    else:  # occ = Σ w_k occ_k range_k: normalised by Σ w; reported as S · occ / Σ w (uniform w: unchanged)
        wsum = p.weights.sum()
        ao = _safe_pow(1.0 - occ / wsum, p.power.view(-1, 1, 1))
        occ = occ * (S / wsum)
    if p.strength is not None:
        ao = 1.0 - p.strength.view(-1, 1, 1) * (1.0 - ao)
    cov = p.covered[:, 0] if p.pixels is None else p.covered.flatten(1).gather(1, p.pixels)[:, None]
    ao = torch.where(cov, ao, torch.ones_like(ao))
    if return_occlusion:
        occ = torch.where(cov, occ, torch.zeros_like(occ))
    if p.checked is not None:  # the traced value checks (a 0-d one): x · 1 = x, and the op stays in the graph
        ao = ao * p.checked
        occ = occ * p.checked if return_occlusion else occ
    ao = ao[:, None].to(out_dtype)
    occ = occ[:, None].to(out_dtype) if return_occlusion else None
    if p.pixels is not None:  # (B, 1, 1, M) → (B, 1, M)
        ao, occ = ao[:, :, 0], None if occ is None else occ[:, :, 0]
    return (ao, occ) if return_occlusion else ao


def _check_return_occlusion(return_occlusion) -> bool:
    if isinstance(return_occlusion, torch.Tensor) or not isinstance(return_occlusion, bool):
        raise TypeError(f"return_occlusion: expected a bool, got {type(return_occlusion).__name__}")
    return return_occlusion


# ----------------------------------------------------------------------------------------------
# fast path
# ----------------------------------------------------------------------------------------------

def _occlusion_sum(p: _Prepared, chunk, backward: str = "analytic") -> torch.Tensor:
    """``(B, H, W)`` Σ_k occluded · range (background pixels: whatever, masked by the caller);
    with ``p.pixels (B, M)`` the ``(B, 1, M)`` sums of those pixels."""
    position, covered, px = p.position, p.covered, p.pixels
    B, _, H, W = position.shape
    S = p.kernel.shape[0]
    A = _coefficients(position, p.normal, covered, p.noise, p.proj, p.radius, p.bias, px)  # M · X
    tex_z = position[:, 2:3] if p.depth is None else -p.depth
    z_bg = _background_z(position, tex_z, covered, p.radius, p.bias, p.kernel)
    tex = torch.where(covered, tex_z, z_bg)
    # background pixels are masked at the end; keep their values finite so that no NaN/inf of an
    # unused background entry can reach a gradient (0 · NaN)
    pz = torch.where(covered[:, 0], position[:, 2], position.new_zeros(())).flatten(1)
    if px is not None:
        pz = pz.gather(1, px)                                                            # (B, M)
    n = pz.shape[1]
    kh = torch.cat((p.kernel.new_ones(S, 1), p.kernel), dim=1)
    whole = _whole_views(A.M, A.X, tex, pz, kh, p.radius, p.weights)
    chunk = _check_chunk(chunk, S, n, position.device, whole)
    tile = _tile_pixels(chunk, n, position.device, tex.requires_grad or _in_functorch(), whole, H * W)
    occ = occlusion_sums(A, tex, pz, p.radius, kh, H, W, range_check=p.range_check, lookup=p.lookup, tau=p.tau,
                         chunk=chunk, tile=tile, backward=backward, weights=p.weights)
    return occ.view(B, H, W) if px is None else occ.view(B, 1, n)


def _ssao(settings: SSAOSettings, position, normal, proj, *, mask=None, depth=None, chunk=None,
          return_occlusion: bool = False, backward: str = "analytic", validate: bool = True, pixels=None):
    """The implementation behind every form of :func:`ssao` (``backward``: how a chunk's gradient
    is computed, see :data:`ssao_torch._ssao_chunk.BACKWARDS`; the tests compare the two)."""
    out_dtype = position.dtype if isinstance(position, torch.Tensor) else None
    p = _prepare(settings, position, normal, proj, mask, depth, chunk=chunk, validate=check_bool(validate, "validate"),
                 pixels=pixels)
    return_occlusion = _check_return_occlusion(return_occlusion)
    return _finish(_occlusion_sum(p, chunk, backward), p, out_dtype, return_occlusion)


def ssao(position, normal=None, proj: torch.Tensor | None = None, radius=None, bias=None, power=None, *,
         settings: SSAOSettings | None = None, strength=None, samples: int | None = None,
         kernel: torch.Tensor | None = None, noise: torch.Tensor | None = None, seed: int | None = None,
         kernel_shape: str | None = None, range_check: str | None = None, lookup: str | None = None,
         tau: float | None = None, mask: torch.Tensor | None = None, depth: torch.Tensor | None = None,
         chunk: int | None = None, return_occlusion: bool = False, validate: bool = True,
         pixels: torch.Tensor | None = None):
    """Screen-space ambient occlusion of a view-space G-buffer (see the module docstring).

    Two forms, one implementation:

    * ``ssao(gbuffer, settings)``: a :class:`~ssao_torch.gbuffer.GBuffer` (its position, normal,
      mask and ``camera.proj``; ``proj=``/``mask=`` override them) and an
      :class:`~ssao_torch.settings.SSAOSettings` (default ``SSAOSettings()``; also ``settings=``);
    * ``ssao(position, normal, proj, radius=..., bias=..., power=..., samples=..., ...)``: the
      tensors and the settings as keywords (a convenience that builds the ``SSAOSettings``;
      ``settings=`` works here too).

    A setting keyword together with a settings object is a ``TypeError``. A setting keyword that
    is ``None`` (or left out) takes the :class:`~ssao_torch.settings.SSAOSettings` default.
    The settings' documentation there gives each one's unit, range and default; in short:

    Args:
        position: ``(B, 3, H, W)`` view-space positions (OpenGL, ``z < 0`` in front of the camera),
            world units, finite on covered pixels — or a GBuffer.
        normal: ``(B, 3, H, W)`` view-space normals (normalised here; non-zero on covered pixels)
            — or, with a GBuffer, the settings (or ``None``).
        proj: ``(4, 4)``, ``(1, 4, 4)`` or ``(B, 4, 4)`` OpenGL perspective projection (column
            vectors), the one the G-buffer was rendered with (default with a GBuffer: its camera's).
        radius: sampling radius in world units, ``> 0`` (default 0.5); a float, ``()`` or ``(B,)``
            tensor (grad ok).
        bias: depth bias in world units (any finite value; default 0.025); float/``()``/``(B,)``.
        power: exponent on ``1 − occlusion``, ``>= 0`` (default 1); float/``()``/``(B,)``.
        settings: an :class:`~ssao_torch.settings.SSAOSettings` instead of the setting keywords.
        strength: ``ao' = 1 − strength · (1 − ao)`` on covered pixels, after the power, ``>= 0``
            (default 1: off; not clamped); float/``()``/``(B,)``.
        samples: kernel size ``S >= 1`` when ``kernel`` is generated (default 64).
        kernel: optional ``(S, 3)`` tangent-space offsets in radii (overrides ``samples``/``kernel_shape``).
        noise: optional ``(4, 4, 3)`` rotation tile; pixel (i, j) uses ``noise[i % 4, j % 4]``.
        seed: int seed for the generated kernel and noise (``SSAOSettings.kernel_seed``; default 0).
        kernel_shape: ``"hemisphere"`` (LearnOpenGL, default) or ``"sphere"`` (Crytek).
        range_check: ``"none"``, ``"hard"`` or ``"smooth"`` (default).
        lookup: ``"nearest"`` (GL_NEAREST, exact shader) or ``"bilinear"`` (grid_sample, border;
            default).
        tau: sigmoid temperature **relative to radius** (dimensionless, ``>= 0``); 0 = exact hard
            steps (default). A setting, not differentiated.
        mask: optional ``(B, 1, H, W)`` bool coverage; default ``position.z < 0`` (the GBuffer's mask).
        depth: optional ``(B, 1, H, W)`` linear view depth (``−z``, as :attr:`GBuffer.depth`); when
            given the sample depth ``z_s = −depth(uv)`` is looked up in it instead of ``position.z``
            (use :func:`position_from_depth` to rebuild positions from depth alone). Not taken
            from a GBuffer unless given.
        chunk: samples per step of the loop (default: all ``S``). Each view's pixels are split
            into tiles of ``2^18 / chunk`` pixels on the CPU (``2^24 / chunk`` on other devices,
            at most the view), so a step holds about that many sample points whatever the
            image size: memory ``O(B·H·W)`` + one step (with gradients to the kernel or the
            weights and none to the position/depth, plus the per-sample Jacobian, ``O(B·H·W·S)``
            within a 1 GiB budget). With a gradient to the position/depth a step covers at least
            ``H·W`` points (its texture gradient is a whole image). Under ``torch.compile`` with
            gradients the views are not tiled (default chunk ``max(threads, 2^20 / (H·W))`` on
            the CPU, ``2^24 / (H·W)`` elsewhere); inside ``torch.func`` transforms the whole
            graph is kept (``O(B·H·W·S)``). The result does not depend on it beyond float rounding.
        return_occlusion: also return ``(B, 1, H, W)`` (``(B, 1, M)`` with ``pixels``) ``Σ occluded ·
            range`` (0 on background; with ``SSAOSettings.weights``: ``S · Σ w occluded · range / Σ w``).
        pixels: optional ``(B, M)`` integer tensor of row-major pixel indices ``y · W + x`` (row 0 =
            top) in ``[0, H·W)``, repeats allowed: evaluate only those pixels of each view (the
            G-buffer is still read whole: each sample looks up the full depth image) and return
            ``(B, 1, M)`` — exactly ``ssao(...)`` gathered at them, gradients included; the cost
            of the sample loop scales with ``M`` (e.g. stochastic fits on a random fraction of the
            pixels: ``[fit] pixel_fraction``). Default ``None``: every pixel.
        validate: ``True`` (default): check the input *values* (finite position/normal/depth on
            covered pixels, non-zero normals, a finite non-singular perspective ``proj``, radius
            ``> 0``, finite bias, power/strength ``>= 0``, finite kernel/noise, weights ``>= 0``
            and not all zero) — **one** device→host sync per call for all of them (under
            ``torch.compile`` one op of the graph: no graph break). ``False``:
            skip them — **no** device→host sync on the whole call (for training loops, CUDA
            graphs; kornia's ``disable_checks`` pattern); types,
            shapes, devices and dtypes are still checked (host metadata), and invalid values then
            give undefined results (NaN, garbage) instead of an error.

    Returns:
        ``(B, 1, H, W)`` ambient-occlusion factor in ``[0, 1]`` (1 = unoccluded, background 1;
        below 0 only for ``strength > 1``), in ``position``'s dtype and device (``(B, 1, M)`` with
        ``pixels``); with ``return_occlusion`` the pair ``(ao, occlusion)``.

    Dtypes: ``float16``/``bfloat16`` inputs are computed in **float32** (kernel, noise and the
    relaxed steps included) and the result is cast back to the input dtype; gradients w.r.t. the
    half inputs and parameters are finite (the casts are differentiable). float32/float64 are
    computed as given. ``proj`` must have ``position``'s dtype.

    Raises:
        TypeError / ValueError: naming the argument, for wrong types, shapes or values: non-finite
        position/normal/depth on covered pixels (background values are never read), zero normals,
        a ``proj`` that is not a finite, non-singular OpenGL perspective (last row
        ``(0, 0, −1, 0)``; orthographic, identity and zero matrices are refused, as by the
        rasterizer), or an estimated peak memory (:func:`_ssao_bytes`, about ``B·H·W·20·s +
        chunk·tile·14·s`` bytes without a graph) above :func:`ssao_torch._checks.memory_limit`
        (``$SSAO_TORCH_MAX_BYTES``).

    >>> import torch
    >>> from ssao_torch.conventions import perspective
    >>> P = perspective(torch.tensor([60.0]), 1.0, 0.1, 10.0)
    >>> pos = torch.zeros(1, 3, 8, 8); pos[:, 2] = -2.0            # a wall facing the camera
    >>> nrm = torch.zeros(1, 3, 8, 8); nrm[:, 2] = 1.0
    >>> ao = ssao(pos, nrm, P, radius=0.3, samples=16, lookup="nearest")
    >>> ao.shape, bool((ao == 1).all())                                 # flat: no occlusion
    (torch.Size([1, 1, 8, 8]), True)
    >>> s = SSAOSettings(radius=0.3, samples=16, lookup="nearest")
    >>> bool(torch.equal(ssao(pos, nrm, P, settings=s), ao))         # the same call, settings form
    True
    """
    keywords = dict(radius=radius, bias=bias, power=power, strength=strength, samples=samples, kernel=kernel,
                    noise=noise, seed=seed, kernel_shape=kernel_shape, range_check=range_check, lookup=lookup,
                    tau=tau)
    settings, position, normal, proj, mask = _resolve_call(position, normal, proj, settings, keywords, mask)
    return _ssao(settings, position, normal, proj, mask=mask, depth=depth, chunk=chunk,
                 return_occlusion=return_occlusion, validate=validate, pixels=pixels)


# ----------------------------------------------------------------------------------------------
# slow oracle: a per-pixel, per-sample Python loop of the same semantics (float64)
# ----------------------------------------------------------------------------------------------

def _vdot(a, c) -> float:
    """Dot product of two 3-lists (the loop's vectors are Python lists)."""
    return a[0] * c[0] + a[1] * c[1] + a[2] * c[2]


def _vnorm(v) -> float:
    return math.sqrt(_vdot(v, v))


def ssao_loop(position, normal=None, proj: torch.Tensor | None = None, radius=None, bias=None, power=None, *,
              settings: SSAOSettings | None = None, strength=None, samples: int | None = None,
              kernel: torch.Tensor | None = None, noise: torch.Tensor | None = None, seed: int | None = None,
              kernel_shape: str | None = None, range_check: str | None = None, lookup: str | None = None,
              tau: float | None = None, mask: torch.Tensor | None = None, depth: torch.Tensor | None = None,
              chunk: int | None = None, return_occlusion: bool = False, validate: bool = True,
              pixels: torch.Tensor | None = None):
    """The semantics of :func:`ssao` as a plain Python loop over pixels and samples (slow; for tests).

    Same signature, forms and return type as :func:`ssao` (``chunk`` is accepted and ignored);
    computed in float64 on the CPU and returned in ``position``'s dtype and device. Meant for
    small images (it runs about ``10^5`` samples per second).
    """
    keywords = dict(radius=radius, bias=bias, power=power, strength=strength, samples=samples, kernel=kernel,
                    noise=noise, seed=seed, kernel_shape=kernel_shape, range_check=range_check, lookup=lookup,
                    tau=tau)
    settings, position, normal, proj, mask = _resolve_call(position, normal, proj, settings, keywords, mask)
    out_dtype = position.dtype if isinstance(position, torch.Tensor) else None
    prep = _prepare(settings, position, normal, proj, mask, depth, validate=check_bool(validate, "validate"), pixels=pixels)
    return_occlusion = _check_return_occlusion(return_occlusion)
    want = None if prep.pixels is None else [set(v) for v in prep.pixels.cpu().tolist()]
    position, normal, proj = prep.position, prep.normal, prep.proj
    radius, bias, power = prep.radius, prep.bias, prep.power
    kernel, noise, covered, depth = prep.kernel, prep.noise, prep.covered, prep.depth
    range_check, lookup, tau = prep.range_check, prep.lookup, prep.tau
    device = position.device
    B, _, H, W = position.shape
    tex_t = position[:, 2:3] if depth is None else -depth
    z_bgs = _background_z(position, tex_t, covered, radius, bias, kernel).reshape(-1).tolist()
    dbl = lambda x: x.detach().to("cpu", torch.float64)
    pos, nrm, P, cov = dbl(position).tolist(), dbl(normal).tolist(), dbl(proj).tolist(), covered.cpu().tolist()
    texz = dbl(tex_t).tolist()
    K, NZ = dbl(kernel).tolist(), dbl(noise).tolist()
    WK = None if prep.weights is None else dbl(prep.weights).tolist()
    rad, bia, pw = dbl(radius).tolist(), dbl(bias).tolist(), dbl(power).tolist()
    S = len(K)
    sig = lambda x: 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))
    ao = torch.ones(B, 1, H, W, dtype=torch.float64)
    occ_out = torch.zeros(B, 1, H, W, dtype=torch.float64)

    for b in range(B):
        r_, b_, z_bg = rad[b], bia[b], z_bgs[b]
        tex = [[texz[b][0][i][j] if cov[b][0][i][j] else z_bg for j in range(W)] for i in range(H)]

        def fetch(row, col):
            return tex[row][col]

        for i in range(H):
            for j in range(W):
                if not cov[b][0][i][j] or (want is not None and i * W + j not in want[b]):
                    continue
                p = [pos[b][c][i][j] for c in range(3)]
                n = [nrm[b][c][i][j] for c in range(3)]
                ln = _vnorm(n)
                n = [x / ln for x in n]
                rv = NZ[i % 4][j % 4]
                lr2 = _vdot(rv, rv)
                rh = [x / math.sqrt(lr2) for x in rv] if lr2 > 0 else [0.0, 0.0, 0.0]
                d = _vdot(rh, n)
                t = [rh[c] - n[c] * d for c in range(3)]
                lt2 = _vdot(t, t)
                if lt2 > _GS_EPS2:
                    t = [x / math.sqrt(lt2) for x in t]
                else:
                    a = [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0]
                    da = _vdot(a, n)
                    f = [a[c] - n[c] * da for c in range(3)]
                    lf = _vnorm(f)
                    t = [x / lf for x in f]
                bt = [n[1] * t[2] - n[2] * t[1], n[2] * t[0] - n[0] * t[2], n[0] * t[1] - n[1] * t[0]]
                total = 0.0
                for ki, k in enumerate(K):
                    s = [p[c] + (t[c] * k[0] + bt[c] * k[1] + n[c] * k[2]) * r_ for c in range(3)]
                    clip = [P[b][row][0] * s[0] + P[b][row][1] * s[1] + P[b][row][2] * s[2] + P[b][row][3]
                            for row in range(4)]
                    w = max(clip[3], _W_EPS)
                    nx, ny = clip[0] / w, clip[1] / w
                    if lookup == "nearest":
                        u, v = nx * 0.5 + 0.5, ny * 0.5 + 0.5
                        tx = min(max(math.floor(u * W), 0), W - 1)
                        ty = min(max(math.floor(v * H), 0), H - 1)
                        zs = fetch(H - 1 - ty, tx)
                    else:  # grid_sample, align_corners=False, padding_mode="border"
                        gx, gy = nx, -ny
                        ix = min(max(((gx + 1.0) * W - 1.0) / 2.0, 0.0), W - 1.0)
                        iy = min(max(((gy + 1.0) * H - 1.0) / 2.0, 0.0), H - 1.0)
                        x0, y0 = math.floor(ix), math.floor(iy)
                        fx, fy = ix - x0, iy - y0
                        zs = 0.0
                        for yy, wy in ((y0, 1.0 - fy), (y0 + 1, fy)):
                            for xx, wx in ((x0, 1.0 - fx), (x0 + 1, fx)):
                                if 0 <= yy < H and 0 <= xx < W:
                                    zs += wy * wx * fetch(yy, xx)
                    if tau == 0.0:
                        o = 1.0 if zs >= s[2] + b_ else 0.0
                    else:
                        o = sig((zs - (s[2] + b_)) / (tau * r_))
                    dz = abs(p[2] - zs)
                    if range_check == "none":
                        rc = 1.0
                    elif range_check == "hard":
                        rc = (1.0 if dz < r_ else 0.0) if tau == 0.0 else sig((r_ - dz) / (tau * r_))
                    else:
                        x = 1.0 if dz <= r_ else r_ / dz
                        rc = x * x * (3.0 - 2.0 * x)
                    total += o * rc if WK is None else WK[ki] * o * rc
                if WK is None:
                    base = 1.0 - total / S
                else:  # weighted: Σ w occ range / Σ w, reported as S · Σ w occ range / Σ w
                    base = 1.0 - total / math.fsum(WK)
                    total = total * S / math.fsum(WK)
                occ_out[b, 0, i, j] = total
                ao[b, 0, i, j] = (max(base, torch.finfo(torch.float64).eps ** 2) ** pw[b]) if base > 0 else \
                    (1.0 if pw[b] == 0 else 0.0)
    if prep.strength is not None:
        k = prep.strength.detach().to("cpu", torch.float64).view(B, 1, 1, 1)
        ao = torch.where(covered.cpu(), 1.0 - k * (1.0 - ao), ao)
    if prep.pixels is not None:  # the requested pixels, (B, 1, M)
        idx = prep.pixels.cpu()[:, None]
        ao, occ_out = ao.flatten(2).gather(2, idx), occ_out.flatten(2).gather(2, idx)
    ao, occ_out = ao.to(device, out_dtype), occ_out.to(device, out_dtype)
    return (ao, occ_out) if return_occlusion else ao


# ----------------------------------------------------------------------------------------------
# depth → position (Chapman's reconstruction through the inverse projection)
# ----------------------------------------------------------------------------------------------

def position_from_depth(depth: torch.Tensor, proj: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """View-space positions from linear depth through the inverse projection.

    The point at view ``z = −depth`` on each pixel centre's ray: with ``w = −z`` (the perspective's
    last row) the first two rows of ``proj`` give a 2×2 linear system for ``x, y`` (exact, finite
    for a far plane at infinity too; the same point as unprojecting through ``proj⁻¹``).

    Args:
        depth: ``(B, 1, H, W)`` linear view depth ``−z`` (world units, ``> 0`` on covered pixels).
        proj: ``(4, 4)`` or ``(B, 4, 4)`` OpenGL perspective projection: finite and non-singular
            with the last row ``(0, 0, −1, 0)``, the rule of the rasterizer and :func:`ssao` (an
            orthographic, identity or zero matrix raises ``ValueError`` naming ``proj``).
        mask: optional ``(B, 1, H, W)`` bool coverage; default ``depth > 0``. Background → 0.

    Returns:
        ``(B, 3, H, W)`` view-space positions in ``depth``'s dtype (half dtypes are computed in
        float32).

    >>> from ssao_torch.conventions import perspective
    >>> P = perspective(torch.tensor([90.0]), 1.0, 0.1, 10.0)
    >>> pos = position_from_depth(torch.full((1, 1, 2, 2), 2.0), P)
    >>> [round(v, 4) for v in pos[0, :, 0, 0].tolist()]       # top-left pixel centre at depth 2
    [-1.0, 1.0, -2.0]
    """
    dims = check_shape(depth, "depth", ("B", 1, "H", "W"), floating=True)
    B, H, W = dims["B"], dims["H"], dims["W"]
    check_alloc(B * H * W * 40 * compute_dtype(depth.dtype).itemsize, f"depth ({B} view(s) of {W} x {H} pixels)",
                device=depth.device)
    proj = check_proj(proj, B, depth, perspective=True)
    mask = depth > 0 if mask is None else check_mask(mask, (B, H, W), depth)
    check_finite(depth, "depth", where=mask)
    out_dtype, cdt = depth.dtype, compute_dtype(depth.dtype)
    depth, proj = depth.to(cdt), proj.to(cdt)
    # On the pixel centre's ray, with w = −z = d (the perspective's last row):
    #   P00 x + P01 y = x_ndc·d − P02 z − P03,   P10 x + P11 y = y_ndc·d − P12 z − P13,
    # a 2×2 solve (non-singular by check_perspective). Exact for any finite depth, also for a
    # far plane at infinity (where unprojecting NDC z = +1 would divide by zero).
    xy = pixel_centers_ndc(H, W, device=depth.device, dtype=cdt).reshape(1, H * W, 2)
    d = torch.where(mask, depth, torch.zeros((), dtype=cdt, device=depth.device)).reshape(B, H * W)
    z = -d
    Pm = proj.reshape(B, 4, 4, 1)
    rx = xy[..., 0] * d - Pm[:, 0, 2] * z - Pm[:, 0, 3]
    ry = xy[..., 1] * d - Pm[:, 1, 2] * z - Pm[:, 1, 3]
    a, b, c, e = Pm[:, 0, 0], Pm[:, 0, 1], Pm[:, 1, 0], Pm[:, 1, 1]
    det = a * e - b * c
    x = (e * rx - b * ry) / det
    y = (a * ry - c * rx) / det
    pos = torch.stack((x, y, z), dim=1).reshape(B, 3, H, W)
    return torch.where(mask, pos, torch.zeros_like(pos)).to(out_dtype)


# ----------------------------------------------------------------------------------------------
# module
# ----------------------------------------------------------------------------------------------

class SSAO(nn.Module):
    """:func:`ssao` with ``radius``, ``bias`` and ``power`` as learnable, positive parameters.

    Parametrisation: ``radius = softplus(raw_radius)``, ``bias = softplus(raw_bias)``,
    ``power = softplus(raw_power)`` (``softplus(x) = log(1 + eˣ)``), so any real raw value gives a
    strictly positive setting; the raw parameters are initialised with ``softplus⁻¹`` of the given
    values (which must therefore be ``> 0``, and are raised to
    :data:`~ssao_torch._math.SOFTPLUS_MIN` = 1e-6 below it; use e.g. ``bias=1e-4`` for "almost no
    bias"). A float gives a scalar parameter shared by all views, a ``(B,)`` tensor one value per view.

    Settings: the constructor takes the keywords of :func:`ssao` (defaults: those of
    :class:`~ssao_torch.settings.SSAOSettings`) or ``settings=`` (also :meth:`from_settings`), not
    both. The Module stores that settings object and the parameters; :attr:`settings` gives the
    current one (radius/bias/power from the parameters, with grad) and ``forward`` calls
    :func:`ssao` with it. ``strength`` and the rest are fixed settings, not parameters.

    The kernel, noise and the optional per-sample weights are buffers (``kernel``: ``(S, 3)``,
    ``noise``: ``(4, 4, 3)``, ``weights``: ``(S,)`` or ``None``; fixed, not parameters), generated
    from ``samples``/``kernel_shape``/``seed`` unless given (generated ones are float64, cast to the
    input's dtype in forward). ``dtype`` is the parameters' dtype; radius/bias/power are cast to the
    input's dtype in forward. ``validate`` (default ``True``) is :func:`ssao`'s switch: ``False``
    skips the value checks (no device→host sync per forward; the attribute can be changed later).

    ``forward(x, normal=None, proj=None, *, mask=None, depth=None)`` takes either a
    :class:`~ssao_torch.gbuffer.GBuffer` (its position, normal, mask and ``camera.proj``; ``proj=``
    overrides the camera) or the tensors of :func:`ssao`, and returns ``(B, 1, H, W)``.

    >>> import torch
    >>> from ssao_torch.conventions import perspective
    >>> m = SSAO(radius=0.3, samples=8)
    >>> pos = torch.zeros(1, 3, 4, 4); pos[:, 2] = -2.0
    >>> nrm = torch.zeros(1, 3, 4, 4); nrm[:, 2] = 1.0
    >>> m(pos, nrm, perspective(torch.tensor([60.0]), 1.0, 0.1, 10.0)).shape
    torch.Size([1, 1, 4, 4])
    >>> round(float(m.radius.detach()), 6)
    0.3
    >>> m2 = SSAO.from_settings(SSAOSettings(radius=0.3, samples=8))
    >>> round(float(m2.settings.radius.detach()), 6), m2.settings.samples
    (0.3, 8)
    """

    def __init__(self, radius=None, bias=None, power=None, *, settings: SSAOSettings | None = None, strength=None,
                 samples: int | None = None, kernel=None, noise=None, seed: int | None = None,
                 kernel_shape: str | None = None, range_check: str | None = None, lookup: str | None = None,
                 tau: float | None = None, chunk: int | None = None, dtype=torch.float32, validate: bool = True):
        super().__init__()
        self.validate = check_bool(validate, "validate")
        keywords = dict(radius=radius, bias=bias, power=power, strength=strength, samples=samples, kernel=kernel,
                        noise=noise, seed=seed, kernel_shape=kernel_shape, range_check=range_check, lookup=lookup,
                        tau=tau)
        s = _resolve_settings(settings, keywords)
        if chunk is not None:
            _check_chunk(chunk, 1, 1)
        self.chunk = chunk
        for name in ("radius", "bias", "power"):
            v = getattr(s, name)
            t = torch.as_tensor(v, dtype=dtype).detach().clone() if not isinstance(v, torch.Tensor) \
                else v.detach().to(dtype).clone()
            check_positive(t, name)
            self.register_parameter(f"raw_{name}", nn.Parameter(inv_softplus(t)))
        # generated buffers are kept in float64 (the generator's precision) and cast to the input's
        # dtype in forward, so the Module matches ssao(..., seed=seed) in every dtype
        if s.kernel is None:
            kern = s.kernel_tensor(dtype=torch.float64)
        else:
            check_finite(s.kernel, "kernel")
            kern = s.kernel
        if s.noise is None:
            nz = s.noise_tensor(dtype=torch.float64)
        else:
            check_finite(s.noise, "noise")
            nz = s.noise
        self.register_buffer("kernel", kern.detach().clone())
        self.register_buffer("noise", nz.detach().clone())
        wts = s.weights
        if wts is not None:
            _check_weights(wts, kern.shape[0], wts)
            _check_weight_values(wts)
        self.register_buffer("weights", None if wts is None else wts.detach().clone())
        strength_ = s.strength.detach().clone() if isinstance(s.strength, torch.Tensor) else s.strength
        # the fixed settings; radius/bias/power (parameters) and kernel/noise/weights (buffers) are
        # filled in by :attr:`settings`
        self._fixed = s.replace(radius=1.0, bias=0.0, power=1.0, strength=strength_, kernel=None, noise=None,
                                **self._weights_setting(None))

    @classmethod
    def from_settings(cls, settings: SSAOSettings, *, chunk: int | None = None, dtype=torch.float32,
                      validate: bool = True) -> "SSAO":
        """The Module of an :class:`~ssao_torch.settings.SSAOSettings`: its radius/bias/power
        (``> 0``) start the learnable parameters, the rest is kept as is."""
        return cls(settings=settings, chunk=chunk, dtype=dtype, validate=validate)

    @property
    def settings(self) -> SSAOSettings:
        """The current settings: the parameters' radius/bias/power (tensors, with grad) and the
        kernel/noise buffers."""
        return self._fixed.replace(radius=self.radius, bias=self.bias, power=self.power, kernel=self.kernel,
                                   noise=self.noise, **self._weights_setting(self.weights))

    def _weights_setting(self, value) -> dict:
        """``{"weights": value}`` for :meth:`SSAOSettings.replace` when the Module has weights, else
        ``{}`` (the unweighted estimator: the settings are left as they are)."""
        return {} if self.weights is None else {"weights": value}

    @property
    def radius(self) -> torch.Tensor:
        return F.softplus(self.raw_radius)

    @property
    def bias(self) -> torch.Tensor:
        return F.softplus(self.raw_bias)

    @property
    def power(self) -> torch.Tensor:
        return F.softplus(self.raw_power)

    @property
    def samples(self) -> int:
        return self.kernel.shape[0]

    strength = property(lambda self: self._fixed.strength, doc="``SSAOSettings.strength`` (fixed).")
    kernel_shape = property(lambda self: self._fixed.kernel_shape, doc="``SSAOSettings.kernel_shape``.")
    range_check = property(lambda self: self._fixed.range_check, doc="``SSAOSettings.range_check``.")
    lookup = property(lambda self: self._fixed.lookup, doc="``SSAOSettings.lookup``.")
    tau = property(lambda self: self._fixed.tau, doc="``SSAOSettings.tau``.")
    seed = property(lambda self: self._fixed.kernel_seed, doc="``SSAOSettings.kernel_seed``.")

    def extra_repr(self) -> str:
        return (f"samples={self.samples}, kernel_shape={self.kernel_shape!r}, range_check={self.range_check!r}, "
                f"lookup={self.lookup!r}, tau={self.tau}, seed={self.seed}")

    def forward(self, x, normal=None, proj=None, *, mask=None, depth=None, pixels=None):
        """:func:`ssao` with this module's settings (``pixels``: ``(B, M)`` row-major indices, see there)."""
        from .gbuffer import GBuffer

        position = x.position if isinstance(x, GBuffer) else x
        dt = compute_dtype(position.dtype) if isinstance(position, torch.Tensor) else None
        dev = position.device if isinstance(position, torch.Tensor) else None
        cast = (lambda t: t.to(dtype=dt)) if dt is not None else (lambda t: t)          # parameters: dtype only
        move = (lambda t: t.to(device=dev, dtype=dt)) if dt is not None else (lambda t: t)  # buffers: both
        s = self._fixed.replace(radius=cast(self.radius), bias=cast(self.bias), power=cast(self.power),
                                kernel=move(self.kernel), noise=move(self.noise))
        if self.weights is not None:
            # the buffer was validated in __init__ and ssao() checks its values again (in its one
            # host sync, or not at all with validate=False); SSAOSettings' own check would read the
            # values (three more syncs) on every forward, so the field is set without it
            object.__setattr__(s, "weights", move(self.weights))
        return ssao(x, normal, proj, settings=s, mask=mask, depth=depth, chunk=self.chunk, validate=self.validate,
                    pixels=pixels)
