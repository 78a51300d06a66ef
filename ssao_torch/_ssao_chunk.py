"""The chunk kernel of :func:`ssao_torch.ssao.ssao` (private): Σ over a chunk of samples of
``occluded · range`` for the pixels of one tile, its two hand-derived backwards, and the loop over
views, tiles and chunks.

Inputs of a chunk (see :func:`ssao_torch.ssao._coefficients`): the four ``(4, N)`` coefficient
rows ``A0..A3`` of a tile of ``N`` pixels of one view (rows: grid x, grid y, clip w, biased view z;
columns: the homogeneous kernel coordinate), the view's ``(1, 1, H, W)`` lookup texture ``tex``
(background = ``z_bg``), the ``(N,)`` pixel z ``pz``, the 0-d ``radius`` and the ``(C, 4)``
homogeneous kernel rows ``kh``. A view is split into tiles of ``tile`` pixels (every pixel's sum
depends only on its own columns); the view-level Functions below loop over the tiles and write
each tile's columns of the view's outputs, Jacobians and gradients in place.

Every path — the forward, the in-place backward and the differentiable backward (the one used
under ``create_graph``) — projects the chunk and looks its depths up through the one helper
:func:`_project_and_lookup`; the three differ only in how they evaluate it (fused elementwise
under ``torch.compile``, in place without a graph, or with autograd ops).

How gradients of a chunk are computed is the ``backward`` argument of :func:`occlusion_sums`:
``"analytic"`` (:class:`_ViewRecompute`: recompute the chunks in backward with the hand-derived
formulas; nothing of size ``chunk · tile`` is kept) or ``"checkpoint"`` (``torch.utils.checkpoint``
of the forward: autograd's own derivative of the same recomputation; the tests compare the two).
With ``"analytic"`` and no gradient needed for the texture, :class:`_ViewOcclusion` runs all chunks
of a view in one Function whose forward also accumulates the per-pixel Jacobian
(:func:`_chunk_forward_jacobian`) and, when the kernel or the weights need gradients, keeps the
per-sample one (:class:`_SampleJacobian`, within :data:`_SAMPLE_JACOBIAN_MAX_BYTES`), so the plain
backward does not recompute.
In forward mode (``torch.func.jacfwd`` / ``jvp``, ``forward_ad``) with tangents only on the
coefficients, pixel z and radius, :class:`_ViewOcclusionJvp` runs the same forward and returns the
tangent ``J · t`` from that per-pixel Jacobian (about one forward per Jacobian instead of a
forward-mode pass through the whole graph per parameter).
On the CPU with :func:`ssao_torch._numba.enabled` and no graph of the backward to record (no
``create_graph``, outside ``torch.func`` and ``torch.compile``), the plain backward of
:class:`_ViewRecompute` and the Jacobians of :class:`_ViewOcclusion`'s forward come from one
fused Numba kernel per view (:mod:`ssao_torch._ssao_numba`). ``ssao()`` hands its coefficients
over as their factors (a :class:`Product`, ``A = M · X``): where that kernel takes the G-buffer
backward, :class:`_ViewRecomputeProduct` lets it contract the coefficient gradient with the
factors per tile; every other path takes the product. :class:`_ViewRecompute`'s forward
values come from the kernels' values pass (:func:`_view_sums`); :class:`_ViewOcclusion` takes its values from
the same kernel pass as its Jacobians (no second pass over the samples; equal to the no-grad
forward's to rounding — bit for bit at τ = 0 with a hard or no range check and no weights, where
every term is 0 or 1; for finite inputs: with ``validate=False`` a non-finite pixel's value may
differ). The torch paths here are the reference (``SSAO_TORCH_NUMBA=0``, CUDA,
double backward, ``torch.func``, ``torch.compile``).
Optional per-sample weights ``wk`` weight each sample's ``occluded · range`` in the sum.
Under ``torch.compile`` without a graph a view of several tiles is one opaque op
(:func:`_occlusion_sums_opaque`: an eager loop over tiles of a separately compiled chunk), a view
of one tile is traced whole; with a graph, whole views (the ``fused`` elementwise form of
:func:`_project_and_lookup`, which inductor fuses).
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from . import _numba
from ._checks import check_choice, constant_result, memory_limit
from ._math import finite_grid

__all__ = ["BACKWARDS", "Product", "occlusion_sums"]

#: the ways gradients of the chunked loop are computed (see the module docstring)
BACKWARDS = ("analytic", "checkpoint")

_W_EPS = 1e-6          # minimum clip w of a sample (eye-plane guard)

#: ATen CPU capabilities whose vectorised ``grid_sample`` rounds as the Numba kernels do (with FMA);
#: under others (``ATEN_CPU_CAPABILITY=default``, CPUs without AVX2) the torch path runs
_FMA_CAPABILITIES = frozenset({"AVX2", "AVX512"})
#: whether this process's ATen kernels are those (fixed at start-up), read once for the decision
#: :func:`_kernels_may_run` makes while ``torch.compile`` traces
_ATEN_FMA = torch.backends.cpu.get_cpu_capability() in _FMA_CAPABILITIES


class _LazyKernels:
    """:mod:`ssao_torch._ssao_numba`, imported on first use (``import ssao_torch`` does not import
    Numba); :meth:`usable` answers ``False`` under ``torch.compile`` or with Numba off before
    importing anything."""

    @staticmethod
    def usable(*tensors, in_transforms: bool = False) -> bool:
        if _numba.in_compiled_region() or not _numba.enabled():
            return False
        return _LazyKernels._module().usable(*tensors, in_transforms=in_transforms)

    @staticmethod
    @functools.cache
    def _module():
        from . import _ssao_numba as mod

        return mod

    def __getattr__(self, name):
        return getattr(_LazyKernels._module(), name)


_ssao_numba = _LazyKernels()


def _kernels_may_run(x: torch.Tensor) -> bool:
    """True if the Numba kernels could run at run time on tensors like ``x`` (CPU, float32/float64,
    ``SSAO_TORCH_NUMBA`` not ``0``, ATen's FMA kernels): asked while ``torch.compile`` traces, where
    :meth:`_LazyKernels.usable` is ``False``; nothing here imports Numba or breaks the graph. The
    opaque op that acts on it checks :meth:`_LazyKernels.usable` again when it runs."""
    return x.device.type == "cpu" and x.dtype in (torch.float32, torch.float64) and _ATEN_FMA and _numba.switched_on()


def _compiling() -> bool:
    return torch.compiler.is_compiling()


def _in_functorch() -> bool:
    """True inside a ``torch.func`` transform (vmap, grad, jacrev, ...)."""
    return not _compiling() and torch._C._functorch.peek_interpreter_stack() is not None


def _has_tangent(x: torch.Tensor | None) -> bool:
    """True if ``x`` carries a forward-mode tangent at the current level (``torch.func.jvp`` /
    ``jacfwd``, or a :mod:`torch.autograd.forward_ad` dual tensor)."""
    return x is not None and torch.autograd.forward_ad.unpack_dual(x).tangent is not None


def _no_reverse_transform() -> bool:
    """True unless a reverse-mode ``torch.func`` transform (grad, vjp, jacrev) is active: the
    forward-mode Function's generated vmap rule does not compose with one (torch 2.13)."""
    stack = torch._C._functorch.get_interpreter_stack()
    grad = torch._C._functorch.TransformType.Grad
    return stack is None or all(i.key() != grad for i in stack)


def _vmap_batched(x: torch.Tensor | None) -> bool:
    """True if the primal of ``x`` is batched by a ``torch.func.vmap`` level (tangents excluded)."""
    fc = torch._C._functorch
    while x is not None and fc.is_functorch_wrapped_tensor(x):
        if fc.is_batchedtensor(x):
            return True
        x = fc.get_unwrapped(x)
    return False


# ----------------------------------------------------------------------------------------------
# projection and lookup (the one helper of the forward and both backwards)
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
        # nan_to_num_: a NaN coordinate (non-finite input with validate=False) reads texel 0, not out of range
        tx = torch.mul(gx, 0.5).add_(0.5).mul_(W).floor_().nan_to_num_(0.0).clamp_(0, W - 1)
        ty = torch.mul(gy, -0.5).add_(0.5).mul_(H).floor_().nan_to_num_(0.0).clamp_(0, H - 1)
        return ty.mul_(-W).add_(tx).add_((H - 1) * W).long()


@torch.library.custom_op("ssao_torch::border_grid_sample", mutates_args=())
def _border_grid_sample(tex: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """``grid_sample`` (bilinear, border, align_corners=False) of one ``(1, 1, H, W)`` texture at a
    ``(C, 1, N, 2)`` grid. An opaque op for ``torch.compile``: inductor would otherwise decompose
    grid_sample into scalar gathers, which on the CPU is slower than ATen's vectorised kernel. Used
    only without autograd (the chunk's gradient comes from :class:`_ViewRecompute`)."""
    return F.grid_sample(tex.expand(grid.shape[0], 1, tex.shape[2], tex.shape[3]), grid, mode="bilinear",
                         padding_mode="border", align_corners=False)


@_border_grid_sample.register_fake
def _(tex, grid):
    return tex.new_empty(grid.shape[0], 1, grid.shape[1], grid.shape[2])


def _fmask(op, a, b, out: torch.Tensor | None = None) -> torch.Tensor:
    """``op(a, b)`` (``torch.ge`` / ``lt`` / ``gt``) as a float 0/1 mask in ``a``'s dtype, into ``out``
    (which may be ``a`` itself) or a new tensor. The in-place paths multiply by it instead of a bool
    mask + ``torch.where``: the same numbers for finite operands, and on the CPU a float compare
    plus a multiply is several times faster than a bool compare plus a select."""
    return op(a, b, out=torch.empty_like(a) if out is None else out)


def _lookup_backward(dzs: torch.Tensor, tex: torch.Tensor, grid: torch.Tensor, need_tex: bool):
    """The bilinear lookup's backward against ``dzs (C, N)``: ``(d tex (1, 1, H, W) or None,
    d grid (C, N, 2))``. With the texture's gradient the chunk's rows are split into ``G`` batches
    (``G`` = the threads dividing ``C``: the CPU kernel parallelises over the batch only), so the
    gradient is ``G`` images summed, not ``C`` of them (a chunk covers a tile of the pixels);
    without it the chunk is the batch."""
    C, N = dzs.shape
    grid = finite_grid(grid)           # ATen's backward crashes at a NaN coordinate (validate=False input)
    if need_tex:
        G = _lookup_groups(C, str(dzs.device))
        gi, gg = torch.ops.aten.grid_sampler_2d_backward(
            dzs.reshape(G, 1, C // G, N), tex.expand(G, 1, tex.shape[2], tex.shape[3]),
            grid.transpose(0, 1).reshape(G, C // G, N, 2), 0, 1, False, [True, True])
        return (gi if G == 1 else gi.sum(0, keepdim=True)), gg.view(C, N, 2)
    _, gg = torch.ops.aten.grid_sampler_2d_backward(
        dzs.reshape(C, 1, 1, N), tex.expand(C, 1, tex.shape[2], tex.shape[3]), grid, 0, 1, False, [False, True])
    return None, gg.view(C, N, 2)


@constant_result
def _num_threads() -> int:
    """``torch.get_num_threads()``, read as a constant under ``torch.compile`` (it is not traceable)."""
    return torch.get_num_threads()


def _lookup_groups(C: int, device: str) -> int:
    """Batches of the texture-gradient lookup backward: the largest divisor of ``C`` up to the
    thread count on the CPU, 1 elsewhere (a GPU kernel parallelises over every point)."""
    if not device.startswith("cpu"):
        return 1
    G = max(1, min(C, _num_threads()))
    while C % G:
        G -= 1
    return G


class _Projected(NamedTuple):
    """One chunk projected and looked up; every tensor ``(C, N)`` unless noted."""

    w: torch.Tensor                    # clip w, clamped to >= _W_EPS
    gx: torch.Tensor                   # grid_sample x (= ndc x)
    gy: torch.Tensor                   # grid_sample y (= −ndc y)
    sz: torch.Tensor                   # the sample's view z + bias
    zs: torch.Tensor                   # the looked-up view z
    grid: torch.Tensor | None          # (C, 1, N, 2) grid (bilinear), else None
    idx: torch.Tensor | None           # (C, N) flat texel index (nearest), else None
    valid: torch.Tensor | None         # clip w > _W_EPS before the clamp (when asked for): bool, float 0/1 in place


#: how :func:`_project_and_lookup` evaluates: "fused" (elementwise, for inductor), "inplace" (no
#: graph: one (4, C, N) buffer, four GEMMs, in-place divides), "graph" (autograd ops)
_MODES = ("fused", "inplace", "graph")


def _project_and_lookup(A0, A1, A2, A3, tex, kh, H: int, W: int, lookup: str, mode: str,
                        want_valid: bool = False) -> _Projected:
    """Project a chunk of samples (``c = Σ_m kh[:, m] A[:, m]``, the perspective divide with the
    eye-plane guard) and look their depths up in ``tex`` (``lookup``: ``"bilinear"`` grid_sample
    with border padding, or ``"nearest"`` GL texel). ``mode`` is one of :data:`_MODES`; all give
    the same numbers up to the rounding of the fused form."""
    C, N = kh.shape[0], A0.shape[-1]
    bilinear = lookup == "bilinear"
    valid = None
    if mode == "fused":  # elementwise form: inductor fuses it into the consumers (no (4, C, N) buffer)
        def row(Ar):
            return Ar[0] + kh[:, 1:2] * Ar[1] + kh[:, 2:3] * Ar[2] + kh[:, 3:4] * Ar[3]
        wr = row(A2)
        w = wr.clamp_min(_W_EPS)
        gx, gy = row(A0) / w, row(A1) / w
        sz = row(A3)
        grid = torch.stack((gx, gy), dim=-1).view(C, 1, N, 2) if bilinear else None
    elif mode == "inplace":  # one (4, C, N) buffer, four small GEMMs (a broadcast bmm is several times slower on CPU)
        out = kh.new_empty(4, C, N)
        for r, Ar in enumerate((A0, A1, A2, A3)):
            torch.mm(kh, Ar, out=out[r])
        wr = out[2]
        if want_valid:
            valid = _fmask(torch.gt, wr, _W_EPS)
        w = wr.clamp_min_(_W_EPS)
        xy = out[:2].div_(w)                                     # (2, C, N) grid_sample coords
        gx, gy, sz = xy[0], xy[1], out[3]                        # sz = s.z + bias
        grid = xy.view(2, C, 1, N).permute(1, 2, 3, 0) if bilinear else None   # planar grid, strided view
    else:
        wr = kh @ A2
        w = wr.clamp_min(_W_EPS)
        gx, gy = kh @ A0 / w, kh @ A1 / w
        sz = kh @ A3
        grid = torch.stack((gx, gy), dim=-1).view(C, 1, N, 2) if bilinear else None
    if want_valid and valid is None:
        valid = wr > _W_EPS
    idx = None
    if bilinear and mode == "fused" and not torch.is_grad_enabled():
        zs = _border_grid_sample(tex, grid).view(C, N)
    elif bilinear and mode == "graph" and (tex.requires_grad or _in_functorch()):
        # the texture's gradient: one batch of C rows (a (1, 1, H, W) gradient per chunk, not (C, 1, H, W))
        zs = F.grid_sample(tex, finite_grid(grid).transpose(0, 1), mode="bilinear", padding_mode="border",
                           align_corners=False).view(C, N)
    elif bilinear:  # (recorded by autograd when a graph is built: finite_grid, as its backward crashes at NaN)
        zs = F.grid_sample(tex.expand(C, 1, H, W), finite_grid(grid) if torch.is_grad_enabled() else grid,
                           mode="bilinear", padding_mode="border", align_corners=False).view(C, N)
    else:
        idx = _nearest_index(gx, gy, H, W)
        zs = tex.reshape(-1).index_select(0, idx.reshape(-1)).view(C, N)
    return _Projected(w, gx, gy, sz, zs, grid, idx, valid)


# ----------------------------------------------------------------------------------------------
# forward
# ----------------------------------------------------------------------------------------------

def _wsum(x: torch.Tensor, wk: torch.Tensor | None, dtype) -> torch.Tensor:
    """Σ over the chunk (dim 0) of ``x (C, N)``: plain (``wk`` None) or weighted by ``wk (C,)``."""
    if wk is None:
        return x.sum(0, dtype=dtype)
    return wk @ (x if x.dtype == dtype else x.to(dtype))


def _chunk_occlusion(A0, A1, A2, A3, tex, pz, radius, kh, wk, H: int, W: int, range_check: str, lookup: str,
                     tau: float):
    """Σ over a chunk of samples of occluded · range for one view: ``(N,)``; with per-sample
    weights ``wk (C,)`` (else ``None``) the weighted sum ``Σ_k wk[k] · occluded_k · range_k``.

    Without autograd the temporaries are updated in place (same operations, same order, so the
    same numbers) to keep the number of full-size buffers small.
    """
    ip = not torch.is_grad_enabled() and not _compiling()
    mode = "fused" if _compiling() else "inplace" if ip else "graph"
    pr = _project_and_lookup(A0, A1, A2, A3, tex, kh, H, W, lookup, mode)
    zs, sz = pr.zs, pr.sz
    del pr  # frees the (C, N) texel indices of the nearest lookup now: the range check reuses their memory
    if tau == 0.0:
        occ = _fmask(torch.ge, zs, sz, out=sz) if ip else zs >= sz   # in place: float 0/1 (see _fmask)
    else:
        occ = torch.sigmoid((zs - sz) / (tau * radius))
    if range_check == "none":
        return _wsum(occ, wk, zs.dtype)
    d = zs - pz
    d = d.abs_() if ip else d.abs()
    if range_check == "hard":
        if tau == 0.0:
            return _wsum(_fmask(torch.lt, d, radius, out=d).mul_(occ) if ip else occ & (d < radius), wk, zs.dtype)
        rng = torch.sigmoid((radius - d) / (tau * radius))
    else:  # smoothstep(0, 1, radius / |p.z − z_s|), exactly 1 where |p.z − z_s| <= radius
        # rng = x² (3 − 2x) evaluated as x² + 2 · x² (1 − x) (the Jacobian forward's t = x² (1 − x)
        # is then shared; the same ops on every path, so the same numbers)
        if ip:
            x = torch.div(radius, d.clamp_min_(radius), out=d)
            x2 = torch.mul(x, x)
            rng = torch.add(x2, torch.addcmul(x2, x2, x, value=-1.0, out=x), alpha=2.0, out=x)
        else:
            x = radius / torch.maximum(d, radius)
            x2 = x * x
            rng = torch.add(x2, torch.addcmul(x2, x2, x, value=-1.0), alpha=2.0)
    if ip:
        return _wsum(rng.mul_(occ), wk, zs.dtype)                 # occ: float 0/1 or the sigmoid
    return _wsum(rng * occ, wk, zs.dtype)


# ----------------------------------------------------------------------------------------------
# backward: in place (plain backward) and with autograd ops (create_graph, double backward)
# ----------------------------------------------------------------------------------------------

def _weight_grad(g, occ, rng):
    """``d/d wk`` of ``Σ_k wk[k] occ_k rng_k`` against the incoming ``g (N,)``: ``(C,)``."""
    c = occ.to(g.dtype) if rng is None else rng * occ
    return c @ g


def _chunk_backward_inplace(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, needs):
    """The backward of one chunk of :class:`_ViewRecompute` without autograd: the same formulas as
    :func:`_chunk_backward_graph`, evaluated in place in fewer passes. Returns the gradients of
    ``(A0, A1, A2, A3, tex, pz, radius, kh, wk)`` (``None`` where not needed)."""
    C, N = kh.shape[0], A0.shape[-1]
    pr = _project_and_lookup(A0, A1, A2, A3, tex, kh, H, W, lookup, "inplace", want_valid=lookup == "bilinear")
    w, gx, gy, sz, zs, grid, idx, valid = pr
    dr = torch.zeros_like(radius)
    inv = 1.0 / (tau * radius) if tau > 0.0 else None
    if tau > 0.0:
        e = zs - sz
        occ = torch.mul(e, inv).sigmoid_()
    else:
        occ = _fmask(torch.ge, zs, sz)
    # the regrouped derivatives of _chunk_forward_jacobian (see there), against the incoming g
    def gscale_(x, s):                                             # x[k, n] · wk[k] · g[n] · s, in place
        x.mul_((g * s)[None, :])
        return x if wk is None else x.mul_(wk[:, None])

    dzs = dpz = None
    rng = x = c = None
    if range_check != "none":
        d = zs - pz
        sgn = torch.sign(d)
        ad = d.abs_()
        if range_check == "hard":
            rng = _fmask(torch.lt, ad, radius) if tau == 0.0 else torch.sub(radius, ad).mul_(inv).sigmoid_()
        else:
            m = ad.clamp_min_(radius)
            x = torch.div(radius, m)
            x2 = x * x
            t = torch.addcmul(x2, x2, x, value=-1.0)                     # x² (1 − x): d rng / d radius · radius / 6
            rng = torch.add(x2, t, alpha=2.0)                            # x² (3 − 2x), as the forward
            t.mul_(occ)
            gscale_(t, -6.0 / radius)
            dr = dr - t.sum()
            dzs = t.mul_(x).mul_(sgn)
    if tau > 0.0 or needs[8]:
        c = occ if rng is None else rng * occ
    dwk = c @ g if needs[8] else None
    de = None
    if tau > 0.0:
        a = torch.addcmul(c, c, occ, value=-1.0)                         # c (1 − occ)
        if range_check == "hard":
            q = torch.addcmul(c, c, rng, value=-1.0)                     # c (1 − rng)
            r1 = (q * ad).addcmul_(a, e, value=-1.0)
            dr = dr + torch.dot(_wsum(r1, wk, zs.dtype), g) * (inv / radius)
            dzs = gscale_(q.mul_(sgn), -inv)
        else:
            dr = dr - torch.dot(_wsum(a * e, wk, zs.dtype), g) * (inv / radius)
    if dzs is not None:                                                  # pz enters through the range check only
        dpz = -dzs.sum(0)
    if tau > 0.0:
        de = gscale_(a, inv)
        dzs = de if dzs is None else dzs.add_(de)
    if dzs is None:
        return (None,) * 8 + (dwk,)
    need_tex = needs[4]
    dX = dY = dWr = None
    if lookup == "bilinear":
        gi, gg = _lookup_backward(dzs, tex, grid, need_tex)
        dtex = gi if need_tex else None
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
    return (*dA, dtex, dpz if needs[5] else None, dr if needs[6] else None, dkh, dwk)


def _chunk_backward_graph(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, needs):
    """The backward of one chunk of :class:`_ViewRecompute` written with differentiable torch ops (the lookup's
    gradient through ``grid_sampler_2d_backward``, which has its own derivative), so that double
    backward (``create_graph=True``) works. Same returns as :func:`_chunk_backward_inplace`."""
    C = kh.shape[0]
    pr = _project_and_lookup(A0, A1, A2, A3, tex, kh, H, W, lookup, "graph", want_valid=lookup == "bilinear")
    w, gx, gy, sz, zs, grid, idx, valid = pr
    G = g[None, :] if wk is None else wk[:, None] * g[None, :]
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
    rng = None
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
            x2 = x * x
            rng = torch.add(x2, torch.addcmul(x2, x2, x, value=-1.0), alpha=2.0)     # x² (3 − 2x), as the forward
            dx = 6.0 * x * (1.0 - x) / m                     # 0 where |d| <= radius (x = 1)
            drng_dad, drng_dr = -dx * x, dx
        if drng_dad is not None:
            drng = G * occ
            dd = drng * drng_dad * torch.sign(d)
            dzs = dd
            dpz = -dd.sum(0)
            dr = dr + (drng * drng_dr).sum()
    dwk = _weight_grad(g, occ, rng) if needs[8] else None
    if tau > 0.0:
        docc = G if rng is None else G * rng
        de = docc * occ * (1.0 - occ)
        dr = dr - (de * e).sum() * inv / radius
        de = de * inv
        dzs = de if dzs is None else dzs + de
        dsz = -de
    if dzs is None:
        return (None,) * 8 + (dwk,)
    need_tex = needs[4]
    if lookup == "bilinear":
        gi, gg = _lookup_backward(dzs, tex, grid, need_tex)
        dtex = gi if need_tex else None
        dgx, dgy = gg[..., 0], gg[..., 1]
        dX, dY = dgx / w, dgy / w
        dWr = -(dX * gx + dY * gy) * valid.to(zs.dtype)
    else:
        dtex = tex.new_zeros(tex.numel()).index_add(0, idx.reshape(-1), dzs.reshape(-1)).view_as(tex) \
            if need_tex else None
        dX = dY = dWr = None
    khT = kh.t()
    mmT = lambda dRow: None if dRow is None else khT @ dRow
    dA = [mmT(dX), mmT(dY), mmT(dWr), mmT(dsz)]
    dkh = None
    if needs[7]:
        dkh = torch.zeros_like(kh)
        for dRow, Ar in zip((dX, dY, dWr, dsz), (A0, A1, A2, A3)):
            if dRow is not None:
                dkh = dkh + dRow @ Ar.t()
    dA = [None if (t is None or not needs[i]) else t for i, t in enumerate(dA)]
    return (*dA, dtex, dpz if needs[5] else None, dr if needs[6] else None, dkh, dwk)


def _tile_size(N: int, tile: int | None) -> int:
    """The pixels per tile of a view of ``N`` (``tile``: :func:`occlusion_sums`' argument, ``None``:
    the whole view)."""
    return N if tile is None else max(1, min(int(tile), N))


def _tile_ranges(N: int, T: int) -> list[tuple[int, int]]:
    """The ``[n0, n1)`` pixel ranges of a view of ``N`` pixels in tiles of ``T`` (the last one ragged)."""
    return [(n0, min(N, n0 + T)) for n0 in range(0, N, T)]


def _tiles(A0, A1, A2, A3, T: int):
    """``[(n0, n1, (A0, A1, A2, A3) columns n0:n1)]``: a view's coefficient rows by tile (views)."""
    return [(n0, n1, (A0[:, n0:n1], A1[:, n0:n1], A2[:, n0:n1], A3[:, n0:n1]))
            for n0, n1 in _tile_ranges(A0.shape[-1], T)]


def _chunks(kh, wk, chunk: int):
    """``[(k0, k1, kh[k0:k1], wk[k0:k1] or None)]``: the sample chunks of a kernel."""
    S = kh.shape[0]
    return [(k0, min(S, k0 + chunk), kh[k0:k0 + chunk], None if wk is None else wk[k0:k0 + chunk])
            for k0 in range(0, S, chunk)]


def _view_sums(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, chunk, T,
               chunk_fn=None):
    """``(N,)`` sums of one view without a graph: on the CPU where the Numba kernels may run
    (:func:`ssao_torch._ssao_numba.usable`), one call of the fused values kernel
    (:func:`ssao_torch._ssao_numba.view_values`: every tile and sample in one pass, the values of
    the parameter-gradient forward bit for bit); else tile by tile, chunk by chunk, each tile's sum
    written into the view's output (no per-tile tensor outlives its tile). ``chunk_fn``: the
    chunk's evaluation (default :func:`_chunk_occlusion`; :func:`_compiled_chunk` under
    ``torch.compile``)."""
    if _ssao_numba.usable(A0, A1, A2, A3, tex, pz, radius, kh, wk):  # the CPU's fused values kernel
        return _ssao_numba.view_values(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau)
    chunk_fn = _chunk_occlusion if chunk_fn is None else chunk_fn
    N = A0.shape[-1]
    out = A0.new_empty(N)
    chunks = _chunks(kh, wk, chunk)
    for n0, n1, cols in _tiles(A0, A1, A2, A3, T):
        acc = None
        for _, _, khc, wkc in chunks:
            part = chunk_fn(*cols, tex, pz[n0:n1], radius, khc, wkc, H, W, range_check, lookup, tau)
            acc = part if acc is None else acc.add_(part)
        out[n0:n1] = acc
    return out


def _out_of_place_backward(g: torch.Tensor) -> bool:
    """True if a chunk Function's backward must take the differentiable, out-of-place recomputation
    (:func:`_view_backward_graph`): under ``create_graph``, or for a batched backward
    (``torch.autograd.functional.jacobian(..., vectorize=True)``: legacy-batched ``g``, which neither
    the fused kernels nor the in-place accumulations — ``+=``, ``addmm_`` into unbatched buffers —
    can take). Outside ``torch.compile`` only (dynamo skips the functorch query)."""
    return torch.is_grad_enabled() or (not _compiling() and torch._C._functorch.is_legacy_batchedtensor(g))


def _add_into(acc, part):
    """``acc += part`` where both may be ``None`` (returns the accumulator)."""
    if part is None:
        return acc
    return part if acc is None else acc.add_(part)


def _defined(grads, inputs, needs) -> tuple:
    """``grads`` with zeros for every input that needs a gradient and got ``None`` (an identically
    zero gradient: τ = 0 with a hard or no range check, the nearest lookup's coordinate rows), so
    autograd hands the caller zeros, not an unused-tensor error or a ``None`` ``.grad``."""
    return tuple(torch.zeros_like(x) if (n and gr is None) else gr for gr, x, n in zip(grads, inputs, needs))


class _Rows(torch.autograd.Function):
    """``A (4, 4, N)`` → its four rows ``(4, N)`` (views, as ``A.unbind(0)``), with a backward that
    returns the rows' gradients as one ``(4, 4, N)`` tensor without a copy when they already are
    the four consecutive rows of one (the fused CPU kernel's ``dA``), else stacked (``None``: zeros)."""

    @staticmethod
    def forward(ctx, A):
        ctx.shape, ctx.dtype, ctx.device = A.shape, A.dtype, A.device
        return A.unbind(0)

    @staticmethod
    def backward(ctx, *g):
        base = g[0]._base if g[0] is not None else None
        if base is not None and base.shape == ctx.shape and base.is_contiguous() and all(
                gi is not None and gi._base is base and gi.data_ptr() == base[r].data_ptr()
                and gi.shape == base[r].shape and gi.stride() == base[r].stride() for r, gi in enumerate(g)):
            return base
        return torch.stack([torch.zeros(ctx.shape[1:], dtype=ctx.dtype, device=ctx.device) if gi is None else gi
                            for gi in g])


class _ViewRecompute(torch.autograd.Function):
    """All tiles and chunks of one view with a hand-derived backward that recomputes each chunk.

    Used when the looked-up texture needs a gradient (gradients to the positions / depth): nothing
    of size ``chunk · tile`` is kept between forward and backward (memory ``O(B·H·W)`` + one step).
    A plain backward runs :func:`_chunk_backward_inplace` tile by tile, accumulating into one
    ``(4, N)`` gradient per coefficient row and one texture gradient; under ``create_graph=True``
    the differentiable :func:`_chunk_backward_graph`, so double backward works as well.
    """

    @staticmethod
    def forward(ctx, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, chunk, T):
        ctx.save_for_backward(A0, A1, A2, A3, tex, pz, radius, kh, wk)
        ctx.settings = (H, W, range_check, lookup, tau, chunk, T)
        ctx.numba = _ssao_numba.usable(A0, A1, A2, A3, tex, pz, radius, kh, wk)
        return _view_sums(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, chunk, T)

    @staticmethod
    def backward(ctx, g):
        needs = tuple(ctx.needs_input_grad[:9])
        return _defined(_recompute_backward(g, *ctx.saved_tensors, ctx.settings, needs, ctx.numba),
                        ctx.saved_tensors, needs) + (None,) * 7


def _recompute_backward(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, settings, needs, numba: bool):
    """The backward of :class:`_ViewRecompute`: the gradients of ``(A0, A1, A2, A3, tex, pz, radius,
    kh, wk)`` against ``g (N,)`` (``needs``: which; ``settings``: ``(H, W, range_check, lookup, tau,
    chunk, T)``; ``numba``: whether the forward's inputs suited the fused kernel)."""
    H, W, range_check, lookup, tau, chunk, T = settings
    if tau == 0.0 and range_check != "smooth" and not needs[8]:
        return (None,) * 9                                 # piecewise constant: zero gradient
    if _out_of_place_backward(g):  # the differentiable, out-of-place recomputation
        return _view_backward_graph(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau,
                                    chunk, T, needs)
    if numba and _ssao_numba.usable(g):  # the fused CPU kernel: every tile and chunk in one pass
        return _ssao_numba.view_backward(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup,
                                         tau, needs)
    N = A0.shape[-1]
    dA = [A0.new_zeros(4, N) if needs[r] else None for r in range(4)]
    seen = [False] * 4                                 # rows that got a contribution (nearest: x, y, w never)
    dpz = pz.new_zeros(N) if needs[5] else None
    dtex = dr = None
    dkh = torch.zeros_like(kh) if needs[7] else None
    dwk = torch.zeros_like(wk) if needs[8] else None
    chunks = _chunks(kh, wk, chunk)
    for n0, n1, cols in _tiles(A0, A1, A2, A3, T):
        for k0, k1, khc, wkc in chunks:
            part = _chunk_backward_inplace(g[n0:n1], *cols, tex, pz[n0:n1], radius, khc, wkc, H, W, range_check,
                                           lookup, tau, needs)
            for r in range(4):
                if dA[r] is not None and part[r] is not None:
                    dA[r][:, n0:n1] += part[r]
                    seen[r] = True
            dtex = _add_into(dtex, part[4])
            if dpz is not None and part[5] is not None:
                dpz[n0:n1] += part[5]
            dr = _add_into(dr, part[6])
            if dkh is not None and part[7] is not None:
                dkh[k0:k1] += part[7]
            if dwk is not None and part[8] is not None:
                dwk[k0:k1] += part[8]
    dA = [d if ok else None for d, ok in zip(dA, seen)]
    return (*dA, dtex if needs[4] else None, dpz, dr if needs[6] else None, dkh, dwk)


#: the entries ``(4 r + m, column)`` of :class:`Product`'s ``M`` that are not constant zeros (the
#: layout of :func:`ssao_torch.ssao._coefficients`, the only producer): for ``m = 0`` the position's
#: ``Q3`` (columns 0–2), the shift and the background's w (12, 13); for ``m >= 1`` ``radius · Q3`` on
#: the tangent / bitangent / normal columns ``3 m … 3 m + 2``; 14 per coefficient row ``r``, in this
#: order (the fused kernel's, which unrolls it)
M_SUPPORT = tuple((4 * r + m, c) for r in range(4) for m in range(4)
                  for c in ((0, 1, 2, 12, 13) if m == 0 else (3 * m, 3 * m + 1, 3 * m + 2)))


class Product(NamedTuple):
    """The coefficients ``A (B, 4, 4, N)`` of :func:`occlusion_sums` as the per-view product ``A[b] =
    (M[b] · X[b]).view(4, 4, N)`` (:func:`ssao_torch.ssao._coefficients`): ``M (B, 16, 14)`` (row ``4 r +
    m``, zero off :data:`M_SUPPORT`: those zeros are constants and carry no gradient), ``X (B, 14,
    N)``. Passing the factors lets the G-buffer
    backward on the CPU's fused kernel (:class:`_ViewRecomputeProduct`) contract the coefficient
    gradient with them per tile; every other path takes the product (:meth:`coefficients`)."""
    M: torch.Tensor
    X: torch.Tensor

    def coefficients(self) -> torch.Tensor:
        """``A (B, 4, 4, N)``: one ``(16, 14) @ (14, N)`` product per view (on the CPU several times
        faster than the same ``bmm``; one view: ``squeeze``, whose backward is a view)."""
        M, X = self.M, self.X
        B = M.shape[0]
        A = torch.mm(M.squeeze(0), X.squeeze(0))[None] if B == 1 else \
            torch.stack([torch.mm(M[b], X[b]) for b in range(B)])
        return A.view(B, 4, 4, -1)


class _ViewRecomputeProduct(torch.autograd.Function):
    """:class:`_ViewRecompute` for one view whose coefficients are the product ``A = M · X`` (``M
    (16, 14)``, ``X (14, N)``, :class:`Product`), used where the fused CPU kernel runs: the forward
    takes the product (the op of :meth:`Product.coefficients`: the same bits); the
    plain backward's kernel contracts the coefficient gradient with ``M`` and ``X`` per tile
    (:func:`ssao_torch._ssao_numba.view_backward_product`), so neither the ``(16, N)`` gradient nor
    the product's two backward GEMMs are formed. Any other backward (``create_graph``, a batched
    one, a gradient the kernel cannot take): :func:`_recompute_backward` on the product — taken
    again with a graph under ``create_graph`` — and then the product's gradients. Saved: ``M``,
    ``X`` and the product ``A`` only where ``M`` needs a gradient (a radius, bias or projection
    gradient: the unfactored path then kept ``A`` and, for ``M``'s gradient, ``X`` too); else ``A``
    is taken again in backward (the same op: the same bits). So the memory kept is never above the
    unfactored path's, which kept ``A`` (16 rows) where this keeps ``X`` (14). Every input that needs
    a gradient gets a tensor (zeros where the gradient is identically zero, as the unfactored
    path's coefficient rows gave), never ``None``."""

    @staticmethod
    def forward(ctx, M, X, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, chunk, T):
        A = torch.mm(M, X)
        ctx.save_for_backward(M, X, A if ctx.needs_input_grad[0] else None, tex, pz, radius, kh, wk)
        ctx.settings = (H, W, range_check, lookup, tau, chunk, T)
        A0, A1, A2, A3 = A.view(4, 4, -1).unbind(0)
        ctx.numba = _ssao_numba.usable(M, X, A, tex, pz, radius, kh, wk)
        return _view_sums(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, chunk, T)

    @staticmethod
    def backward(ctx, g):
        M, X, A, tex, pz, radius, kh, wk = ctx.saved_tensors
        H, W, range_check, lookup, tau, chunk, T = ctx.settings
        needs = tuple(ctx.needs_input_grad[:7])             # M, X, tex, pz, radius, kh, wk
        inputs = (M, X, tex, pz, radius, kh, wk)

        def defined(grads):  # zeros, not None, for every input that needs a gradient
            return _defined(grads, inputs, needs) + (None,) * 7

        if tau == 0.0 and range_check != "smooth" and not needs[6]:
            return defined((None,) * 7)                     # piecewise constant: zero gradient
        if A is None or torch.is_grad_enabled():            # not kept / create_graph: a function of M, X
            A = torch.mm(M, X)
        if ctx.numba and not _out_of_place_backward(g) and _ssao_numba.usable(g):
            return defined(_ssao_numba.view_backward_product(g, M, X, *A.view(4, 4, -1).unbind(0), tex, pz, radius,
                                                             kh, wk, H, W, range_check, lookup, tau, needs))
        need_A = needs[0] or needs[1]
        grads = _recompute_backward(g, *A.view(4, 4, -1).unbind(0), tex, pz, radius, kh, wk, ctx.settings,
                                    (need_A,) * 4 + needs[2:], ctx.numba)
        gM = gX = None
        if need_A and any(d is not None for d in grads[:4]):
            dA = torch.cat([X.new_zeros(4, X.shape[-1]) if d is None else d for d in grads[:4]])  # (16, N)
            gM = dA.mm(X.t()) if needs[0] else None
            gX = M.t().mm(dA) if needs[1] else None
        return defined((gM, gX, *grads[4:]))


def _view_backward_graph(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, chunk, T,
                         needs):
    """The differentiable recomputation of a view's gradients (``create_graph=True``), tile by
    tile and chunk by chunk (:func:`_chunk_backward_graph`): the gradients of ``(A0, A1, A2, A3,
    tex, pz, radius, kh, wk)`` (``None`` where not needed). The tiles' columns are split once (a
    slice per tile would zero-fill a full-size gradient per tile in the double backward)."""
    N = A0.shape[-1]
    ranges = _tile_ranges(N, T)
    split = (lambda x: (x,)) if len(ranges) == 1 else (lambda x: x.split(T, dim=-1))
    chunks = _chunks(kh, wk, chunk)
    tile_rows = [[] for _ in range(5)]                     # per tile: dA0..dA3, dpz
    rest = [None] * 2                                       # dtex, dr summed over tiles and chunks
    dkh = [[] for _ in chunks]
    dwk = [[] for _ in chunks]
    for a0, a1, a2, a3, pzt, gt in zip(*(split(x) for x in (A0, A1, A2, A3, pz, g))):
        tot = [None] * 5
        for ci, (_, _, khc, wkc) in enumerate(chunks):
            part = _chunk_backward_graph(gt, a0, a1, a2, a3, tex, pzt, radius, khc, wkc, H, W, range_check, lookup,
                                         tau, needs)
            for i, j in enumerate((0, 1, 2, 3, 5)):
                tot[i] = part[j] if tot[i] is None else tot[i] if part[j] is None else tot[i] + part[j]
            for i, j in enumerate((4, 6)):
                rest[i] = part[j] if rest[i] is None else rest[i] if part[j] is None else rest[i] + part[j]
            dkh[ci].append(torch.zeros_like(khc) if part[7] is None else part[7])
            if part[8] is not None:
                dwk[ci].append(part[8])
        for i in range(5):
            tile_rows[i].append(tot[i])

    def cat_tiles(parts, like, i):
        if not needs[i]:
            return None
        parts = [torch.zeros_like(x) if p is None else p for p, x in zip(parts, split(like))]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    dA = [cat_tiles(tile_rows[r], (A0, A1, A2, A3)[r], r) for r in range(4)]
    dpz = cat_tiles(tile_rows[4], pz, 5)
    dkh_ = torch.cat([sum(d[1:], d[0]) for d in dkh]) if needs[7] else None
    dwk_ = torch.cat([sum(d[1:], d[0]) for d in dwk]) if needs[8] else None
    return (*dA, rest[0] if needs[4] else None, dpz, rest[1] if needs[6] else None, dkh_, dwk_)


# ----------------------------------------------------------------------------------------------
# forward with the per-pixel Jacobian (no recomputation in backward)
# ----------------------------------------------------------------------------------------------

#: the per-sample Jacobian of a view (:class:`_SampleJacobian`) is kept by the forward only while
#: the batch's total stays at or below this many bytes (and a quarter of
#: :func:`~ssao_torch._checks.memory_limit`); above it the kernel / weights gradients recompute
#: every chunk in backward (:class:`_ViewRecompute`) as before
_SAMPLE_JACOBIAN_MAX_BYTES = 2 ** 30


class _SampleJacobian(NamedTuple):
    """Per-sample, per-pixel derivatives of one view's ``(N,)`` output, kept by the forward of
    :class:`_ViewOcclusion` for the kernel and weights gradients: each ``(S, N)``, or ``None`` where
    not needed or identically zero (see :func:`_sample_rows`). The weights ``wk`` are folded in
    (as in :func:`_chunk_backward_inplace`'s ``G``)."""

    dX: torch.Tensor | None            # d out / d c.x (the grid x row before the divide)
    dY: torch.Tensor | None            # d out / d c.y (grid y)
    dWr: torch.Tensor | None           # minus d out / d c.w (clip w; 0 where w was clamped)
    de: torch.Tensor | None            # minus d out / d (s.z + bias): the relaxed depth test
    c: torch.Tensor | None             # occluded · range of each sample: d out / d wk


def _sample_rows(lookup: str, range_check: str, tau: float, need_kernel: bool, need_weights: bool) -> tuple:
    """The fields of :class:`_SampleJacobian` that are needed and not identically zero: the kernel
    reaches the output through the looked-up depth (bilinear only: nearest is piecewise constant)
    when a derivative of it exists (``tau > 0`` or the smooth range check), and through the sample's
    z in the relaxed depth test (``tau > 0``); the weights through ``occluded · range``."""
    rows = []
    if need_kernel:
        if lookup == "bilinear" and (tau > 0.0 or range_check == "smooth"):
            rows += ["dX", "dY", "dWr"]
        if tau > 0.0:
            rows.append("de")
    if need_weights:
        rows.append("c")
    return tuple(rows)


@constant_result
def _sample_jacobian_budget(device: str) -> int:
    """Bytes the per-sample Jacobians of a batch may take (a constant under ``torch.compile``)."""
    return min(_SAMPLE_JACOBIAN_MAX_BYTES, memory_limit(torch.device(device)) // 4)


def _chunk_forward_jacobian(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau,
                            JA, Jpz, Jr, sj: _SampleJacobian | None = None):
    """:func:`_chunk_occlusion` (the same operations in the same order, so the same numbers) that
    also adds the chunk's per-pixel derivatives of its ``(N,)`` output to ``JA (4, 4, N)``
    (d out / d A, rows × homogeneous kernel coordinate), ``Jpz (N,)`` (d out / d pz, or ``None``)
    and ``Jr (N,)`` (d out / d radius through the relaxed steps and the range check), and writes
    the chunk's per-sample derivatives into ``sj`` (the chunk's rows of the view's
    :class:`_SampleJacobian`; ``None``: none kept).

    Each output pixel depends only on its own coefficients, pixel z and the shared radius (the
    texture is constant here: this path is taken only when ``tex`` needs no gradient), so the
    backward is ``g · J``: one product per pixel instead of recomputing the chunk; the kernel and
    weights gradients are ``Σ_pixels g · (per-sample derivative)`` (:func:`_view_backward`).

    The derivatives are those of :func:`_chunk_backward_inplace` with ``g = 1``, regrouped around
    ``c = occ · rng`` (the forward's own product) to take fewer passes over the ``(C, N)``
    temporaries: with ``u = (z_s − s.z) · inv``, ``v = (radius − |d|) · inv``, ``inv = 1 / (tau ·
    radius)``, ``occ = σ(u)`` and the hard ``rng = σ(v)``: ``a = c (1 − occ)``, ``q = c (1 − rng)``,
    d c / d z_s ``= inv (a − q sgn d)``, d c / d s.z ``= −inv a``, d c / d radius ``= (inv / radius)
    (q |d| − a (z_s − s.z))``; smooth ``rng = x² (3 − 2x)``, ``x = radius / max(|d|, radius)``:
    d rng / d radius ``= 6 x² (1 − x) / radius``, d rng / d z_s ``= −sgn d · x ·`` that."""
    C, N = kh.shape[0], A0.shape[-1]
    bilinear = lookup == "bilinear"
    pr = _project_and_lookup(A0, A1, A2, A3, tex, kh, H, W, lookup, "inplace", want_valid=bilinear)
    w, gx, gy, sz, zs, grid, idx, valid = pr
    del idx
    keep = (lambda name: None) if sj is None else (lambda name: getattr(sj, name))
    inv = 1.0 / (tau * radius) if tau > 0.0 else None

    def kscale(x, s):                                              # x[k] · wk[k] · s, in place
        return x.mul_(s) if wk is None else x.mul_(wk[:, None] * s)

    if tau == 0.0:
        occ = _fmask(torch.ge, zs, sz)
    else:
        e = zs - sz
        occ = torch.sigmoid(e / (tau * radius))
    dzs = None
    rng = x = None
    if range_check == "none":
        c = occ
    else:
        d = zs - pz
        sgn = torch.sign(d)
        ad = d.abs_()
        if range_check == "hard":
            if tau == 0.0:
                c = _fmask(torch.lt, ad, radius, out=ad).mul_(occ)
                if keep("c") is not None:
                    sj.c.copy_(c)
                return _wsum(c, wk, zs.dtype)                      # piecewise constant: J = 0
            rng = torch.sigmoid((radius - ad) / (tau * radius))
        else:
            m = ad.clamp_min_(radius)
            x = torch.div(radius, m)
            x2 = x * x
            t = torch.addcmul(x2, x2, x, value=-1.0)                # x² (1 − x)
            rng = torch.add(x2, t, alpha=2.0)                       # x² (3 − 2x), as the forward
        c = rng * occ if keep("c") is None else torch.mul(rng, occ, out=sj.c)
    if keep("c") is not None and c is not sj.c:
        sj.c.copy_(c)
    out = _wsum(c, wk, zs.dtype)
    if range_check == "smooth":
        # d rng / d radius = 6 x² (1 − x) / radius (0 where |d| <= radius: x = 1); d / d z_s = −sgn · x · that
        t.mul_(occ)
        Jr.add_(_wsum(t, wk, zs.dtype) * (6.0 / radius))
        dzs = kscale(t.mul_(x).mul_(sgn), -6.0 / radius)
    de = None
    if tau > 0.0:
        a = torch.addcmul(c, c, occ, value=-1.0)                    # c (1 − occ) = σ'(u) · rng
        if range_check == "hard":
            q = torch.addcmul(c, c, rng, value=-1.0)                # c (1 − rng) = occ · σ'(v)
            r1 = (q * ad).addcmul_(a, e, value=-1.0)
            Jr.add_(_wsum(r1, wk, zs.dtype) * (inv / radius))
            dzs = kscale(q.mul_(sgn), -inv)                         # the range check's part; + de below
        else:
            Jr.sub_(_wsum(a * e, wk, zs.dtype) * (inv / radius))
    if Jpz is not None and dzs is not None:                        # pz enters through the range check only
        Jpz.sub_(dzs.sum(0))
    a_scale = None                                                  # de = a · a_scale, not materialised
    if tau > 0.0:
        s_ = inv if wk is None else wk[:, None] * inv
        if dzs is not None and keep("de") is None:
            dzs.addcmul_(a, s_)                                     # + de, in one pass
            a_scale = s_.reshape(-1)                                # () or (C,): JA[3] below from a itself
        else:
            de = torch.mul(a, s_, out=keep("de"))
            dzs = de if dzs is None else dzs.add_(de)
    if dzs is None:
        return out
    khT = kh.t().contiguous()
    if bilinear:
        _, gg = _lookup_backward(dzs, tex, grid, False)
        dX = torch.div(gg[..., 0], w) if keep("dX") is None else torch.div(gg[..., 0], w, out=sj.dX)
        dY = torch.div(gg[..., 1], w) if keep("dY") is None else torch.div(gg[..., 1], w, out=sj.dY)
        dWr = (dX * gx if keep("dWr") is None else torch.mul(dX, gx, out=sj.dWr)).addcmul_(dY, gy).mul_(valid)
        JA[0].addmm_(khT, dX)                                           # dWr: minus d / d w
        JA[1].addmm_(khT, dY)
        JA[2].addmm_(khT, dWr, alpha=-1.0)
    if de is not None:
        JA[3].addmm_(khT, de, alpha=-1.0)
    elif a_scale is not None:
        JA[3].addmm_(khT * a_scale, a, alpha=-1.0)                    # khT · de = (khT · scale) @ a
    return out


class _ViewOcclusion(torch.autograd.Function):
    """All tiles and chunks of one view, forward with the per-pixel Jacobian (:func:`_chunk_forward_jacobian`).

    Used when the looked-up texture needs no gradient (the fitting case: gradients to
    radius/bias/power, to the normals, to the kernel and the weights): the forward keeps ``(4, 4,
    N)`` + 2 ``(N,)`` derivatives per view (instead of the inputs needed to recompute the chunks)
    and, when the kernel or the weights need gradients, the rows of the view's
    :class:`_SampleJacobian` named by ``sample_rows`` (:func:`_sample_rows`; ``(S, N)`` each). A
    plain backward is ``g · J`` per pixel and ``(S, N) @ (N, 4)`` products for the kernel and the
    weights: no recomputation. Under ``create_graph=True`` the backward recomputes every chunk with
    :func:`_chunk_backward_graph`, so double backward works as before.
    """

    @staticmethod
    def forward(ctx, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, chunk, T, sample_rows):
        acc, JA, Jpz, Jr, sj = _view_jacobians(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup,
                                               tau, chunk, T, ctx.needs_input_grad[5], sample_rows)
        ctx.save_for_backward(A0, A1, A2, A3, tex, pz, radius, kh, wk, JA, Jpz, Jr, *sj)
        ctx.settings = (H, W, range_check, lookup, tau, chunk, T)
        return acc

    @staticmethod
    def backward(ctx, g):
        A0, A1, A2, A3, tex, pz, radius, kh, wk, JA, Jpz, Jr, *sj = ctx.saved_tensors
        return _defined(_view_backward(ctx, g, A0, A1, A2, A3, tex, pz, radius, kh, wk, JA, Jpz, Jr,
                                       _SampleJacobian(*sj)),
                        (A0, A1, A2, A3, tex, pz, radius, kh, wk), ctx.needs_input_grad[:9]) + (None,) * 8


#: sample points per step of the Jacobian forward on the CPU (:func:`_jacobian_tile`): it keeps about
#: twice the live (chunk, tile) buffers of the plain forward, so half its step stays in cache (512²,
#: S = 32, 1 thread: the params-only fwd+bwd 0.85× the time with the plain forward's 2^18)
_JACOBIAN_POINTS_CPU = 2 ** 17


def _jacobian_tile(T: int, C: int, device: str) -> int:
    """The tile of :func:`_view_jacobians`: ``T`` (the caller's, see :func:`occlusion_sums`), on the
    CPU at most :data:`_JACOBIAN_POINTS_CPU` ``// C`` pixels (at least one)."""
    if not device.startswith("cpu"):
        return T
    return max(1, min(T, _JACOBIAN_POINTS_CPU // C))


def _view_jacobians(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, chunk, T, need_pz,
                    sample_rows=()):
    """All tiles and chunks of one view through :func:`_chunk_forward_jacobian`: ``(out (N,), JA
    (4, 4, N), Jpz (N,) or None, Jr (N,), the view's _SampleJacobian)`` (its ``sample_rows``
    allocated ``(S, N)``, the other fields ``None``). Each tile writes its columns of the view's
    buffers in place."""
    S, N = kh.shape[0], A0.shape[-1]
    # (a Function's forward: plain tensors even under torch.func, e.g. jacfwd's _ViewOcclusionJvp)
    if _ssao_numba.usable(A0, A1, A2, A3, tex, pz, radius, kh, wk, in_transforms=True):
        # the fused CPU kernel: the values and the derivatives in one pass (the values equal the no-grad
        # forward's to rounding, not bit for bit: the kernel sums in another order)
        out, JA, Jpz, Jr, rows = _ssao_numba.view_jacobians(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W,
                                                            range_check, lookup, tau, need_pz, sample_rows,
                                                            values=True)
        return out, JA, Jpz, Jr, _SampleJacobian(*(rows.get(f) for f in _SampleJacobian._fields))
    T = _jacobian_tile(T, min(chunk, S), str(A0.device))
    JA = A0.new_zeros(4, 4, N)
    Jpz = A0.new_zeros(N) if need_pz else None
    Jr = A0.new_zeros(N)
    sj = _SampleJacobian(*(A0.new_empty(S, N) if f in sample_rows else None for f in _SampleJacobian._fields))
    keep = any(t is not None for t in sj)
    out = A0.new_empty(N)
    chunks = _chunks(kh, wk, chunk)
    for n0, n1, cols in _tiles(A0, A1, A2, A3, T):
        JAt, Jrt = JA[:, :, n0:n1], Jr[n0:n1]
        Jpzt = None if Jpz is None else Jpz[n0:n1]
        acc = None
        for k0, k1, khc, wkc in chunks:
            sjt = _SampleJacobian(*(None if t is None else t[k0:k1, n0:n1] for t in sj)) if keep else None
            part = _chunk_forward_jacobian(*cols, tex, pz[n0:n1], radius, khc, wkc, H, W, range_check, lookup,
                                           tau, JAt, Jpzt, Jrt, sjt)
            acc = part if acc is None else acc.add_(part)
        out[n0:n1] = acc
    return out, JA, Jpz, Jr, sj


def _view_backward(ctx, g, A0, A1, A2, A3, tex, pz, radius, kh, wk, JA, Jpz, Jr, sj=None):
    """The backward of :class:`_ViewOcclusion` / :class:`_ViewOcclusionJvp`: the gradients of
    ``(A0, A1, A2, A3, tex, pz, radius, kh, wk)``. A plain backward is ``g · J`` (and, for the
    kernel / weights, ``Σ_pixels g ·`` the forward's :class:`_SampleJacobian`); under
    ``create_graph=True`` every chunk is recomputed with :func:`_chunk_backward_graph`."""
    H, W, range_check, lookup, tau, chunk, T = ctx.settings
    needs = tuple(ctx.needs_input_grad[:9])
    if _out_of_place_backward(g):  # the differentiable recomputation, tile by tile, chunk by chunk
        return _view_backward_graph(g, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau,
                                    chunk, T, needs[:4] + (False,) + needs[5:])
    # pixels that do not reach the result (background: g = 0) may hold overflowing derivatives
    # (e.g. kernel offsets ~1e20 around the dummy background point): 0 · inf must stay 0, not NaN
    live = g != 0
    zero = g.new_zeros(())
    dead = ~live
    if all(needs[:4]):  # one (4, 4, N) product: its row views go back through _Rows without a stack (a copy)
        dA = list((JA * g).masked_fill_(dead, 0.0).unbind(0))
    else:
        dA = [(JA[r] * g[None, :]).masked_fill_(dead, 0.0) if needs[r] else None for r in range(4)]
    dpz = torch.where(live, Jpz * g, zero) if needs[5] else None
    dr = torch.dot(torch.where(live, Jr, zero), g).reshape(radius.shape) if needs[6] else None
    dkh = dwk = None
    if needs[7] or needs[8]:
        gl = torch.where(live, g, zero)
        kept = () if sj is None else tuple(f for f, t in zip(_SampleJacobian._fields, sj) if t is not None)
        if not set(_sample_rows(lookup, range_check, tau, needs[7], needs[8])) <= set(kept):
            # the per-sample Jacobian was not kept (the forward-mode Function): recompute the chunks
            dkh = torch.zeros_like(kh) if needs[7] else None
            dwk = torch.zeros_like(wk) if needs[8] else None
            off = (False,) * 7
            if _ssao_numba.usable(gl, A0, A1, A2, A3, tex, pz, radius, kh, wk):  # the fused CPU kernel
                part = _ssao_numba.view_backward(gl, A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check,
                                                 lookup, tau, off + needs[7:9])
                return (*dA, None, dpz, dr, part[7], part[8])
            for n0, n1, cols in _tiles(A0, A1, A2, A3, T):
                for k0, k1, khc, wkc in _chunks(kh, wk, chunk):
                    part = _chunk_backward_inplace(gl[n0:n1], *cols, tex, pz[n0:n1], radius, khc, wkc, H, W,
                                                   range_check, lookup, tau, off + needs[7:9])
                    if dkh is not None and part[7] is not None:
                        dkh[k0:k1] += part[7]
                    if dwk is not None and part[8] is not None:
                        dwk[k0:k1] += part[8]
        else:
            # Σ_pixels g · D: not masked by g != 0 (a pass over every (S, N) row): the rows are finite
            # wherever the forward is, background pixels being projected to a dummy sample at w = 1
            # (ssao._coefficients), so 0 · D stays 0
            if needs[7]:
                dkh = torch.zeros_like(kh)
                for D, Ar, sign in ((sj.dX, A0, 1.0), (sj.dY, A1, 1.0), (sj.dWr, A2, -1.0), (sj.de, A3, -1.0)):
                    if D is not None:
                        dkh.addmm_(D, (Ar * gl).t(), alpha=sign)
            if needs[8]:
                dwk = sj.c @ gl
    return (*dA, None, dpz, dr, dkh, dwk)


class _ViewOcclusionJvp(torch.autograd.Function):
    """:class:`_ViewOcclusion` with a forward-mode rule, for ``torch.func.jacfwd`` / ``jvp`` and
    :mod:`torch.autograd.forward_ad` (setup_context style, ``generate_vmap_rule``).

    The forward returns the view's ``(N,)`` sums and its per-pixel Jacobian (``JA (4, 4, N)``,
    ``Jpz (N,)``, ``Jr (N,)``; non-differentiable outputs, dropped by :func:`occlusion_sums`); the
    tangent is ``Σ_r Σ_m JA[r, m] · tA_r[m] + Jpz · tpz + Jr · tr`` — one product per pixel and
    parameter instead of a forward-mode pass through every chunk. Used only when ``tex``, ``kh``
    and ``wk`` carry no tangent and no primal is batched by ``vmap`` (the forward writes in place
    into buffers it allocates); ``backward`` is that of :class:`_ViewOcclusion` (double backward
    included).
    """

    generate_vmap_rule = True

    @staticmethod
    def forward(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, chunk, T):
        out, JA, Jpz, Jr, _ = _view_jacobians(A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup,
                                              tau, chunk, T, True)
        return out, JA, Jpz, Jr

    @staticmethod
    def setup_context(ctx, inputs, output):
        A0, A1, A2, A3, tex, pz, radius, kh, wk, H, W, range_check, lookup, tau, chunk, T = inputs
        _, JA, Jpz, Jr = output
        ctx.mark_non_differentiable(JA, Jpz, Jr)
        ctx.save_for_backward(A0, A1, A2, A3, tex, pz, radius, kh, wk, JA, Jpz, Jr)
        ctx.save_for_forward(JA, Jpz, Jr)
        ctx.settings = (H, W, range_check, lookup, tau, chunk, T)

    @staticmethod
    def jvp(ctx, tA0, tA1, tA2, tA3, ttex, tpz, tr, tkh, twk, *_):
        # ttex, tkh, twk: zero here (occlusion_sums routes only tangent-free tex / kh / wk to this Function;
        # torch.func passes zero tangents, forward_ad None, for inputs without one)
        del ttex, tkh, twk
        JA, Jpz, Jr = ctx.saved_tensors
        t = None
        for r, tAr in enumerate((tA0, tA1, tA2, tA3)):
            if tAr is not None:
                c = (JA[r] * tAr).sum(-2)
                t = c if t is None else t + c
        if tpz is not None:
            t = Jpz * tpz if t is None else t + Jpz * tpz
        if tr is not None:
            t = Jr * tr if t is None else t + Jr * tr
        if t is None:
            t = torch.zeros_like(Jr)
        return t, None, None, None

    @staticmethod
    def backward(ctx, g, *_):
        A0, A1, A2, A3, tex, pz, radius, kh, wk, JA, Jpz, Jr = ctx.saved_tensors
        return _defined(_view_backward(ctx, g, A0, A1, A2, A3, tex, pz, radius, kh, wk, JA, Jpz, Jr),
                        (A0, A1, A2, A3, tex, pz, radius, kh, wk), ctx.needs_input_grad[:9]) + (None,) * 7


# ----------------------------------------------------------------------------------------------
# the loop over views and chunks
# ----------------------------------------------------------------------------------------------

def occlusion_sums(A, tex, pz, radius, kh, H: int, W: int, *, range_check: str, lookup: str, tau: float,
                   chunk: int, tile: int | None = None, backward: str = "analytic",
                   weights: torch.Tensor | None = None) -> torch.Tensor:
    """``(B, N)`` Σ_k occluded · range (``Σ_k weights[k] · occluded · range`` with ``weights``) of
    the ``N`` pixels whose columns ``A`` and ``pz`` hold (all ``H·W`` of a view, row-major, or any
    subset), one view at a time, in tiles of ``tile`` pixels (``None``: the whole view) and, in each
    tile, chunks of ``chunk`` samples. Every pixel's sum depends only on its own columns and the
    texture, so a tile is computed exactly as a view of fewer pixels would be; small tiles keep the chunk's
    ``(chunk, tile)`` temporaries in the CPU's cache (see :func:`ssao_torch.ssao._tile_pixels`).

    ``A (B, 4, 4, N)`` coefficients (or their factors, a :class:`Product`: the G-buffer backward on
    the fused CPU kernel contracts with them, every other path takes the product), ``tex (B, 1, H,
    W)`` lookup z, ``pz (B, N)`` pixel z, ``radius (B,)``, ``kh (S, 4)`` homogeneous kernel,
    ``weights`` ``(S,)`` or ``None`` (the plain sum, evaluated as before: no multiply by ones).
    With a graph to record, each chunk's gradient comes from ``backward`` (:data:`BACKWARDS`);
    inside ``torch.func`` transforms the
    plain autograd graph is kept whole instead (memory ``O(B·H·W·S)``), except in forward mode
    (``torch.func.jvp`` / ``jacfwd``, :mod:`torch.autograd.forward_ad`): when only ``A``, ``pz`` and
    ``radius`` carry tangents, no primal is batched by ``vmap``, no reverse-mode transform is active
    and no graph is recorded, :class:`_ViewOcclusionJvp` gives the tangent ``J · t`` from the
    per-pixel Jacobian of its forward (memory as with a graph: one chunk at a time). Any other
    tangent takes the plain autograd graph.
    """
    check_choice(backward, "backward", BACKWARDS)
    if isinstance(A, Product):  # the G-buffer backward on the fused CPU kernel keeps the factors, else A
        if (backward == "analytic" and tex.requires_grad and torch.is_grad_enabled() and not _compiling()
                and not _in_functorch() and not any(_has_tangent(x) for x in (*A[:2], tex, pz, radius, kh, weights))
                and _ssao_numba.usable(A.M, A.X, tex, pz, radius, kh, weights)):
            return _product_views(A, tex, pz, radius, kh, weights, H, W, range_check, lookup, tau, chunk, tile)
        A = A.coefficients()
    B = A.shape[0]
    inputs = (A, tex, pz, radius, kh, weights)
    recording = torch.is_grad_enabled() and any(x.requires_grad for x in inputs if x is not None)
    if _compiling():
        if not recording and ((tile is not None and tile < A.shape[-1]) or (_kernels_may_run(A)
                                                                             and not _in_functorch())):
            # one opaque op (see _occlusion_sums_opaque): the fused Numba values kernel where it may run
            # (checked again when the op runs), else the eager loop over tiles of a compiled chunk; one
            # tile where the kernel cannot run: traced whole (inductor fuses it, no second compile)
            return _occlusion_sums_opaque(A, tex, pz, radius, kh, weights, H, W, range_check, lookup, tau, chunk,
                                          A.shape[-1] if tile is None else tile)
        tile = None  # whole views (with a graph: a traced loop over tiles would multiply the compile time;
        # the caller then picks whole-view chunks, ssao._check_chunk)
    # forward mode (torch.func.jvp / jacfwd, forward_ad): with tangents only on the coefficients / pixel
    # z / radius, unbatched primals and no graph to record (J is a non-differentiable output: a second
    # order through it would miss dJ), the tangent is J · t from the forward's per-pixel Jacobian
    tangent = not _compiling() and any(_has_tangent(x) for x in inputs)
    forward_mode = tangent and backward == "analytic" and not recording and _no_reverse_transform() and not any(
        _has_tangent(x) for x in (tex, kh, weights)) and not any(_vmap_batched(x) for x in inputs)
    # other tangents: the plain autograd graph (the custom Functions below have no forward-mode rule)
    need_grad = recording and not _in_functorch() and not tangent
    # split once (unbind), not per chunk: indexing inside the loop would make autograd zero-fill a
    # full-size gradient buffer for every chunk
    # (one view: the rows of A[0], whose backward is one stack — squeeze's is a view — instead of a
    # stack per row and a second one over the rows, two copies of the full (1, 4, 4, N) gradient)
    if B == 1:
        # with a graph on the CPU's fused kernel: _Rows, whose backward hands the kernel's (4, 4, N)
        # gradient back whole instead of stacking its four row views into a copy
        rows = [(t,) for t in (_Rows.apply(A.squeeze(0)) if need_grad and not _compiling() else
                               A.squeeze(0).unbind(0))]
    else:
        rows = [t.unbind(0) for t in A.unbind(1)]                                      # [r][b] (4, N)
    texs, pzs, radii = tex.unbind(0), pz.unbind(0), radius.unbind(0)
    # the looked-up texture needs no gradient: the forward keeps per-pixel Jacobians, and per-sample ones
    # for the kernel / weights gradients (while they fit the budget; else the chunks are recomputed)
    sample_rows = _sample_rows(lookup, range_check, tau, kh.requires_grad,
                               weights is not None and weights.requires_grad)
    sample_bytes = B * len(sample_rows) * kh.shape[0] * A.shape[-1] * A.element_size()
    jacobian = need_grad and backward == "analytic" and not tex.requires_grad and (
        not sample_rows or sample_bytes <= _sample_jacobian_budget(str(A.device)))
    N = A.shape[-1]
    T = _tile_size(N, tile)
    plain = not (need_grad or forward_mode or tangent or recording or _in_functorch())

    one_tile = len(_tile_ranges(N, T)) == 1

    def tiles(x):  # split once per view (slicing per tile would zero-fill a full-size gradient per tile)
        return (x,) if one_tile else x.split(T, dim=-1)

    views = []
    for bi in range(B):
        view = (rows[0][bi], rows[1][bi], rows[2][bi], rows[3][bi], texs[bi][None], pzs[bi], radii[bi], kh, weights,
                H, W, range_check, lookup, tau, chunk, T)
        if forward_mode:
            views.append(_ViewOcclusionJvp.apply(*view)[0])
        elif jacobian:
            views.append(_ViewOcclusion.apply(*view, sample_rows))
        elif need_grad and backward == "analytic":
            views.append(_ViewRecompute.apply(*view))
        elif plain:  # nothing to record: in place, without a graph
            with torch.no_grad():
                views.append(_view_sums(*view))
        else:  # the checkpoint backward, or inside torch.func transforms: autograd's own graph, tile by tile
            parts = []
            for a0, a1, a2, a3, pzt in zip(*(tiles(rows[r][bi]) for r in range(4)), tiles(pzs[bi])):
                acc = None
                for _, _, khc, wkc in _chunks(kh, weights, chunk):
                    args = (a0, a1, a2, a3, texs[bi][None], pzt, radii[bi], khc, wkc, H, W, range_check, lookup, tau)
                    part = checkpoint(_chunk_occlusion, *args, use_reentrant=False) if need_grad else \
                        _chunk_occlusion(*args)
                    acc = part if acc is None else acc + part
                parts.append(acc)
            views.append(parts[0] if len(parts) == 1 else torch.cat(parts))
    return torch.stack(views)


def _product_views(product: Product, tex, pz, radius, kh, weights, H, W, range_check, lookup, tau, chunk, tile):
    """:func:`occlusion_sums`' ``(B, N)`` of coefficients given as a :class:`Product`, one
    :class:`_ViewRecomputeProduct` per view (the G-buffer gradients on the fused CPU kernel)."""
    B, N = product.X.shape[0], product.X.shape[-1]
    T = _tile_size(N, tile)
    # one view: squeeze, whose backward is a view (unbind's would stack a copy)
    Ms, Xs = ((product.M.squeeze(0),), (product.X.squeeze(0),)) if B == 1 else (product.M.unbind(0),
                                                                                 product.X.unbind(0))
    texs, pzs, radii = tex.unbind(0), pz.unbind(0), radius.unbind(0)
    return torch.stack([_ViewRecomputeProduct.apply(Ms[b], Xs[b], texs[b][None], pzs[b], radii[b], kh, weights,
                                                    H, W, range_check, lookup, tau, chunk, T)
                        for b in range(B)])


@torch.library.custom_op("ssao_torch::occlusion_sums", mutates_args=())
def _occlusion_sums_opaque(A: torch.Tensor, tex: torch.Tensor, pz: torch.Tensor, radius: torch.Tensor,
                           kh: torch.Tensor, weights: torch.Tensor | None, H: int, W: int, range_check: str,
                           lookup: str, tau: float, chunk: int, tile: int) -> torch.Tensor:
    """:func:`occlusion_sums` without a graph, as one op that ``torch.compile`` does not trace into:
    on the CPU the fused Numba values kernel where it may run (:func:`_numba_sums`), else an eager
    loop over the tiles, each tile's chunks through :func:`_compiled_chunk` (inductor's fused
    elementwise form of one tile: its buffers stay in cache, unlike fused whole-view chunks, and
    the compile time does not grow with the number of tiles). Used only under ``torch.compile``,
    when nothing needs a gradient and the kernel may run or a view has more than one tile (README
    "Benchmarks")."""
    with torch.no_grad():
        out = _numba_sums_outside_dynamo()(A, tex, pz, radius, kh, weights, H, W, range_check, lookup, tau, chunk,
                                           tile)
        if out is not None:
            return out
        return _views_sums(A, tex, pz, radius, kh, weights, H, W, range_check, lookup, tau, chunk, tile,
                           _compiled_chunk())


def _views_sums(A, tex, pz, radius, kh, weights, H, W, range_check, lookup, tau, chunk, tile, chunk_fn):
    """``(B, N)``: :func:`_view_sums` of each view of the opaque op's inputs (``chunk_fn``: see there)."""
    N = A.shape[-1]
    return torch.stack([_view_sums(*(A[bi, r] for r in range(4)), tex[bi:bi + 1], pz[bi], radius[bi], kh, weights,
                                   H, W, range_check, lookup, tau, chunk, min(tile, N), chunk_fn)
                        for bi in range(A.shape[0])])


@functools.cache
def _numba_sums_outside_dynamo():
    """:func:`_numba_sums` outside dynamo's frame hook (``torch.compiler.disable``; wrapped on first
    use: the decorator imports ``torch._dynamo``, which ``import ssao_torch`` does not)."""
    return torch.compiler.disable(_numba_sums)


def _numba_sums(A, tex, pz, radius, kh, weights, H, W, range_check, lookup, tau, chunk, tile):
    """``(B, N)`` sums from the Numba values kernel (:func:`_views_sums`, whose :func:`_view_sums`
    calls it here), or ``None`` where it may not run. Called by the opaque op through
    :func:`_numba_sums_outside_dynamo`: the op runs inside a compiled function's frames, where
    :func:`ssao_torch._numba.in_compiled_region` would keep Numba off."""
    if not _ssao_numba.usable(A, tex, pz, radius, kh, weights):
        return None
    return _views_sums(A, tex, pz, radius, kh, weights, H, W, range_check, lookup, tau, chunk, tile, None)


@functools.cache
def _compiled_chunk():
    """:func:`_chunk_occlusion` compiled on its own (one tile: its elementwise work fused around the
    opaque lookup), for the loop of :func:`_occlusion_sums_opaque`; built on first use."""
    return torch.compile(_chunk_occlusion, fullgraph=True, dynamic=True)


@_occlusion_sums_opaque.register_fake
def _(A, tex, pz, radius, kh, weights, H, W, range_check, lookup, tau, chunk, tile):
    return A.new_empty(A.shape[0], A.shape[-1])
