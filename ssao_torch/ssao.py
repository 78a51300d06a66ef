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
* ``ao = (1 − Σ occluded · range / S) ^ power``; background pixels get 1. 1 = unoccluded.

Documented deviations from the literal GLSL (all are cases where GLSL yields NaN or garbage):

* **Background texels** never occlude. They are read as a constant depth ``z_bg`` far behind the
  scene: ``z_bg = −2^ceil(log2(d_max + (|k|_max + 100)·radius + |bias| + 1))`` with ``d_max``
  the largest covered depth of *that view* (a power of two, so it is locally constant in the inputs;
  per view, so a view's AO never depends on the other views in the batch).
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
(under ``torch.compile``). Samples are processed in chunks; with gradients each chunk is an
``autograd.Function`` whose hand-derived backward recomputes the chunk (no per-sample tensor is kept
between forward and backward), so memory is ``O(B·H·W·chunk)`` in forward and backward. The backward
is itself differentiable (double backward works). Inside ``torch.func`` transforms (``vmap``,
``jacrev``, ...) the plain autograd graph is used instead (memory ``O(B·H·W·S)``).
``grid_sample`` receives the chunk as its batch (its CPU kernel parallelises over the batch).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from ._checks import (as_batch_param, check_alloc, check_choice, check_finite, check_mask, check_positive, check_proj,
                      check_same_device_dtype, check_shape, compute_dtype)
from .conventions import pixel_centers_ndc
from .kernel import KERNEL_SHAPES, MAX_SAMPLES, _check_samples, _check_seed, hemisphere_kernel, make_kernel, noise_tile, sphere_kernel

__all__ = [
    "ssao",
    "SSAO",
    "ssao_reference",
    "position_from_depth",
    "hemisphere_kernel",
    "sphere_kernel",
    "noise_tile",
    "RANGE_CHECKS",
    "LOOKUPS",
]

RANGE_CHECKS = ("none", "hard", "smooth")
LOOKUPS = ("nearest", "bilinear")

_W_EPS = 1e-6          # minimum clip w of a sample (eye-plane guard)
_GS_EPS2 = 1e-10       # Gram–Schmidt: squared tangent length below which the fallback tangent is used
_BG_MARGIN = 100.0     # background depth margin, in radii
# auto chunk: about this many sample points (chunk · H · W) per chunk. On the CPU the chunk's buffers
# stay below glibc's mmap threshold (32 MiB) so they are recycled instead of page-faulted each time,
# and the chunk is at least the thread count (grid_sample parallelises over its batch).
_DEFAULT_POINTS = {"cpu": 2 ** 20, "other": 2 ** 24}


# ----------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------

def _compiling() -> bool:
    return torch.compiler.is_compiling()


def _wrapped(t: torch.Tensor) -> bool:
    """True for a tensor wrapped by a ``torch.func`` transform (its values cannot be inspected)."""
    return not _compiling() and bool(torch._C._functorch.is_functorch_wrapped_tensor(t))


def _in_functorch() -> bool:
    return not _compiling() and torch._C._functorch.peek_interpreter_stack() is not None


def _check_tau(tau) -> float:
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


def _check_chunk(chunk, samples: int, n_pixels: int, device=None) -> int:
    if chunk is None:
        if device is not None and torch.device(device).type != "cpu":
            return max(1, min(samples, _DEFAULT_POINTS["other"] // n_pixels))
        return max(1, min(samples, max(torch.get_num_threads(), _DEFAULT_POINTS["cpu"] // n_pixels)))
    if isinstance(chunk, bool) or not isinstance(chunk, int):
        raise TypeError(f"chunk: expected an int >= 1 or None, got {type(chunk).__name__}")
    if chunk < 1:
        raise ValueError(f"chunk: expected an int >= 1 or None, got {chunk}")
    return min(chunk, samples)


def _prepare(position, normal, proj, radius, bias, power, samples, kernel, noise, seed, kernel_shape,
             range_check, lookup, tau, mask, depth, chunk=False):
    """Validate every argument; return normalised tensors (see :func:`ssao` for the contract).

    The returned float tensors are in the compute dtype (:func:`~ssao_torch._checks.compute_dtype`:
    float32 for half inputs; the casts are differentiable, so gradients reach the half inputs).
    Unless ``chunk`` is ``False`` the memory estimate (:func:`_ssao_bytes`, for that ``chunk``
    argument of :func:`ssao`) is checked right after the shapes, before any value check reads
    (or materialises) the images."""
    dims = check_shape(position, "position", ("B", 3, "H", "W"), floating=True)
    B, H, W = dims["B"], dims["H"], dims["W"]
    if min(B, H, W) < 1:
        raise ValueError(f"position: expected B, H, W >= 1, got shape {tuple(position.shape)}")
    check_shape(normal, "normal", (B, 3, H, W), floating=True)
    check_same_device_dtype(position, "position", normal=normal)
    check_choice(kernel_shape, "kernel_shape", KERNEL_SHAPES)
    check_choice(range_check, "range_check", RANGE_CHECKS)
    check_choice(lookup, "lookup", LOOKUPS)
    tau = _check_tau(tau)

    if depth is not None:
        check_shape(depth, "depth", (B, 1, H, W), floating=True)
        check_same_device_dtype(position, "position", depth=depth)
    if chunk is not False:
        if kernel is not None:
            check_shape(kernel, "kernel", ("S", 3), floating=True)
        S = kernel.shape[0] if kernel is not None else _check_samples(samples)
        C = _check_chunk(chunk, max(S, 1), H * W, position.device)
        tens = [t for t in (radius, bias, power) if isinstance(t, torch.Tensor)]
        check_alloc(_ssao_bytes(position, normal, proj, tens, kernel, depth, lookup, C, S),
                    f"position/samples/chunk ({B} view(s) of {W} x {H} pixels, {S} samples, chunk {C})",
                    device=position.device)
    proj = check_proj(proj, B, position, perspective=True)
    covered = position[:, 2:3] < 0 if mask is None else check_mask(mask, (B, H, W), position)
    # NaN/inf on covered pixels and zero normals: one host sync for all of them (in the compute
    # dtype: a half normal whose squared length underflows is still fine in float32)
    cdt = compute_dtype(position.dtype)
    nd = normal.detach().to(cdt)
    nlen2 = _dot3(nd, nd)
    bad_n = covered & ~((nlen2 > 0) & (nlen2 < math.inf))
    checked = (position, normal) if depth is None else (position, normal, depth)
    flags = [(~torch.isfinite(t.detach()) & covered).any() for t in checked] + [bad_n.any()]
    if bool(torch.stack(flags).any()):
        check_finite(position, "position", where=covered)
        check_finite(normal, "normal", where=covered)
        if depth is not None:
            check_finite(depth, "depth", where=covered)
        raise ValueError(f"normal: expected non-zero normals of finite length on covered pixels, got "
                         f"{int(bad_n.sum())} zero-length (or overflowing)")

    if cdt != position.dtype:
        position, normal, proj = position.to(cdt), normal.to(cdt), proj.to(cdt)
        depth = None if depth is None else depth.to(cdt)
    # value checks need a concrete tensor: skipped for torch.func-wrapped (vmap/grad/jvp) parameters
    radius = as_batch_param(radius, "radius", B, like=position)
    if not _wrapped(radius):
        check_positive(radius, "radius")
    bias = as_batch_param(bias, "bias", B, like=position)
    if not _wrapped(bias):
        check_finite(bias, "bias")
    power = as_batch_param(power, "power", B, like=position)
    if not _wrapped(power):
        check_positive(power, "power", allow_zero=True)

    if kernel is None:
        samples = _check_samples(samples)
        kernel = make_kernel(samples, _check_seed(seed), kernel_shape, dtype=position.dtype, device=position.device)
    else:
        check_shape(kernel, "kernel", ("S", 3), floating=True)
        if kernel.shape[0] < 1:
            raise ValueError(f"kernel: expected at least 1 sample (S >= 1), got shape {tuple(kernel.shape)}")
        if kernel.shape[0] > MAX_SAMPLES:
            raise ValueError(f"kernel: expected at most {MAX_SAMPLES} samples (MAX_SAMPLES), got shape "
                             f"{tuple(kernel.shape)}")
        if kernel.device != position.device:
            raise ValueError(f"kernel: expected device {position.device} (as position), got {kernel.device}")
        check_finite(kernel, "kernel")
        kernel = kernel.to(position.dtype)
    if noise is None:
        noise = noise_tile(_check_seed(seed), dtype=position.dtype, device=position.device)
    else:
        check_shape(noise, "noise", (4, 4, 3), floating=True)
        if noise.device != position.device:
            raise ValueError(f"noise: expected device {position.device} (as position), got {noise.device}")
        check_finite(noise, "noise")
        noise = noise.to(position.dtype)
    return position, normal, proj, radius, bias, power, kernel, noise, range_check, lookup, tau, covered, depth


def _ssao_bytes(position, normal, proj, params, kernel, depth, lookup: str, chunk: int, samples: int) -> int:
    """Estimated peak bytes of :func:`ssao` (inputs excluded), ``s`` = bytes of the compute dtype:

    * per pixel of the ``B·H·W`` batch: ``20·s`` without a graph (frame, coefficients, lookup
      texture, outputs); with one ``115·s`` (bilinear) or ``40·s`` (nearest): what autograd keeps;
    * per sample point of one chunk (``chunk·H·W``, one view at a time): ``14·s`` without a graph,
      ``22·s`` with one (the recomputation in backward), plus 8 bytes of texel indices (nearest).

    Measured (float32, 1 thread, 1024², ``chunk`` 1 and 16): 66 + 49·chunk B/pixel bilinear and
    52 + 39·chunk nearest without a graph; 448 + 66·chunk and 147 + 66·chunk with one. Inside
    ``torch.func`` transforms the whole kernel is one chunk."""
    B, _, H, W = position.shape
    s = compute_dtype(position.dtype).itemsize
    grad = torch.is_grad_enabled() and any(isinstance(t, torch.Tensor) and t.requires_grad
                                           for t in (position, normal, proj, kernel, depth, *params))
    if _in_functorch():
        chunk, grad = samples, True
    base = (115 if lookup == "bilinear" else 40) if grad else 20
    per_sample = (22 if grad else 14) * s + (8 if lookup == "nearest" else 0)
    return B * H * W * base * s + chunk * H * W * per_sample + samples * 64  # + the kernel and its (1, k) rows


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
    kmax = kernel.detach().norm(dim=1).amax()
    margin = (kmax + _BG_MARGIN) * radius.detach().reshape(-1).expand(B) + bias.detach().abs().reshape(-1).expand(B)
    v = torch.maximum(d_pos, d_tex).clamp_min(0) + margin + 1.0
    return -torch.exp2(torch.ceil(torch.log2(v))).reshape(B, 1, 1, 1)


def _dot3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Channel dot product of ``(B, 3, H, W)`` tensors → ``(B, 1, H, W)`` (faster than a dim-1 reduction)."""
    return a[:, 0:1] * b[:, 0:1] + a[:, 1:2] * b[:, 1:2] + a[:, 2:3] * b[:, 2:3]


def _noise_image(noise: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """``(4, 4, 3)`` tile → ``(1, 3, H, W)`` with pixel (i, j) = ``noise[i % 4, j % 4]``."""
    ii = torch.arange(H, device=noise.device) % 4
    jj = torch.arange(W, device=noise.device) % 4
    return noise[ii][:, jj].permute(2, 0, 1)[None]


def _tbn(normal: torch.Tensor, covered: torch.Tensor, noise: torch.Tensor):
    """Per-pixel frame ``(t, b, n)``, each ``(B, 3, H, W)``; background pixels get a dummy frame."""
    _, _, H, W = normal.shape
    ez = normal.new_tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
    n = torch.where(covered, normal, ez)
    n = n / torch.sqrt(_dot3(n, n))
    r = _noise_image(noise, H, W)
    r2 = _dot3(r, r)
    rh = r / torch.sqrt(torch.where(r2 > 0, r2, torch.ones_like(r2)))
    t = rh - n * _dot3(rh, n)
    t2 = _dot3(t, t)
    ok = t2 > _GS_EPS2
    ex = normal.new_tensor([1.0, 0.0, 0.0]).view(1, 3, 1, 1)
    ey = normal.new_tensor([0.0, 1.0, 0.0]).view(1, 3, 1, 1)
    a = torch.where(n[:, 0:1].abs() < 0.9, ex, ey)
    f = a - n * _dot3(a, n)
    f = f / torch.sqrt(_dot3(f, f))
    t = torch.where(ok, t / torch.sqrt(torch.where(ok, t2, torch.ones_like(t2))), f)
    n0, n1, n2 = n[:, 0:1], n[:, 1:2], n[:, 2:3]
    t0, t1, t2 = t[:, 0:1], t[:, 1:2], t[:, 2:3]
    b = torch.cat((n1 * t2 - n2 * t1, n2 * t0 - n0 * t2, n0 * t1 - n1 * t0), dim=1)   # n × t
    return t, b, n


def _coefficients(position, normal, covered, noise, proj, radius, bias) -> torch.Tensor:
    """Per-pixel folded projection: ``(B, 4, 4, N)`` = [row, homogeneous kernel coord, pixel].

    For a kernel offset ``k`` (with ``k_h = (1, k)``), ``Σ_m k_h[m] A[b, :, m, pix]`` gives the rows
    ``(c.x, −c.y, c.w, s.z + bias)``: the grid_sample coordinates before the divide (``ndc_to_grid``
    folded into the row signs), the clip w and the sample's biased view-space z.
    """
    B, _, H, W = position.shape
    p = torch.where(covered, position, position.new_zeros(())).flatten(2)            # (B, 3, N)
    t, b, n = (v.flatten(2) for v in _tbn(normal, covered, noise))                   # (B, 3, N)
    ez = proj.new_tensor([0.0, 0.0, 1.0, 0.0]).expand(B, 1, 4)
    Q = torch.cat((proj[:, 0:1], -proj[:, 1:2], proj[:, 3:4], ez), dim=1)            # (B, 4, 4)
    Q3 = Q[:, :, :3]
    shift = torch.cat((Q[:, :3, 3:4], bias.view(B, 1, 1)), dim=1)                   # bias on the z row
    c0 = Q3 @ p + shift                                                              # (B, 4, N)
    r = radius.view(B, 1, 1)
    coef = torch.stack((c0, r * (Q3 @ t), r * (Q3 @ b), r * (Q3 @ n)), dim=2)       # (B, 4r, 4m, N)
    return coef.contiguous()


def _safe_pow(base: torch.Tensor, power: torch.Tensor) -> torch.Tensor:
    pos = base > 0
    eps2 = torch.finfo(base.dtype).eps ** 2
    bc = torch.where(pos, base.clamp_min(eps2), torch.ones_like(base))
    zero_val = (power == 0).to(base.dtype).expand_as(base)
    return torch.where(pos, bc ** power, zero_val)


# ----------------------------------------------------------------------------------------------
# fast path
# ----------------------------------------------------------------------------------------------

def _nearest_index(gx: torch.Tensor, gy: torch.Tensor, H: int, W: int) -> torch.Tensor:
    """GL_NEAREST + CLAMP_TO_EDGE texel of grid coordinates, as a flat row-major (top row 0) index.

    ``uv = ndc · 0.5 + 0.5`` (``ndc.y = −gy``); texel ``(floor(uv.x·W), floor(uv.y·H))`` from the bottom
    row, clamped. The index arithmetic runs in floating point (exact for images below 2^24 pixels in
    float32) and is converted to int64 once.
    """
    with torch.no_grad():  # piecewise constant: no gradient
        if H * W >= 2 ** 24 and gx.dtype != torch.float64:
            gx, gy = gx.double(), gy.double()
        tx = torch.mul(gx, 0.5).add_(0.5).mul_(W).floor_().clamp_(0, W - 1)
        ty = torch.mul(gy, -0.5).add_(0.5).mul_(H).floor_().clamp_(0, H - 1)
        return ty.mul_(-W).add_(tx).add_((H - 1) * W).long()


@torch.library.custom_op("ssao_torch::border_grid_sample", mutates_args=())
def _border_grid_sample(tex: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``grid_sample`` (bilinear, border, align_corners=False) of one ``(1, 1, H, W)`` texture at a
    ``(C, H, W, 2)`` grid. An opaque op for ``torch.compile``: inductor would otherwise decompose
    grid_sample into scalar gathers, which on the CPU is slower than ATen's vectorised kernel. Used
    only without autograd (the chunk's gradient comes from :class:`_ChunkOcclusion`)."""
    return F.grid_sample(tex.expand(grid.shape[0], 1, tex.shape[2], tex.shape[3]), grid, mode="bilinear",
                         padding_mode="border", align_corners=False)


@_border_grid_sample.register_fake
def _(tex, grid):
    return tex.new_empty(grid.shape[0], 1, grid.shape[1], grid.shape[2])


def _chunk_occlusion(A0, A1, A2, A3, tex, pz, radius, kh, H: int, W: int, range_check: str, lookup: str,
                     tau: float):
    """Σ over a chunk of samples of occluded · range for one view.

    A0..A3: ``(4, N)`` coefficient rows (see :func:`_coefficients`); tex: ``(1, 1, H, W)`` lookup z
    (background = z_bg); pz: ``(N,)`` pixel z; radius: 0-d; kh: ``(C, 4)`` homogeneous kernel.
    Returns ``(N,)``. Without autograd the temporaries are updated in place (same operations, same
    order, so the same numbers) to keep the number of full-size buffers small.
    """
    ip = not torch.is_grad_enabled() and not _compiling()
    C = kh.shape[0]
    if _compiling():  # elementwise form: inductor fuses it into the consumers (no (4, C, N) buffer)
        def row(Ar):
            return Ar[0] + kh[:, 1:2] * Ar[1] + kh[:, 2:3] * Ar[2] + kh[:, 3:4] * Ar[3]
        w = row(A2).clamp_min(_W_EPS)
        xy = (row(A0) / w, row(A1) / w)
        sz = row(A3)
    elif ip:  # one (4, C, N) buffer, four small GEMMs (a broadcast bmm is several times slower on CPU)
        out = kh.new_empty(4, C, A0.shape[-1])
        for r, Ar in enumerate((A0, A1, A2, A3)):
            torch.mm(kh, Ar, out=out[r])
        w = out[2].clamp_min_(_W_EPS)
        xy = out[:2].div_(w)                                     # (2, C, N) grid_sample coords
        sz = out[3]                                              # s.z + bias
    else:
        w = (kh @ A2).clamp_min(_W_EPS)
        xy = (kh @ A0 / w, kh @ A1 / w)
        sz = kh @ A3
    if lookup == "bilinear" and _compiling() and not torch.is_grad_enabled():
        zs = _border_grid_sample(tex, torch.stack(xy, dim=-1).view(C, H, W, 2)).view(C, -1)
    elif lookup == "bilinear":
        if ip:
            grid = xy.view(2, C, H, W).permute(1, 2, 3, 0)       # planar grid, strided view
        else:
            grid = torch.stack(xy, dim=-1).view(C, H, W, 2)
        zs = F.grid_sample(tex.expand(C, 1, H, W), grid, mode="bilinear", padding_mode="border",
                           align_corners=False).view(C, -1)
    else:
        zs = tex.reshape(-1).index_select(0, _nearest_index(xy[0], xy[1], H, W).reshape(-1)).view(C, -1)
    if tau == 0.0:
        occ = zs >= sz
    else:
        occ = torch.sigmoid((zs - sz) / (tau * radius))
    if range_check == "none":
        return occ.sum(0, dtype=zs.dtype)
    d = zs - pz
    d = d.abs_() if ip else d.abs()
    if range_check == "hard":
        if tau == 0.0:
            return (occ & (d < radius)).sum(0, dtype=zs.dtype)
        rng = torch.sigmoid((radius - d) / (tau * radius))
    else:  # smoothstep(0, 1, radius / |p.z − z_s|), exactly 1 where |p.z − z_s| <= radius
        if ip:
            x = torch.div(radius, d.clamp_min_(radius), out=d)
            s3 = torch.mul(x, -2.0).add_(3.0)
            rng = x.mul_(x).mul_(s3)
        else:
            x = radius / torch.maximum(d, radius)
            rng = x * x * (3.0 - 2.0 * x)
    if ip:
        return rng.mul_(occ).sum(0)
    return (rng * occ).sum(0)


def _chunk_backward_inplace(g, A0, A1, A2, A3, tex, pz, radius, kh, H, W, range_check, lookup, tau, needs):
    """The backward of :class:`_ChunkOcclusion` without autograd: the same formulas as its
    differentiable version (used under ``create_graph``), evaluated in place in fewer passes."""
    C, N = kh.shape[0], A0.shape[-1]
    out = kh.new_empty(4, C, N)
    for r, Ar in enumerate((A0, A1, A2, A3)):
        torch.mm(kh, Ar, out=out[r])
    valid = out[2] > _W_EPS
    w = out[2].clamp_min_(_W_EPS)
    xy = out[:2].div_(w)
    gx, gy, sz = xy[0], xy[1], out[3]
    if lookup == "bilinear":
        grid = xy.view(2, C, H, W).permute(1, 2, 3, 0)
        zs = F.grid_sample(tex.expand(C, 1, H, W), grid, mode="bilinear", padding_mode="border",
                           align_corners=False).view(C, N)
    else:
        idx = _nearest_index(gx, gy, H, W)
        zs = tex.reshape(-1).index_select(0, idx.reshape(-1)).view(C, N)
    G = g[None, :]
    dr = torch.zeros_like(radius)
    inv = 1.0 / (tau * radius) if tau > 0.0 else None
    if tau > 0.0:
        e = zs - sz
        occ = torch.mul(e, inv).sigmoid_()
    else:
        occ = zs >= sz
    dzs = dpz = None
    rng = None
    if range_check != "none":
        d = zs - pz
        sgn = torch.sign(d)
        ad = d.abs_()
        if range_check == "hard":
            if tau == 0.0:
                rng = (ad < radius).to(zs.dtype)
            else:
                rng = torch.sub(radius, ad).mul_(inv).sigmoid_()
                t = torch.ops.aten.sigmoid_backward(G * occ, rng)        # drng · rng (1 − rng)
                dr = dr + (t * ad).sum() * inv / radius
                dzs = t.mul_(sgn).mul_(-inv)
        else:
            m = ad.clamp_min_(radius)
            x = torch.div(radius, m)
            rng = x.mul(-2.0).add_(3.0).mul_(x).mul_(x)                 # x² (3 − 2x)
            q = torch.rsub(x, 1.0).mul_(x).mul_(6.0).div_(m)            # d rng / d radius
            t = (G * occ).mul_(q)
            dr = dr + t.sum()
            dzs = t.mul_(x).mul_(sgn).neg_()
        if dzs is not None:
            dpz = -dzs.sum(0)
    de = None
    if tau > 0.0:
        docc = G.expand(C, N) if rng is None else G * rng
        de = torch.ops.aten.sigmoid_backward(docc, occ)
        dr = dr - (de * e).sum() * inv / radius
        de.mul_(inv)
        dzs = de if dzs is None else dzs.add_(de)
    if dzs is None:
        return (None,) * 8
    need_tex = needs[4]
    dX = dY = dWr = None
    if lookup == "bilinear":
        gi, gg = torch.ops.aten.grid_sampler_2d_backward(
            dzs.view(C, 1, H, W), tex.expand(C, 1, H, W), grid, 0, 1, False, [need_tex, True])
        dtex = gi.sum(0, keepdim=True) if need_tex else None
        gg = gg.view(C, N, 2)
        dX = torch.div(gg[..., 0], w)
        dY = torch.div(gg[..., 1], w)
        dWr = (dX * gx).addcmul_(dY, gy).mul_(valid)                    # minus d / d w
    else:
        dtex = tex.new_zeros(tex.numel()).index_add_(0, idx.reshape(-1), dzs.reshape(-1)).view_as(tex) \
            if need_tex else None
    khT = kh.t().contiguous()
    nkhT = -khT                                                          # signs folded into (4, C)
    dA = [None if dX is None else khT @ dX, None if dY is None else khT @ dY,
          None if dWr is None else nkhT @ dWr, None if de is None else nkhT @ de]
    dA = [None if (t is None or not needs[i]) else t for i, t in enumerate(dA)]
    dkh = None
    if needs[7]:
        dkh = torch.zeros_like(kh)
        for dRow, Ar, sgn_ in ((dX, A0, 1.0), (dY, A1, 1.0), (dWr, A2, -1.0), (de, A3, -1.0)):
            if dRow is not None:
                dkh = dkh + sgn_ * (dRow @ Ar.t())
    return (*dA, dtex, dpz if needs[5] else None, dr if needs[6] else None, dkh)


class _ChunkOcclusion(torch.autograd.Function):
    """:func:`_chunk_occlusion` with a hand-derived backward that recomputes the chunk.

    Nothing of size ``chunk · N`` is kept between forward and backward (memory ``O(B·H·W·chunk)``).
    The backward is written with differentiable torch ops (the lookup's gradient through
    ``grid_sampler_2d_backward``, which has its own derivative), so double backward
    (``create_graph=True``) works as well.
    """

    @staticmethod
    def forward(ctx, A0, A1, A2, A3, tex, pz, radius, kh, H, W, range_check, lookup, tau):
        ctx.save_for_backward(A0, A1, A2, A3, tex, pz, radius, kh)
        ctx.settings = (H, W, range_check, lookup, tau)
        return _chunk_occlusion(A0, A1, A2, A3, tex, pz, radius, kh, H, W, range_check, lookup, tau)

    @staticmethod
    def backward(ctx, g):
        A0, A1, A2, A3, tex, pz, radius, kh = ctx.saved_tensors
        H, W, range_check, lookup, tau = ctx.settings
        C = kh.shape[0]
        none = (None,) * 5
        if tau == 0.0 and range_check != "smooth":
            return (None,) * 8 + none                          # piecewise constant: zero gradient
        if not torch.is_grad_enabled():                        # plain backward: the in-place version
            return _chunk_backward_inplace(g, A0, A1, A2, A3, tex, pz, radius, kh, H, W, range_check, lookup,
                                           tau, ctx.needs_input_grad) + none
        X, Y, Wr, sz = kh @ A0, kh @ A1, kh @ A2, kh @ A3
        w = Wr.clamp_min(_W_EPS)
        gx, gy = X / w, Y / w
        if lookup == "bilinear":
            grid = torch.stack((gx, gy), dim=-1).view(C, H, W, 2)
            zs = F.grid_sample(tex.expand(C, 1, H, W), grid, mode="bilinear", padding_mode="border",
                               align_corners=False).view(C, -1)
        else:
            idx = _nearest_index(gx, gy, H, W)
            zs = tex.reshape(-1)[idx]
        G = g[None, :]
        e = zs - sz
        if tau > 0.0:
            inv = 1.0 / (tau * radius)
            occ = torch.sigmoid(e * inv)
        else:
            occ = (e >= 0).to(zs.dtype)
        dzs = None
        dsz = None
        dr = torch.zeros_like(radius)
        dpz = None
        rng = 1.0
        if range_check != "none":
            d = zs - pz
            ad = d.abs()
            if range_check == "hard":
                if tau == 0.0:
                    rng = (ad < radius).to(zs.dtype)
                    drng_dad = drng_dr = None
                else:
                    rng = torch.sigmoid((radius - ad) * inv)
                    s_ = rng * (1.0 - rng) * inv
                    drng_dad, drng_dr = -s_, s_ * ad / radius
            else:
                m = torch.maximum(ad, radius)
                x = radius / m
                rng = x * x * (3.0 - 2.0 * x)
                dx = 6.0 * x * (1.0 - x) / m                     # 0 where |d| <= radius (x = 1)
                drng_dad, drng_dr = -dx * x, dx
            if drng_dad is not None:
                drng = G * occ
                dd = drng * drng_dad * torch.sign(d)
                dzs = dd
                dpz = -dd.sum(0)
                dr = dr + (drng * drng_dr).sum()
        if tau > 0.0:
            docc = G * rng
            de = docc * occ * (1.0 - occ)
            dr = dr - (de * e).sum() * inv / radius
            de = de * inv
            dzs = de if dzs is None else dzs + de
            dsz = -de
        if dzs is None:
            return (None,) * 8 + none
        need_tex = ctx.needs_input_grad[4]
        if lookup == "bilinear":
            gi, gg = torch.ops.aten.grid_sampler_2d_backward(
                dzs.reshape(C, 1, H, W), tex.expand(C, 1, H, W), grid, 0, 1, False, [need_tex, True])
            dtex = gi.sum(0, keepdim=True) if need_tex else None
            gg = gg.view(C, -1, 2)
            dgx, dgy = gg[..., 0], gg[..., 1]
            valid = (Wr > _W_EPS).to(zs.dtype)
            dX, dY = dgx / w, dgy / w
            dWr = -(dX * gx + dY * gy) * valid
        else:
            dtex = tex.new_zeros(tex.numel()).index_add(0, idx.reshape(-1), dzs.reshape(-1)).view_as(tex) \
                if need_tex else None
            dX = dY = dWr = None
        khT = kh.t()
        mmT = lambda dRow: None if dRow is None else khT @ dRow
        dA = [mmT(dX), mmT(dY), mmT(dWr), mmT(dsz)]
        dkh = None
        if ctx.needs_input_grad[7]:
            dkh = torch.zeros_like(kh)
            for dRow, Ar in zip((dX, dY, dWr, dsz), (A0, A1, A2, A3)):
                if dRow is not None:
                    dkh = dkh + dRow @ Ar.t()
        dA = [None if (t is None or not ctx.needs_input_grad[i]) else t for i, t in enumerate(dA)]
        return (*dA, dtex, dpz if ctx.needs_input_grad[5] else None,
                dr if ctx.needs_input_grad[6] else None, dkh) + none


#: how gradients of the chunked loop are computed: "analytic" (:class:`_ChunkOcclusion`) or
#: "checkpoint" (``torch.utils.checkpoint`` of :func:`_chunk_occlusion`); tests compare the two.
_BACKWARD = "analytic"


def _occlusion_sum(position, normal, proj, radius, bias, kernel, noise, range_check, lookup, tau, covered,
                   depth, chunk):
    """``(B, H, W)`` Σ_k occluded · range (background pixels: whatever, masked by the caller)."""
    B, _, H, W = position.shape
    S = kernel.shape[0]
    chunk = _check_chunk(chunk, S, H * W, position.device)
    A = _coefficients(position, normal, covered, noise, proj, radius, bias)          # (B, 4, 4, N)
    tex_z = position[:, 2:3] if depth is None else -depth
    z_bg = _background_z(position, tex_z, covered, radius, bias, kernel)
    tex = torch.where(covered, tex_z, z_bg)
    # background pixels are masked at the end; keep their values finite so that no NaN/inf of an
    # unused background entry can reach a gradient (0 · NaN)
    pz = torch.where(covered[:, 0], position[:, 2], position.new_zeros(())).flatten(1)
    kh = torch.cat((kernel.new_ones(S, 1), kernel), dim=1)
    # checkpointing (recompute in backward) keeps memory O(B·H·W·chunk); torch.func transforms do
    # not support it, so under them the graph is kept whole (memory O(B·H·W·S)).
    need_grad = torch.is_grad_enabled() and not _in_functorch() and any(
        x.requires_grad for x in (A, tex, pz, radius, kh))
    # split once (unbind), not per chunk: indexing inside the loop would make autograd zero-fill a
    # full-size gradient buffer for every chunk
    rows = [t.unbind(0) for t in A.unbind(1)]                                        # [r][b] (4, N)
    texs, pzs, radii = tex.unbind(0), pz.unbind(0), radius.unbind(0)
    khs = kh.split(chunk)
    views = []
    for bi in range(B):
        acc = None
        for khc in khs:
            args = (rows[0][bi], rows[1][bi], rows[2][bi], rows[3][bi], texs[bi][None], pzs[bi], radii[bi], khc,
                    H, W, range_check, lookup, tau)
            if need_grad and _BACKWARD == "analytic":
                part = _ChunkOcclusion.apply(*args)
            elif need_grad:
                part = checkpoint(_chunk_occlusion, *args, use_reentrant=False)
            else:
                part = _chunk_occlusion(*args)
            acc = part if acc is None else acc + part
        views.append(acc)
    return torch.stack(views).view(B, H, W)


def ssao(position: torch.Tensor, normal: torch.Tensor, proj: torch.Tensor, radius=0.5, bias=0.025, power=1.0, *,
         samples: int = 64, kernel: torch.Tensor | None = None, noise: torch.Tensor | None = None, seed: int = 0,
         kernel_shape: str = "hemisphere", range_check: str = "smooth", lookup: str = "bilinear", tau: float = 0.0,
         mask: torch.Tensor | None = None, depth: torch.Tensor | None = None, chunk: int | None = None,
         return_occlusion: bool = False):
    """Screen-space ambient occlusion of a view-space G-buffer (see the module docstring).

    Args:
        position: ``(B, 3, H, W)`` view-space positions (OpenGL, ``z < 0`` in front of the camera),
            world units. Must be finite on covered pixels.
        normal: ``(B, 3, H, W)`` view-space normals (normalised here; non-zero on covered pixels).
        proj: ``(4, 4)``, ``(1, 4, 4)`` or ``(B, 4, 4)`` OpenGL perspective projection (column
            vectors), the one the G-buffer was rendered with.
        radius: sampling radius in world units, ``> 0``; a float, ``()`` or ``(B,)`` tensor (grad ok).
        bias: depth bias in world units (any finite value; the shader default 0.025); float/``()``/``(B,)``.
        power: exponent on ``1 − occlusion``, ``>= 0``; float/``()``/``(B,)``.
        samples: kernel size ``S >= 1`` when ``kernel`` is generated.
        kernel: optional ``(S, 3)`` tangent-space offsets in radii (overrides ``samples``/``kernel_shape``).
        noise: optional ``(4, 4, 3)`` rotation tile; pixel (i, j) uses ``noise[i % 4, j % 4]``.
        seed: int seed for the generated kernel and noise.
        kernel_shape: ``"hemisphere"`` (LearnOpenGL) or ``"sphere"`` (Crytek).
        range_check: ``"none"``, ``"hard"`` or ``"smooth"``.
        lookup: ``"nearest"`` (GL_NEAREST, exact shader) or ``"bilinear"`` (grid_sample, border).
        tau: sigmoid temperature **relative to radius** (dimensionless, ``>= 0``); 0 = exact hard steps.
            A setting, not differentiated.
        mask: optional ``(B, 1, H, W)`` bool coverage; default ``position.z < 0``.
        depth: optional ``(B, 1, H, W)`` linear view depth (``−z``, as :attr:`GBuffer.depth`); when
            given the sample depth ``z_s = −depth(uv)`` is looked up in it instead of ``position.z``
            (use :func:`position_from_depth` to rebuild positions from depth alone).
        chunk: samples per chunk (memory ``O(B·H·W·chunk)``); default ``max(threads, 2^20 / (H·W))``
            on the CPU, ``2^24 / (H·W)`` on other devices.
        return_occlusion: also return ``(B, 1, H, W)`` ``Σ occluded · range`` (0 on background).

    Returns:
        ``(B, 1, H, W)`` ambient-occlusion factor in ``[0, 1]`` (1 = unoccluded, background 1), in
        ``position``'s dtype and device; with ``return_occlusion`` the pair ``(ao, occlusion)``.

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
        chunk·H·W·14·s`` bytes without a graph) above :func:`ssao_torch._checks.memory_limit`
        (``$SSAO_TORCH_MAX_BYTES``).

    >>> import torch
    >>> from ssao_torch.conventions import perspective
    >>> P = perspective(torch.tensor([60.0]), 1.0, 0.1, 10.0)
    >>> pos = torch.zeros(1, 3, 8, 8); pos[:, 2] = -2.0            # a wall facing the camera
    >>> nrm = torch.zeros(1, 3, 8, 8); nrm[:, 2] = 1.0
    >>> ao = ssao(pos, nrm, P, radius=0.3, samples=16, lookup="nearest")
    >>> ao.shape, bool((ao == 1).all())                                 # flat: no occlusion
    (torch.Size([1, 1, 8, 8]), True)
    """
    out_dtype = position.dtype if isinstance(position, torch.Tensor) else None
    (position, normal, proj, radius, bias, power, kernel, noise, range_check, lookup, tau, covered,
     depth) = _prepare(position, normal, proj, radius, bias, power, samples, kernel, noise, seed, kernel_shape,
                       range_check, lookup, tau, mask, depth, chunk=chunk)
    if isinstance(return_occlusion, torch.Tensor) or not isinstance(return_occlusion, bool):
        raise TypeError(f"return_occlusion: expected a bool, got {type(return_occlusion).__name__}")
    S = kernel.shape[0]
    occ = _occlusion_sum(position, normal, proj, radius, bias, kernel, noise, range_check, lookup, tau, covered,
                         depth, chunk)
    ao = _safe_pow(1.0 - occ / S, power.view(-1, 1, 1))
    cov = covered[:, 0]
    ao = torch.where(cov, ao, torch.ones_like(ao))[:, None].to(out_dtype)
    if return_occlusion:
        return ao, torch.where(cov, occ, torch.zeros_like(occ))[:, None].to(out_dtype)
    return ao


# ----------------------------------------------------------------------------------------------
# slow reference: a per-pixel, per-sample Python loop of the same semantics (float64)
# ----------------------------------------------------------------------------------------------

def ssao_reference(position, normal, proj, radius=0.5, bias=0.025, power=1.0, *, samples: int = 64, kernel=None,
                   noise=None, seed: int = 0, kernel_shape: str = "hemisphere", range_check: str = "smooth",
                   lookup: str = "nearest", tau: float = 0.0, mask=None, depth=None):
    """The semantics of :func:`ssao` as a plain Python loop over pixels and samples (float64; slow).

    Same arguments and conventions as :func:`ssao`; returns ``(ao, occlusion)``, both
    ``(B, 1, H, W)`` float64 CPU tensors. Meant for tests on small images (it runs about
    ``10^5`` samples per second).
    """
    (position, normal, proj, radius, bias, power, kernel, noise, range_check, lookup, tau, covered,
     depth) = _prepare(position, normal, proj, radius, bias, power, samples, kernel, noise, seed, kernel_shape,
                       range_check, lookup, tau, mask, depth)
    B, _, H, W = position.shape
    tex_t = position[:, 2:3] if depth is None else -depth
    z_bgs = _background_z(position, tex_t, covered, radius, bias, kernel).reshape(-1).tolist()
    dbl = lambda x: x.detach().to("cpu", torch.float64)
    pos, nrm, P, cov = dbl(position).tolist(), dbl(normal).tolist(), dbl(proj).tolist(), covered.cpu().tolist()
    texz = dbl(tex_t).tolist()
    K, NZ = dbl(kernel).tolist(), dbl(noise).tolist()
    rad, bia, pw = dbl(radius).tolist(), dbl(bias).tolist(), dbl(power).tolist()
    S = len(K)
    sig = lambda x: 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))
    ao = torch.ones(B, 1, H, W, dtype=torch.float64)
    occ_out = torch.zeros(B, 1, H, W, dtype=torch.float64)

    def norm3(v):
        return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])

    def dot3(a, c):
        return a[0] * c[0] + a[1] * c[1] + a[2] * c[2]

    for b in range(B):
        r_, b_, z_bg = rad[b], bia[b], z_bgs[b]
        tex = [[texz[b][0][i][j] if cov[b][0][i][j] else z_bg for j in range(W)] for i in range(H)]

        def fetch(row, col):
            return tex[row][col]

        for i in range(H):
            for j in range(W):
                if not cov[b][0][i][j]:
                    continue
                p = [pos[b][c][i][j] for c in range(3)]
                n = [nrm[b][c][i][j] for c in range(3)]
                ln = norm3(n)
                n = [x / ln for x in n]
                rv = NZ[i % 4][j % 4]
                lr2 = dot3(rv, rv)
                rh = [x / math.sqrt(lr2) for x in rv] if lr2 > 0 else [0.0, 0.0, 0.0]
                d = dot3(rh, n)
                t = [rh[c] - n[c] * d for c in range(3)]
                lt2 = dot3(t, t)
                if lt2 > _GS_EPS2:
                    t = [x / math.sqrt(lt2) for x in t]
                else:
                    a = [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0]
                    da = dot3(a, n)
                    f = [a[c] - n[c] * da for c in range(3)]
                    lf = norm3(f)
                    t = [x / lf for x in f]
                bt = [n[1] * t[2] - n[2] * t[1], n[2] * t[0] - n[0] * t[2], n[0] * t[1] - n[1] * t[0]]
                total = 0.0
                for k in K:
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
                    total += o * rc
                occ_out[b, 0, i, j] = total
                base = 1.0 - total / S
                ao[b, 0, i, j] = (max(base, torch.finfo(torch.float64).eps ** 2) ** pw[b]) if base > 0 else \
                    (1.0 if pw[b] == 0 else 0.0)
    return ao, occ_out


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

def _inv_softplus(x: torch.Tensor) -> torch.Tensor:
    """``softplus⁻¹(x) = x + log(−expm1(−x))`` for ``x > 0``."""
    return x + torch.log(-torch.expm1(-x))


class SSAO(nn.Module):
    """:func:`ssao` with ``radius``, ``bias`` and ``power`` as learnable, positive parameters.

    Parametrisation: ``radius = softplus(raw_radius)``, ``bias = softplus(raw_bias)``,
    ``power = softplus(raw_power)`` (``softplus(x) = log(1 + eˣ)``), so any real raw value gives a
    strictly positive setting; the raw parameters are initialised with ``softplus⁻¹`` of the given
    values (which must therefore be ``> 0``; use e.g. ``bias=1e-4`` for "almost no bias"). A float
    gives a scalar parameter shared by all views, a ``(B,)`` tensor one value per view.

    The kernel and noise are buffers (``kernel``: ``(S, 3)``, ``noise``: ``(4, 4, 3)``) generated
    from ``samples``/``kernel_shape``/``seed`` unless given (generated ones are float64, cast to the
    input's dtype in forward); the other settings are stored as-is. ``dtype`` is the parameters'
    dtype; radius/bias/power are cast to the input's dtype in forward.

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
    """

    def __init__(self, radius=0.5, bias=0.025, power=1.0, *, samples: int = 64, kernel=None, noise=None,
                 seed: int = 0, kernel_shape: str = "hemisphere", range_check: str = "smooth",
                 lookup: str = "bilinear", tau: float = 0.0, chunk: int | None = None, dtype=torch.float32):
        super().__init__()
        check_choice(kernel_shape, "kernel_shape", KERNEL_SHAPES)
        check_choice(range_check, "range_check", RANGE_CHECKS)
        check_choice(lookup, "lookup", LOOKUPS)
        self.tau = _check_tau(tau)
        self.kernel_shape, self.range_check, self.lookup = kernel_shape, range_check, lookup
        self.seed = _check_seed(seed)
        if chunk is not None:
            _check_chunk(chunk, 1, 1)
        self.chunk = chunk
        for name, v in (("radius", radius), ("bias", bias), ("power", power)):
            if isinstance(v, bool) or not isinstance(v, (int, float, torch.Tensor)):
                raise TypeError(f"{name}: expected a float or a tensor of shape () or (B,), got {type(v).__name__}")
            t = torch.as_tensor(v, dtype=dtype).detach().clone() if not isinstance(v, torch.Tensor) \
                else v.detach().to(dtype).clone()
            if t.dim() > 1:
                raise ValueError(f"{name}: expected shape () or (B,), got {tuple(t.shape)}")
            check_positive(t, name)
            self.register_parameter(f"raw_{name}", nn.Parameter(_inv_softplus(t)))
        # generated buffers are kept in float64 (the generator's precision) and cast to the input's
        # dtype in forward, so the Module matches ssao(..., seed=seed) in every dtype
        if kernel is None:
            kernel = make_kernel(_check_samples(samples), self.seed, kernel_shape, dtype=torch.float64)
        else:
            check_shape(kernel, "kernel", ("S", 3), floating=True)
            if kernel.shape[0] < 1:
                raise ValueError(f"kernel: expected at least 1 sample (S >= 1), got shape {tuple(kernel.shape)}")
            check_finite(kernel, "kernel")
        if noise is None:
            noise = noise_tile(self.seed, dtype=torch.float64)
        else:
            check_shape(noise, "noise", (4, 4, 3), floating=True)
            check_finite(noise, "noise")
        self.register_buffer("kernel", kernel.detach().clone())
        self.register_buffer("noise", noise.detach().clone())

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

    def extra_repr(self) -> str:
        return (f"samples={self.samples}, kernel_shape={self.kernel_shape!r}, range_check={self.range_check!r}, "
                f"lookup={self.lookup!r}, tau={self.tau}, seed={self.seed}")

    def forward(self, x, normal=None, proj=None, *, mask=None, depth=None):
        from .gbuffer import GBuffer

        if isinstance(x, GBuffer):
            if normal is not None:
                raise ValueError("normal: expected None when a GBuffer is given (its normal is used)")
            if proj is None:
                if x.camera is None:
                    raise ValueError("proj: expected a projection matrix, got None and a GBuffer without a camera")
                proj = x.camera.proj
            position, normal = x.position, x.normal
            mask = x.mask if mask is None else mask
        else:
            position = x
            if normal is None or proj is None:
                raise ValueError("normal/proj: expected tensors when position is given as a tensor, got None")
        dt = compute_dtype(position.dtype) if isinstance(position, torch.Tensor) else None
        kern = self.kernel.to(device=position.device, dtype=dt) if dt is not None else self.kernel
        nz = self.noise.to(device=position.device, dtype=dt) if dt is not None else self.noise
        return ssao(position, normal, proj, self.radius.to(dt) if dt else self.radius,
                    self.bias.to(dt) if dt else self.bias, self.power.to(dt) if dt else self.power,
                    kernel=kern, noise=nz, range_check=self.range_check, lookup=self.lookup, tau=self.tau,
                    mask=mask, depth=depth, chunk=self.chunk)
