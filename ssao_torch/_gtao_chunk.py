"""The GTAO pass with a hand-derived backward (private; used by :func:`ssao_torch.gtao.gtao`).

:class:`_GTAOPass` runs every chunk of the pass (:func:`ssao_torch.gtao._chunk_sum`, the one
forward: the values are the same as without gradients) and, in the same forward, the chunk's
reverse pass with a unit output gradient per pixel: each slice's part (:func:`_slice_reverse`,
sample level) right after that slice's samples, while they are still in cache, then the
normal's (:func:`_normal_reverse`). Every output pixel's slice sum depends on its own centre
depth and normal, on the per-view settings and on the depths its samples read; so the reverse
pass gives, per pixel, the derivatives to its own inputs

* ``J``: ``(B, 8, H, W)``: centre depth, normal (3), effective radius, falloff range,
  sample distribution power, thin-occluder compensation (only the channels that need gradients);

and, per sample, the derivative to the depth it read (``coef``, kept with the sample's lookup —
the bilinear grid point, or the nearest texel's int32 index — only when the depth texture needs
a gradient). A plain backward is then ``g · J`` (summed over the pixels for the settings) and,
per chunk for the texture, one ``grid_sampler_2d_backward`` (bilinear) or ``index_add_``
(nearest; on the CPU :func:`ssao_torch._gtao_numba.scatter_texture`, the same additions in one
pass) of ``g · coef``: no recomputation, no autograd graph of sample size (memory ``O(B·H·W)``
plus, with a depth gradient, 3 numbers per sample point).

On the CPU, where the fused Numba kernel may run (:func:`_kernel_jacobians`), the forward is one
pass of :func:`ssao_torch._gtao_numba.pass_jacobians` instead of the chunks: the same values,
``J`` and per-sample outputs to rounding (the same formulas and conventions), the per-sample
outputs written once for the whole view and handed to the backward as views of the plan's row
blocks. The chunk forward and its hand reverse here stay the reference form (CUDA,
``SSAO_TORCH_NUMBA=0``) that the tests compare it with.

Under ``create_graph=True`` the backward is the Function :class:`_PassVJP` (the same ``g · J``):
its own backward to ``g`` — the second pass of the fitter's ``double_vjp`` Jacobian — is the
adjoint from the same ``J`` (no recomputation), and to the inputs (second derivatives, e.g. a
Hessian-vector product) autograd's recomputation of every chunk, run only when the engine's
current backward reaches an input; a third order is autograd's throughout. Every order is exact.

The derivatives replicate autograd's conventions of the reference ops exactly (``clamp`` passes
the gradient at its bounds, ``abs``/``sign`` have gradient 0 at 0, ``maximum`` splits a tie in
halves and ``amax`` evenly, ``sqrt`` of ``max(x, eps)`` has gradient 0 below ``eps``, ``pow``'s
exponent gradient is 0 at base 0). The one difference: the view vector (a function of the pixel
only, mathematically independent of the depth) is treated as a constant, where autograd of the
reference would differentiate the rounding of ``−c/|c|``.

The reference is the plain autograd graph of the same :func:`~ssao_torch.gtao._chunk_sum`
(``backward="autograd"`` in :func:`ssao_torch.gtao._gtao`); the tests compare the two.
"""
from __future__ import annotations

import torch

from ._math import finite_grid
from .gtao import (_CENTER_Z_SCALE, _FAST_HALF_PI, _FAST_K, _LEN_FLOOR, _PI_HALF, _PROJ_NORMAL_FUDGE, _SQRT_EPS,
                   _chunk_sum)

__all__ = ["pass_sums"]

#: J channels
_JZ, _JN, _JR, _JFR, _JSDP, _JTHIN = 0, 1, 4, 5, 6, 7


def _cpu_all(cond: torch.Tensor) -> bool:
    """``bool(cond)`` of a 0-d test on the CPU (a shortcut worth taking there: an elementwise select
    costs ~20× a multiply); ``False`` on other devices, where reading it would be a host sync per
    chunk and the select is cheap."""
    return cond.device.type == "cpu" and bool(cond)


def _mask_ge(x: torch.Tensor, v: float, t: torch.Tensor) -> torch.Tensor:
    """``where(x >= v, t, 0)``, skipping the (slow, on the CPU) elementwise select when every ``x >= v``."""
    if _cpu_all(x.amin() >= v):
        return t
    return torch.where(x >= v, t, torch.zeros((), dtype=t.dtype, device=t.device))


def _kept(x: torch.Tensor, clamped: torch.Tensor) -> torch.Tensor:
    """``1.0`` where ``clamp`` left ``x`` as it was (``x == clamped``: autograd's clamp passes the
    gradient there, bounds included), else ``0.0`` — a float compare (no bool mask, no select:
    on the CPU those cost several times a float op)."""
    return _feq(x, clamped)


def _feq(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a == b`` as a float 0/1 tensor of the broadcast shape, in ``a``'s dtype."""
    return torch.eq(a, b, out=a.new_empty(torch.broadcast_shapes(a.shape, b.shape)))


def _all_finite(t: torch.Tensor) -> bool:
    """Every entry finite (CPU: checked; elsewhere ``False`` without a sync: the guarded form runs)."""
    return _cpu_all(t.abs().amax() < float("inf")) if t.numel() else True


def _dfacos(x: torch.Tensor) -> torch.Tensor:
    """d/dx of :func:`ssao_torch.gtao._fast_acos` as autograd differentiates it (0 at x = 0, the
    ``sqrt`` floor's gradient 0 below ``_SQRT_EPS``)."""
    a = x.abs()
    one_m = 1.0 - a
    sq = torch.sqrt(one_m.clamp_min(_SQRT_EPS))
    dsq = _mask_ge(one_m, _SQRT_EPS, -0.5 / sq)
    dres = _FAST_K * sq + (_FAST_K * a + _FAST_HALF_PI) * dsq
    return dres * torch.sgn(x).abs()


#: the slice-level intermediates of :func:`~ssao_torch.gtao._chunk_sum`'s ``keep`` (slice dim 1)
_SLICE_KEYS = ("cphi", "sphi", "s", "base", "bp", "plen_f", "n_ang", "sin_n")


def _slice_reverse(c: dict, kk: dict, kidx: int, hc, h0, h1, tex, needs: dict, H: int, W: int, steps: int,
                   lookup: str, tau: float, acc: dict) -> None:
    """The reverse pass of slice ``kidx`` of one chunk with output gradient 1 at every pixel, not
    summed over pixels, run as soon as the slice's samples are computed (their intermediates ``kk``
    are still in cache): the integral's derivative to the slice's horizons, the per-side max and
    everything at sample level.

    ``c``: the chunk's pixel- and slice-level intermediates (:func:`~ssao_torch.gtao._chunk_sum`'s
    ``keep``), ``kk``: the slice's sample-level ones (:func:`~ssao_torch.gtao._horizons`'),
    ``hc (B, 2, 1, h, W)``, ``h0, h1 (B, 1, h, W)``: its horizons. ``needs``: which derivatives
    (keys ``tex, z, n, R, fr, sdp, thin``). Accumulates into ``acc``: per-pixel ``(B, h, W)``
    derivatives under the keys ``z`` (to the scaled centre z), ``R, fr, sdp, thin`` (summed over
    the slices), and appends per slice to ``t0, t1`` (``(B, 1, h, W)``, for
    :func:`_normal_reverse`), ``g_low`` (``(B, 2, 1, 1, h, W)``, with ``needs["n"]``) and, with
    ``needs["tex"]``, ``coef`` ``(B, 2, 1, T, h, W)`` (the derivative to each sample's read depth)
    with ``look``, its lookup (bilinear grid or texel indices).
    """
    k = dict(c)
    for name in _SLICE_KEYS:
        k[name] = c[name][:, kidx:kidx + 1]
    k["low"] = c["low"][:, :, kidx:kidx + 1]
    k.update(kk)
    k["hc"], k["h0"], k["h1"] = hc, h0, h1
    out = acc
    B, K, h, Wd = k["n_ang"].shape
    zero = torch.zeros((), dtype=k["z"].dtype, device=k["z"].device)
    bilinear = lookup == "bilinear"
    need_pos = needs["tex"] or needs["z"] or (bilinear and (needs["R"] or needs["sdp"]))
    need_samples = need_pos or needs["R"] or needs["fr"] or needs["thin"] or needs["sdp"] and bilinear
    # ---- integral: Σ_K plen_f · (iarc0 + iarc1) --------------------------------------------------------
    plen_f, n_ang, sin_n, h0, h1 = k["plen_f"], k["n_ang"], k["sin_n"], k["h0"], k["h1"]
    t0 = torch.sin(2.0 * h0 - n_ang)
    t1 = torch.sin(2.0 * h1 - n_ang)
    g_h0 = plen_f * (sin_n + t0) * 0.5
    g_h1 = plen_f * (sin_n + t1) * 0.5
    hc = k["hc"]                                                     # (B, 2, K, h, W)
    g_hc = torch.stack((g_h1 * _dfacos(hc[:, 0]), -g_h0 * _dfacos(hc[:, 1])), dim=1)
    # ---- the per-side max (smooth or exact) over the low horizon and the samples ---------------------
    low, shc = k["low"], k["shc"]                                     # (B, 2, K, 1, h, W), (B, 2, K, T, h, W)
    g4 = g_hc.unsqueeze(3)
    if tau == 0.0:
        # maximum(low, amax(shc)): a tie splits in halves, amax's ties evenly (autograd's rules), as
        # float indicators (no select): sign(low − mv) ∈ {−1, 0, 1}, mv − shc >= 0
        mv = shc.amax(dim=3, keepdim=True)
        gl = torch.sign(low - mv).add_(1.0).mul_(0.5)                 # 1 above, ½ tied, 0 below
        g_low = g4 * gl
        eq = _feq(shc, mv)                                            # 1 at the maxima
        g_c = (g4 * (1.0 - gl) / eq.sum(dim=3, keepdim=True)) * eq
    else:
        # m + Σ e·(v − m) / Σ e (m the max, a constant): d/dv_i = w_i · (1 + ((v_i − m) − corr)/τ), w_i = e_i / Σ e,
        # corr = result − m (the low horizon and the samples; exact 0 in the bracket's difference for ties with m)
        g4w = g4 * k["inv_den"]
        m, corr = k["m"], k["corr"]
        g_low = torch.sub(low, m).sub_(corr).mul_(1.0 / tau).add_(1.0).mul_(k["e_low"]).mul_(g4w)
        g_c = torch.sub(shc, m).sub_(corr).mul_(1.0 / tau).add_(1.0).mul_(k["e_smp"]).mul_(g4w)
    # ---- sample level ----------------------------------------------------------------------------------
    wgt = k["wgt"]
    if needs["n"]:                                                    # lerp(low, shc, wgt): the low horizon's share
        g_low = g_low + (g_c - g_c * wgt).sum(dim=3, keepdim=True)
    if need_samples:
        q, inv_fr = k["q"], k["inv_fr"]
        # d/dq of clamp(q, 0, 1) passes where 0 <= q <= 1, i.e. where the clamp left q as it was
        if k["pos"] is None:
            g_q = (g_c * k["diff"]).mul_(_kept(q, wgt)).mul_(inv_fr)   # d/d(R − fbase)
        else:
            g_q = torch.where((q >= 0.0) & (q <= 1.0) & k["pos"], g_c * k["diff"], zero).mul_(inv_fr)
        R, fr_b = k["R"].unsqueeze(1), k["fr_b"]
        red = lambda t: t.sum(dim=(1, 2, 3))                          # (B, 2, K, T, h, W) → (B, h, W)
        R3 = R.reshape(B, 1, 1)
        if needs["R"] or needs["fr"]:                                 # d/d fr_abs = −g_q · q; fr_abs = fr · R
            red_gqq = red(g_q * q)
            if needs["R"]:
                _acc(out, "R", red(g_q) - fr_b.reshape(B, 1, 1) * red_gqq)
            if needs["fr"]:
                _acc(out, "fr", -red_gqq * R3)
        # fbase = sqrt(arg_f), arg_f = dxy2 + dz2 · tk²: d/d arg_f (0 below the floor)
        fbase, dz2, tk = k["fbase"], k["dz2"], k["tk"]
        g_fa = _mask_ge(k["arg_f"], _SQRT_EPS, g_q).div(fbase)       # −2 · d/d arg_f (the factor folded below)
        if needs["thin"]:
            _acc(out, "thin", red(g_fa * dz2) * (-tk.reshape(B, 1, 1)))
        if need_pos:
            dist, dx, dy, dz = k["dist"], k["dx"], k["dy"], k["dz"]
            vx, vy, vz = (k[c].unsqueeze(1) for c in ("vx", "vy", "vz"))
            g_nd = (g_c * wgt).div_(dist)                             # d/d(n · d) of shc = (n · d) / dist
            g_da = _mask_ge(k["arg_d"], _SQRT_EPS, g_nd * k["shc_raw"]).div_(dist)   # −2 · d/d arg_d
            g_z2 = torch.addcmul(g_da, g_fa, tk * tk)                # −2 · d/d dz2
            g_xy2 = g_fa.add_(g_da)                                   # −2 · d/d dxy2 (g_fa reused in place)
            g_dx = torch.addcmul(g_nd * vx, dx, g_xy2, value=-1.0)
            g_dy = torch.addcmul(g_nd * vy, dy, g_xy2, value=-1.0)
            g_dz = torch.addcmul(g_nd * vz, dz, g_z2, value=-1.0)
            qx, qy, sz = k["qx"], k["qy"], k["sz"]
            coef = torch.addcmul(torch.addcmul(g_dz, g_dx, qx), g_dy, qy)   # d/d(sample depth)
            if needs["tex"]:
                out["coef"].append(coef)
                out["look"].append(k["grid"] if bilinear else k["idx"])
            g_z = -(k["kx"].reshape(-1, 1, Wd) * red(g_dx) + k["ky"].reshape(-1, h, 1) * red(g_dy) + red(g_dz))
            if bilinear and (needs["z"] or needs["R"] or needs["sdp"]):
                gg = torch.ops.aten.grid_sampler_2d_backward(      # (finite_grid: ATen crashes at NaN)
                    coef.reshape(B, 1, -1, Wd), tex, finite_grid(k["grid"]), 0, 1, False, [False, True])[1]
                gg = gg.reshape(B, 2, K, steps, h, Wd, 2)
                g_gx = torch.addcmul(gg[..., 0], g_dx.mul_(sz), k["hx"])    # g_dx, g_dy reused in place
                g_gy = torch.addcmul(gg[..., 1], g_dy.mul_(sz), k["hy"])
                g_offx = (g_gx[:, 0] - g_gx[:, 1]).mul_(2.0 / W)       # (B, K, T, h, W): sides ±
                g_offy = (g_gy[:, 0] - g_gy[:, 1]).mul_(2.0 / H)
                g_sssr = (g_offx * k["cphi"]).sub_(g_offy * k["sphi"])
                ssr, s = k["ssr"], k["s"]                             # (B, 1, 1, h, W), (B, K, T, h, W)
                g_s = g_sssr * ssr
                rk = lambda t: t.sum(dim=(1, 2))                      # (B, K, T, h, W) → (B, h, W)
                ssr3, mins3 = ssr.reshape(B, h, Wd), k["min_s"].reshape(B, h, Wd)
                g_ssr = rk(g_sssr * s) - rk(g_s) * mins3 / ssr3
                if needs["sdp"]:
                    base, bp = k["base"], k["bp"]
                    if _cpu_all(base.amin() > 0):
                        _acc(out, "sdp", rk(g_s * bp * torch.log(base)))
                    else:                                             # pow's exponent gradient: 0 at base 0
                        _acc(out, "sdp", rk(torch.where(base > 0, g_s * bp * torch.log(torch.where(base > 0, base, 1.0)),
                                                        zero)))
                if needs["R"]:
                    _acc(out, "R", g_ssr * ssr3 / R3)
                g_z = g_z - g_ssr * ssr3 / k["z"].reshape(B, h, Wd)
            _acc(out, "z", g_z)
    out["t0"].append(t0)
    out["t1"].append(t1)
    if needs["n"]:
        out["g_low"].append(g_low)


def _acc(acc: dict, key: str, v: torch.Tensor) -> None:
    acc[key] = v if key not in acc else acc[key] + v


def _new_acc() -> dict:
    """The accumulator of :func:`_slice_reverse` for one chunk."""
    return {"t0": [], "t1": [], "g_low": [], "coef": [], "look": []}


def _normal_reverse(k: dict, acc: dict, needs: dict) -> dict:
    """The rest of one chunk's reverse pass once every slice ran :func:`_slice_reverse`: with
    ``needs["n"]``, the derivative to the normal ``acc["n"] (B, 3, h, W)`` (through the low
    horizons, the projected normal's angle and length). ``k``: the chunk's ``keep``. Returns
    ``acc`` (per-pixel derivatives under ``needs``' keys; ``coef`` ``(B, 2·K·T, h, W)`` and
    ``look`` (grid ``(B, 2·K·T·h, W, 2)`` or indices ``(B, 2·K·T, h, W)``) in the same order,
    slice-major, when ``needs["tex"]``)."""
    out = acc
    B, K, h, Wd = k["n_ang"].shape
    if needs["tex"]:
        out["coef"] = torch.cat([t.reshape(B, -1, h, Wd) for t in out["coef"]], dim=1)
        look = out["look"]                                            # grids (B, 2·T·h, W, 2) or texel indices
        out["look"] = torch.cat(look if look[0].is_floating_point() else [t.reshape(B, -1, h, Wd) for t in look],
                                dim=1)
    plen_f, n_ang, h0, h1 = k["plen_f"], k["n_ang"], k["h0"], k["h1"]
    t0, t1 = torch.cat(out["t0"], dim=1), torch.cat(out["t1"], dim=1)
    # ---- the normal: low horizons, the projected normal's angle and length ---------------------------
    if needs["n"]:
        g_low = torch.cat(out["g_low"], dim=2).squeeze(3)             # (B, 2, K, h, W)
        cos_n = k["cos_n"]
        g_n = plen_f * (2.0 * (h0 + h1) * torch.cos(n_ang) - t0 - t1) * 0.25
        g_n = g_n - torch.sin(n_ang + _PI_HALF) * g_low[:, 0] - torch.sin(n_ang - _PI_HALF) * g_low[:, 1]
        g_cos = plen_f * 0.5 + g_n * k["sign_n"][:, :, 0] * _dfacos(cos_n)
        plen, plen2, cos_q = k["plen"][:, :, 0], k["plen2"][:, :, 0], k["cos_q"][:, :, 0]
        pc = plen.clamp_min(_LEN_FLOOR)
        g_r = g_cos * _kept(cos_q, cos_n)
        g_pdv = g_r / pc
        g_plen = (1.0 - _PROJ_NORMAL_FUDGE) * (k["iarc0"] + k["iarc1"])
        g_plen = g_plen - _mask_ge(plen, _LEN_FLOOR, g_r * cos_q / pc)
        g_pl = _mask_ge(plen2, _SQRT_EPS, g_plen / plen)
        sq = lambda t: t.reshape(B, -1, h, Wd)
        vx, vy, vz = (k[c].reshape(B, 1, h, Wd) for c in ("vx", "vy", "vz"))
        gpx = g_pl * sq(k["px"]) + g_pdv * vx
        gpy = g_pl * sq(k["py"]) + g_pdv * vy
        gpz = g_pl * sq(k["pz"]) + g_pdv * vz
        axx, axy, axz = sq(k["axx"]), sq(k["axy"]), sq(k["axz"])
        dot = axx * gpx + axy * gpy + axz * gpz
        out["n"] = torch.stack(((gpx - axx * dot).sum(1), (gpy - axy * dot).sum(1), (gpz - axz * dot).sum(1)), dim=1)
    return out


class _GTAOPass(torch.autograd.Function):
    """All chunks of the pass, forward with the per-pixel Jacobian (see the module docstring).

    Inputs: ``tex (B, 1, H, W)``, ``d_c (B, 1, H, W)``, ``nrm (B, 3, H, W)`` (XeGTAO space,
    normalised), ``effr, fr, sdp, thin (B,)``, then the non-differentiable ``noise``, ``consts``
    and the pass's configuration ``cfg``. Output: ``(B, H, W)`` Σ over the slices.
    """

    @staticmethod
    def forward(ctx, tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, cfg, period):
        plan, H, W, slices, steps, lookup, tau, hard_edge = cfg
        ni = ctx.needs_input_grad
        needs = {"tex": ni[0], "z": ni[1], "n": ni[2], "R": ni[3], "fr": ni[4], "sdp": ni[5] and lookup == "bilinear",
                 "thin": ni[6]}
        B = d_c.shape[0]
        # the samples' positions only matter with a depth gradient or (bilinear) through the positions
        need_pos = needs["tex"] or needs["z"] or (lookup == "bilinear" and (needs["R"] or needs["sdp"]))
        kern = _kernel_jacobians(tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, cfg, needs, period)
        if kern is not None:
            total, J, coefs = kern
            ctx.save_for_backward(tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, J, *(t for c in coefs for t in c))
            ctx.cfg = cfg
            return total
        total = d_c.new_zeros(B, H, W)
        J = d_c.new_zeros(B, 8, H, W)
        coefs = []
        for ids, (r0, r1) in plan:
            keep, acc = {}, _new_acc()

            def on_slice(kidx, hc, h0, h1, kk, keep=keep, acc=acc):
                _slice_reverse(keep, kk, kidx, hc, h0, h1, tex, needs, H, W, steps, lookup, tau, acc)
            total[:, r0:r1] += _chunk_sum(tex, d_c[:, :, r0:r1], nrm[:, :, r0:r1], noise[r0:r1], consts, effr, fr,
                                            sdp, thin, ids, (r0, r1), H, W, slices, steps, lookup, tau, hard_edge,
                                            keep=keep, on_slice=on_slice, lean=not need_pos)
            rev = _normal_reverse(keep, acc, needs)
            if needs["z"]:
                J[:, _JZ, r0:r1] += rev["z"]
            if needs["n"]:
                J[:, _JN:_JN + 3, r0:r1] += rev["n"]
            for key, ch in (("R", _JR), ("fr", _JFR), ("sdp", _JSDP), ("thin", _JTHIN)):
                if needs[key]:
                    J[:, ch, r0:r1] += rev[key]
            if needs["tex"]:
                coefs.append((rev["coef"], rev["look"]))
            del keep, rev
        # saved through autograd (freed after backward unless retain_graph): per sample, only with a depth gradient
        ctx.save_for_backward(tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, J, *(t for c in coefs for t in c))
        ctx.cfg = cfg
        return total

    @staticmethod
    def backward(ctx, g):
        tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, J, *flat = ctx.saved_tensors
        needs = tuple(ctx.needs_input_grad[:7])
        if torch.is_grad_enabled():
            # create_graph: the same g · J as a Function of g and the inputs (_PassVJP) whose own backward
            # is J again for g (the fitter's double_vjp Jacobian) and autograd's recomputation for the inputs
            ins = tuple(x.view_as(x) for x in (tex, d_c, nrm, effr, fr, sdp, thin))   # non-leaf: see _will_run
            outs = _PassVJP.apply(g, *ins, noise, consts, J, ctx.cfg, needs, *flat)
            it = iter(outs)
            return tuple(next(it) if n else None for n in needs) + (None, None, None, None)
        return _vjp_from_jacobian(g, tex, d_c, J, flat, ctx.cfg, needs, (effr, fr, sdp, thin)) + (None,) * 4


def _kernel_jacobians(tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, cfg, needs, period: int):
    """The forward of :class:`_GTAOPass` from the fused Numba kernel
    (:func:`ssao_torch._gtao_numba.pass_jacobians`: the values, ``J`` and the per-sample
    derivatives in one pass, no torch ops of sample size) where it may run — the CPU,
    :func:`ssao_torch.gtao._kernel_usable`, every chunk of the plan holding all slices — else
    ``None``. Returns ``(total (B, H, W), J (B, 8, H, W), coefs)``, ``coefs`` per chunk of the
    plan ``(coef (B, 2·K·T, h, W), lookup)`` in the torch path's order (slice-major; the texel
    indices ``(B, 2·K·T, h, W)`` or the grid as a ``(B, 2·K·T, h, W, 2)`` view, which the backward
    reshapes to the torch path's ``(B, 2·K·T·h, W, 2)``), views of one whole-view tensor, empty
    without a texture gradient."""
    from .gtao import _kernel_usable

    plan, H, W, slices, steps, lookup, tau, hard_edge = cfg
    if not all(list(ids) == list(range(slices)) for ids, _ in plan):
        return None
    if not _kernel_usable(tex, d_c, nrm, effr, fr, sdp, thin, consts, noise):
        return None
    from . import _gtao_numba

    total, J, coef, look = _gtao_numba.pass_jacobians(tex, d_c, nrm, noise, consts, effr, fr, sdp, thin, H, W, slices,
                                                      steps, lookup, tau, hard_edge is False, period, needs)
    coefs = []
    if needs["tex"]:
        B, K, T = d_c.shape[0], slices, steps
        coef = coef.view(B, 2 * K * T, H, W)
        look = look.view((B, 2 * K * T, H, W, 2) if lookup == "bilinear" else (B, 2 * K * T, H, W))
        for ids, (r0, r1) in plan:                  # views of the row blocks (no copy: a bilinear grid
            coefs.append((coef[:, :, r0:r1], look[:, :, r0:r1]))   # block is reshaped in the backward)
    return total, J, coefs


def _vjp_from_jacobian(g, tex, d_c, J, flat, cfg, needs, settings):
    """The plain backward of :class:`_GTAOPass`: ``(d_tex, d_z, d_n, d_R, d_fr, d_sdp, d_thin)``
    (``None`` where not needed) from the per-pixel Jacobian ``J`` and the per-sample ``flat``
    (per chunk ``coef (B, 2·K·T, h, W)`` and its lookup: the grid ``(B, 2·K·T·h, W, 2)`` (bilinear)
    or the texel indices ``(B, 2·K·T, h, W)`` (nearest), slice-major)."""
    plan, H, W, slices, steps, lookup, tau, hard_edge = cfg
    effr, fr, sdp, thin = settings
    B = d_c.shape[0]
    # pixels that do not reach the result (background: g = 0) may hold overflowing derivatives: 0 · inf must
    # stay 0, not NaN (the elementwise select only when some derivative is not finite: it is slow on the CPU)
    zero = g.new_zeros(())
    j_ok = _all_finite(J)
    live = None if j_ok else g != 0
    gl = g
    pix = (lambda ch: J[:, ch] * gl) if j_ok else (lambda ch: torch.where(live, J[:, ch] * gl, zero))
    d_tex = None
    if needs[0]:
        d_tex = torch.zeros_like(tex)
        for (ids, (r0, r1)), coef, grid in zip(plan, flat[0::2], flat[1::2]):
            if lookup != "bilinear" and _scatter(d_tex, coef, grid, gl, r0):
                continue                                    # the CPU's fused scatter (same sums)
            gc = coef * gl[:, None, r0:r1]
            if not _all_finite(coef):
                gc = torch.where((gl != 0)[:, None, r0:r1], gc, zero)
            if lookup == "bilinear":                    # (grid: (B, 2·K·T·h, W, 2), or the kernel's block view)
                d_tex += torch.ops.aten.grid_sampler_2d_backward(
                    gc.reshape(B, 1, -1, W), tex, finite_grid(grid.reshape(B, -1, W, 2)), 0, 1, False,
                    [True, False])[0]
            else:                                           # grid: the texel indices (nearest)
                d_tex.view(-1).index_add_(0, grid.reshape(-1), gc.reshape(-1))
    d_z = (pix(_JZ) * _CENTER_Z_SCALE)[:, None] if needs[1] else None
    d_n = None
    if needs[2]:
        d_n = J[:, _JN:_JN + 3] * gl[:, None]
        if not j_ok:
            d_n = torch.where(live[:, None], d_n, zero)
    red = lambda ch, ref: pix(ch).sum(dim=(1, 2)).reshape(ref.shape)
    d_R = red(_JR, effr) if needs[3] else None
    d_fr = red(_JFR, fr) if needs[4] else None
    d_sdp = (red(_JSDP, sdp) if lookup == "bilinear" else torch.zeros_like(sdp)) if needs[5] else None
    d_thin = red(_JTHIN, thin) if needs[6] else None
    return d_tex, d_z, d_n, d_R, d_fr, d_sdp, d_thin


def _scatter(d_tex, coef, look, g, r0: int) -> bool:
    """The nearest texture gradient of one chunk by :func:`ssao_torch._gtao_numba.scatter_texture`
    (one pass: no ``coef · g`` temporary, the ``index_add_``'s additions in its order) where it
    may run (the CPU, Numba on, plain tensors); ``False`` elsewhere (the caller's torch ops run)."""
    from . import _numba

    if not _numba.switched_on() or d_tex.device.type != "cpu" or not _numba.plain_cpu(d_tex, coef, look, g):
        return False
    from . import _gtao_numba

    return _gtao_numba.scatter_texture(d_tex, coef, look, g, r0)


def _will_run(x: torch.Tensor) -> bool:
    """True if the autograd engine's current backward will run ``x``'s node (``x`` non-leaf); True
    when unknown."""
    try:
        return bool(torch._C._will_engine_execute_node(x.grad_fn))
    except (RuntimeError, AttributeError, TypeError):
        return True


class _PassVJP(torch.autograd.Function):
    """:class:`_GTAOPass`'s backward as a Function (used under ``create_graph=True``).

    Forward: the needed gradients ``g · J`` (:func:`_vjp_from_jacobian`). Backward, for the output
    gradients ``G``: to ``g`` the adjoint of that linear map from the same ``J`` (``J · G`` per pixel,
    and for the texture ``coef · G`` at each sample's lookup (bilinear or the texel); non-finite derivatives count as 0, as
    in the forward) — what ``jacobian_double_vjp``'s second pass needs, no recomputation; to the
    inputs (second derivatives) autograd's recomputation of every chunk, only when the running
    backward reaches an input (a Hessian-vector product) — exact. Under ``create_graph`` again
    (third order) everything comes from the recomputation with a graph.
    """

    @staticmethod
    def forward(ctx, g, tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, J, cfg, needs, *flat):
        outs = _vjp_from_jacobian(g, tex, d_c, J, flat, cfg, needs, (effr, fr, sdp, thin))
        ctx.save_for_backward(g, tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, J, *flat)
        ctx.cfg, ctx.needs = cfg, needs
        return tuple(o for o in outs if o is not None)

    @staticmethod
    def backward(ctx, *gouts):
        g, tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, J, *flat = ctx.saved_tensors
        cfg, needs = ctx.cfg, ctx.needs
        plan, H, W, slices, steps, lookup, tau, hard_edge = cfg
        inputs = (tex, d_c, nrm, effr, fr, sdp, thin)
        it = iter(gouts)
        G_ = [next(it) if n else None for n in needs]
        ni = ctx.needs_input_grad
        want = [bool(ni[1 + i]) and needs_i is not None and _will_run(x) for i, (x, needs_i) in
                enumerate(zip(inputs, G_))]
        if torch.is_grad_enabled():          # third order: everything by autograd, with a graph
            return (_second_order_graph(g, inputs, noise, consts, cfg, needs, G_, True, ni[0], want)
                    + (None,) * len(flat))
        d_g = _adjoint(J, flat, G_, cfg, g) if ni[0] else None
        d_in = (None,) * 7
        if any(want):
            d_in = _second_order_graph(g, inputs, noise, consts, cfg, needs, G_, False, False, want)[1:8]
        return (d_g, *d_in) + (None,) * (5 + len(flat))


def _adjoint(J, flat, G_, cfg, g):
    """``∂⟨G, g · J⟩/∂g`` ``(B, H, W)``: the adjoint of :func:`_vjp_from_jacobian` (linear in ``g``).

    As there, a non-finite derivative meets a zero direction as 0 (the entry does not reach the
    result: 0, not 0 · inf = NaN); against a non-zero direction it stays inf/NaN, so a fitter's
    Jacobian shows it (the bridge refuses non-finite Jacobians) instead of a silent 0."""
    plan, H, W, slices, steps, lookup, tau, hard_edge = cfg
    zero = J.new_zeros(())

    def mul0(a, b):  # a · b, with 0 wherever b == 0 even if a is not finite
        return a * b if _all_finite(a) else torch.where(b == 0, zero, a * b)

    B = J.shape[0]
    acc = torch.zeros_like(g)
    Gt, Gz, Gn, GR, Gfr, Gsdp, Gthin = G_
    if Gz is not None:
        acc = acc + mul0(J[:, _JZ], Gz[:, 0] * _CENTER_Z_SCALE)
    if Gn is not None:
        acc = acc + mul0(J[:, _JN:_JN + 3], Gn).sum(1)
    for ch, Gs in ((_JR, GR), (_JFR, Gfr), (_JSDP, Gsdp if lookup == "bilinear" else None), (_JTHIN, Gthin)):
        if Gs is not None:
            acc = acc + mul0(J[:, ch], Gs.reshape(-1, 1, 1).expand(B, 1, 1))
    if Gt is not None:
        parts = []
        for (ids, (r0, r1)), coef, grid in zip(plan, flat[0::2], flat[1::2]):
            if lookup == "bilinear":
                smp = torch.nn.functional.grid_sample(Gt, finite_grid(grid.reshape(B, -1, W, 2)), mode="bilinear",
                                                      padding_mode="border", align_corners=False)
            else:                                           # grid: the texel indices (nearest)
                smp = Gt.reshape(-1).index_select(0, grid.reshape(-1))
            parts.append(((r0, r1), mul0(coef, smp.reshape(coef.shape)).sum(dim=1)))
        for (r0, r1), v in parts:
            acc = acc + torch.nn.functional.pad(v, (0, 0, r0, H - r1))
    return acc


def _second_order_graph(g, inputs, noise, consts, cfg, needs, G_, create_graph: bool, need_g: bool, want):
    """``∂⟨G, ∂⟨g, sums⟩/∂inputs⟩`` to ``g`` (if ``need_g``) and to the inputs flagged in ``want``, by
    autograd of a recomputation of every chunk. ``create_graph``: on the saved tensors themselves
    (a graph for higher orders), else on detached copies. Returns ``(d_g, 7 input grads, None...)``."""
    plan, H, W, slices, steps, lookup, tau, hard_edge = cfg
    with torch.enable_grad():
        if create_graph:
            ins = list(inputs)
            gg = g
        else:
            ins = [x.detach().requires_grad_(n or w) for x, n, w in zip(inputs, needs, want)]
            gg = g.detach().requires_grad_(need_g)
        tex, d_c, nrm, effr, fr, sdp, thin = ins
        first_wrt = [x for x, n in zip(ins, needs) if n]
        Gs = [Gi for Gi, n in zip(G_, needs) if n]
        second_wrt = ([gg] if need_g else []) + [x for x, w in zip(ins, want) if w]
        acc = [None] * len(second_wrt)
        for ids, (r0, r1) in plan:
            part = _chunk_sum(tex, d_c[:, :, r0:r1], nrm[:, :, r0:r1], noise[r0:r1], consts, effr, fr, sdp, thin, ids,
                              (r0, r1), H, W, slices, steps, lookup, tau, hard_edge)
            first = torch.autograd.grad(part, first_wrt, gg[:, r0:r1], create_graph=True, allow_unused=True)
            pairs = [(f, Gi) for f, Gi in zip(first, Gs) if f is not None and Gi is not None and f.requires_grad]
            if not pairs or not second_wrt:
                continue
            sec = torch.autograd.grad([f for f, _ in pairs], second_wrt, [Gi for _, Gi in pairs],
                                      create_graph=create_graph, allow_unused=True)
            acc = [a if b is None else b if a is None else a + b for a, b in zip(acc, sec)]
    it = iter(acc)
    d_g = (next(it) if need_g else None)
    if need_g and d_g is None:
        d_g = torch.zeros_like(g)
    d_in = []
    for x, w in zip(inputs, want):
        if not w:
            d_in.append(None)
            continue
        a = next(it)
        d_in.append(torch.zeros_like(x) if a is None else a)
    return (d_g, *d_in) + (None,) * 5


def pass_sums(tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, plan, H: int, W: int, slices: int, steps: int,
              lookup: str, tau: float, hard_edge, period: int) -> torch.Tensor:
    """Σ over the slices of every pixel, ``(B, H, W)``, through :class:`_GTAOPass` (shapes as there;
    ``period``: the noise's period in rows, for the CPU kernel's tables)."""
    cfg = (plan, H, W, slices, steps, lookup, tau, hard_edge)
    return _GTAOPass.apply(tex, d_c, nrm, effr, fr, sdp, thin, noise, consts, cfg, period)
