"""The fused Numba kernel of the SSAO chunk loop's derivatives (``ssao_torch._ssao_numba``).

On the CPU with Numba enabled and no graph of the backward needed, the backward of
``_ssao_chunk._ViewRecompute`` (G-buffer gradients) and the Jacobians kept by the forward of
``_ViewOcclusion`` (parameter gradients) come from one Numba kernel per view. The reference is
the torch path of the same call (``SSAO_TORCH_NUMBA=0``): every gradient (position, normal,
radius, bias, power, kernel, weights; with ``pixels=`` too), both lookups, every range check,
``tau = 0`` and ``tau > 0``, the torch path in several tiles and chunks. Tolerances are relative
to each gradient's scale (the kernel's sums run in another order): 1e-10 in float64, 1e-5 in
float32. Plus: a float64 gradcheck through the kernel, double backward (the graph path, no
kernel), and the switch itself (the kernel runs when enabled, never when not).
"""
from __future__ import annotations

import importlib
import itertools

import numpy as np
import pytest
import torch

import ssao_torch._ssao_numba as SN
from ssao_torch.kernel import sphere_kernel
from ssao_torch.settings import SSAOSettings
from ssao_torch.ssao import _ssao, ssao

from test_ssao import wavy

pytest.importorskip("numba")
pytestmark = pytest.mark.skipif(torch.backends.cpu.get_cpu_capability() not in SN._FMA_CAPABILITIES,
                                reason="ATen's scalar CPU kernels: the torch path runs (the kernel matches the "
                                       "vectorised kernels' FMA rounding)")

F64 = torch.float64
ssao_mod = importlib.import_module("ssao_torch.ssao")
COMBOS = list(itertools.product(["nearest", "bilinear"], ["none", "hard", "smooth"], [0.0, 0.1]))


@pytest.fixture
def runs(monkeypatch):
    """Counts the kernel's runs (``_ssao_numba._run``)."""
    seen = []
    orig = SN._run

    def counting(*a, **kw):
        seen.append(kw.get("ones", False))
        return orig(*a, **kw)

    monkeypatch.setattr(SN, "_run", counting)
    return seen


def _scene(dtype=F64):
    """Two views (9 × 11) of a bumpy surface with a background corner; 7 kernel offsets, weights."""
    pos, nrm, P = wavy(H=9, W=11, seed=5, dtype=F64)
    mask = torch.ones(1, 1, 9, 11, dtype=torch.bool)
    mask[:, :, :2, :3] = False
    pos, nrm = pos * mask, nrm * mask
    pos, nrm, mask, P = torch.cat((pos, pos * 1.1)), torch.cat((nrm, nrm)), torch.cat((mask, mask)), torch.cat((P, P))
    k = sphere_kernel(7, seed=3, dtype=F64)
    w = 0.2 + 2.0 * torch.rand(7, generator=torch.Generator().manual_seed(1), dtype=F64)
    return [t.to(dtype) if t.is_floating_point() else t for t in (pos, nrm, mask, P, k, w)]


def _grads(monkeypatch, numba: bool, lookup, range_check, tau, *, tex_grad=True, dtype=F64, pixels=None,
           weighted=True):
    """(ao, gradients of a weighted sum of the AO to position (if ``tex_grad``), normal, radius,
    bias, power, kernel, weights) with the Numba kernel on or off; the torch path in tiles of 12
    pixels and chunks of 3 samples."""
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "1" if numba else "0")
    pos, nrm, mask, P, k0, w0 = _scene(dtype)
    p = pos.clone().requires_grad_(tex_grad)
    n = nrm.clone().requires_grad_(True)
    r = torch.tensor([0.6, 0.9], dtype=dtype, requires_grad=True)
    b = torch.tensor(0.02, dtype=dtype, requires_grad=True)
    pw = torch.tensor(1.5, dtype=dtype, requires_grad=True)
    k = k0.clone().requires_grad_(True)
    w = w0.clone().requires_grad_(True) if weighted else None
    s = SSAOSettings(radius=r, bias=b, power=pw, kernel=k, weights=w, lookup=lookup, range_check=range_check,
                     tau=tau)
    monkeypatch.setattr(ssao_mod, "_DEFAULT_POINTS_CPU", 36)            # tiles of 12 pixels (chunk 3)
    ao = _ssao(s, p, n, P, mask=mask, chunk=3, pixels=pixels)
    gw = torch.rand(ao.shape, generator=torch.Generator().manual_seed(2), dtype=F64).to(dtype)
    xs = [x for x in (p, n, r, b, pw, k, w) if x is not None and x.requires_grad]
    gs = torch.autograd.grad((ao * gw).sum(), xs, allow_unused=True)
    return ao.detach(), [torch.zeros_like(x) if g is None else g for g, x in zip(gs, xs)]


def _values_close(ao, ao_t, tex_grad: bool):
    """The forward values (``_ViewRecompute`` with a texture gradient, ``_ViewOcclusion`` without):
    the kernels' sums against the torch loop's, equal to rounding (another order of the sums, the
    kernel's exponential): AO in [0, 1], so an absolute bound of a few ulps (``tex_grad``: which
    Function, the bound is the same)."""
    torch.testing.assert_close(ao, ao_t, rtol=0, atol=1e-13 if ao.dtype == F64 else 1e-6)


def _close(got, want, rtol):
    for i, (a, b) in enumerate(zip(got, want)):
        scale = float(b.abs().max())
        torch.testing.assert_close(a, b, rtol=rtol, atol=rtol * max(scale, 1e-30), msg=lambda m, i=i: f"grad {i}: {m}")


@pytest.mark.parametrize("lookup,range_check,tau", COMBOS)
def test_backward_matches_torch_path_f64(monkeypatch, runs, lookup, range_check, tau):
    """G-buffer gradients (``_ViewRecompute``) and, without the position, the parameter
    gradients (``_ViewOcclusion``'s Jacobians): the kernel against the torch path."""
    for tex_grad in (True, False):
        runs.clear()
        ao, g = _grads(monkeypatch, True, lookup, range_check, tau, tex_grad=tex_grad)
        assert len(runs) == 2                                   # one kernel run per view
        assert all(o == (not tex_grad) for o in runs)           # Jacobian (g ≡ 1) iff no texture gradient
        ao_t, g_t = _grads(monkeypatch, False, lookup, range_check, tau, tex_grad=tex_grad)
        assert len(runs) == 2                                   # the torch path: no kernel
        _values_close(ao, ao_t, tex_grad)
        _close(g, g_t, 1e-10)
        if tau > 0:
            assert all(x.abs().sum() > 0 for x in g[:3])        # position/normal, normal/radius reach it
            assert g[-1].abs().sum() > 0                        # weights


@pytest.mark.parametrize("lookup,range_check,tau", [("bilinear", "smooth", 0.05), ("bilinear", "hard", 0.1),
                                                    ("nearest", "hard", 0.1), ("bilinear", "smooth", 0.0)])
def test_backward_matches_torch_path_f32(monkeypatch, runs, lookup, range_check, tau):
    for tex_grad in (True, False):
        ao, g = _grads(monkeypatch, True, lookup, range_check, tau, tex_grad=tex_grad, dtype=torch.float32)
        ao_t, g_t = _grads(monkeypatch, False, lookup, range_check, tau, tex_grad=tex_grad, dtype=torch.float32)
        _values_close(ao, ao_t, tex_grad)
        _close(g, g_t, 1e-5)
    assert len(runs) == 4


@pytest.mark.parametrize("lookup,range_check,tau", [("bilinear", "smooth", 0.05), ("nearest", "hard", 0.1)])
def test_pixels_subset_and_no_weights(monkeypatch, runs, lookup, range_check, tau):
    g = torch.Generator().manual_seed(0)
    idx = torch.stack([torch.randperm(99, generator=g)[:37] for _ in range(2)])
    idx[:, -3:] = idx[:, :3]                                    # repeats
    idx[1, 0] = 0                                               # a background pixel
    for kw in (dict(pixels=idx), dict(weighted=False)):
        for tex_grad in (True, False):
            ao, gr = _grads(monkeypatch, True, lookup, range_check, tau, tex_grad=tex_grad, **kw)
            ao_t, gr_t = _grads(monkeypatch, False, lookup, range_check, tau, tex_grad=tex_grad, **kw)
            _values_close(ao, ao_t, tex_grad)
            _close(gr, gr_t, 1e-10)
    assert len(runs) == 8


def test_gradcheck_through_the_kernel(monkeypatch, runs):
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "1")
    pos, nrm, mask, P, _, _ = _scene()
    pos, nrm, mask, P = pos[:1, :, 3:8, 4:10], nrm[:1, :, 3:8, 4:10], mask[:1, :, 3:8, 4:10], P[:1]
    k = sphere_kernel(4, seed=1).double() * 0.8 + 0.1

    def f(p, r, kern):
        s = SSAOSettings(radius=r, kernel=kern, lookup="bilinear", tau=0.1, range_check="smooth")
        return ssao(p, nrm, P, settings=s, mask=mask)

    r = torch.tensor(0.3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (pos.clone().requires_grad_(True), r, k.clone().requires_grad_(True)))
    assert runs and not any(runs)                                # the G-buffer backward through the kernel


def test_double_backward_takes_the_graph_path(monkeypatch, runs):
    def second(numba):
        monkeypatch.setenv("SSAO_TORCH_NUMBA", "1" if numba else "0")
        pos, nrm, mask, P, _, _ = _scene()
        p = pos.clone().requires_grad_(True)
        r = torch.tensor([0.6, 0.9], dtype=F64, requires_grad=True)
        ao = ssao(p, nrm, P, radius=r, samples=5, tau=0.1, mask=mask, range_check="hard")
        gp, = torch.autograd.grad(ao.square().sum(), p, create_graph=True)
        assert runs == []                                        # create_graph: the graph path, not the kernel
        # the second pass also runs the first-order backward of the forward's Function (the incoming
        # gradient 2 · ao depends on p): that one plain backward per view is the kernel's
        return torch.autograd.grad(gp.square().sum(), (p, r))

    got = second(True)
    assert len(runs) == 2
    runs.clear()
    want = second(False)
    assert runs == []
    _close(got, want, 1e-10)
    assert got[1].abs().sum() > 0


def test_switched_off_and_bad_input(monkeypatch, runs):
    pos, nrm, mask, P, _, _ = _scene()
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")
    assert not SN.usable(pos)
    p = pos.clone().requires_grad_(True)
    ssao(p, nrm, P, radius=0.5, samples=4, tau=0.1, mask=mask).sum().backward()
    assert runs == [] and p.grad.abs().sum() > 0
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "1")
    assert SN.usable(pos) and not SN.usable(pos.half()) and not SN.usable(pos.to(torch.int64))
    with pytest.raises(ValueError, match="radius"):
        ssao(p, nrm, P, radius=-0.5, samples=4, tau=0.1, mask=mask).sum().backward()
    with pytest.raises(ValueError, match="tau"):
        ssao(p, nrm, P, radius=0.5, samples=4, tau=-0.1, mask=mask)
    assert runs == []


def test_samples_behind_the_eye_plane(monkeypatch, runs):
    """Samples at or behind the eye plane (clip w clamped to 1e-6, its derivative masked): the
    kernel's gradients against the torch path's (which is checked to clamp some here)."""
    import ssao_torch._ssao_chunk as K

    clamped = []
    orig = K._project_and_lookup

    def spy(*args, **kw):
        pr = orig(*args, **kw)
        if pr.valid is not None:
            clamped.append(float(pr.valid.to(F64).min()) == 0.0)
        return pr

    def grads(numba):
        monkeypatch.setenv("SSAO_TORCH_NUMBA", "1" if numba else "0")
        pos, nrm, mask, P, _, _ = _scene()
        p = (pos * 0.2).requires_grad_(True)                     # depth ~0.4, radius 1.5-2: behind the eye
        n = nrm.clone().requires_grad_(True)
        r = torch.tensor([1.5, 2.0], dtype=F64, requires_grad=True)
        ao = ssao(p, n, P, radius=r, samples=6, tau=0.1, mask=mask, lookup="bilinear", range_check="smooth")
        return torch.autograd.grad(ao.square().sum(), (p, n, r))

    got = grads(True)
    assert len(runs) == 2
    monkeypatch.setattr(K, "_project_and_lookup", spy)
    want = grads(False)
    assert clamped and any(clamped)
    _close(got, want, 1e-10)
    assert all(float(g.abs().sum()) > 0 for g in got)


def test_blocks_of_pixels_on_threads(monkeypatch, runs):
    """Several threads: the pixels in blocks, one texture / kernel / weights gradient buffer per
    block, summed after; the same gradients as one block (to rounding)."""
    prev = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        _, one = _grads(monkeypatch, True, "bilinear", "hard", 0.1)
        torch.set_num_threads(3)
        _, three = _grads(monkeypatch, True, "bilinear", "hard", 0.1)
    finally:
        torch.set_num_threads(prev)
    assert len(runs) == 4
    _close(three, one, 1e-12)


@pytest.mark.parametrize("tau", [1e-300, 1e-305])
def test_vanishing_tau_gives_the_torch_paths_zeros(monkeypatch, runs, tau):
    """At τ → 0 the relaxed step's weights underflow to exactly 0 as torch's ``exp`` does (the
    kernel's arithmetic exp once floored them at 3e-308, which 1/(τ·r) turned into gradients)."""
    want = _grads(monkeypatch, False, "bilinear", "hard", tau)
    got = _grads(monkeypatch, True, "bilinear", "hard", tau)
    assert runs and all(torch.isfinite(g).all() for g in got[1])
    _close(got[1], want[1], 1e-10)


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check", ["none", "hard"])
def test_jacobian_forward_values_exact_for_hard_steps(monkeypatch, runs, lookup, range_check):
    """The parameter-gradient forward takes its values from the kernel's own sums. At τ = 0 with
    a hard (or no) range check and no weights every term is exactly 0 or 1, so the sums are
    small integers whatever their order: the values equal the no-grad forward's bit for bit
    (the kernel's lookups and steps are the torch path's), in float32 and float64; a
    ``pixels=`` subset too."""
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "1")
    for dtype in (torch.float32, F64):
        pos, nrm, mask, P, k, _ = _scene(dtype)
        for pixels in (None, torch.tensor([[5, 17, 40, 98], [0, 3, 3, 60]])):
            kw = dict(kernel=k, lookup=lookup, range_check=range_check, tau=0.0)
            with torch.no_grad():
                want = _ssao(SSAOSettings(radius=torch.tensor([0.6, 0.9], dtype=dtype), **kw), pos, nrm, P,
                             mask=mask, pixels=pixels)
            r = torch.tensor([0.6, 0.9], dtype=dtype, requires_grad=True)
            runs.clear()
            got = _ssao(SSAOSettings(radius=r, **kw), pos, nrm, P, mask=mask, pixels=pixels)
            assert runs == [True, True]                          # the kernel's forward (g ≡ 1), per view
            torch.testing.assert_close(got.detach(), want, rtol=0, atol=0)
            assert float(got.detach().min()) < 1.0                 # some pixel is occluded


def test_scalar_aten_kernels_take_the_torch_path(monkeypatch, runs):
    """Under ATEN_CPU_CAPABILITY=default ATen's grid_sample rounds without FMA, so the kernel
    (which reproduces the vectorised rounding) is not used there."""
    monkeypatch.setattr(SN.torch.backends.cpu, "get_cpu_capability", lambda: "DEFAULT")
    _grads(monkeypatch, True, "bilinear", "hard", 0.1)
    assert runs == []


def test_textures_beyond_int32_texel_indices_take_the_torch_path(monkeypatch, runs):
    """The kernels index the texture with int32 (so that the index conversions vectorise on
    AVX2): a texture (4-D tensor) whose padded size ``numel + W + 1`` exceeds :data:`_MAX_INDEX`
    sends the call to the torch path, which gives the kernel's gradients (to rounding) — here the
    limit lowered to this scene's 9 × 11 views; other tensors are not bounded (int64 indices)."""
    ref = _grads(monkeypatch, True, "bilinear", "smooth", 0.1)
    assert runs                                                        # the kernel ran
    runs.clear()
    monkeypatch.setattr(SN, "_MAX_INDEX", 9 * 11 + 11)                 # one short of 9 · 11 + 11 + 1
    assert not SN.usable(torch.zeros(1, 1, 9, 11)) and SN.usable(torch.zeros(1, 1, 9, 10))
    assert SN.usable(torch.zeros(16, 10 ** 3))                          # not a texture: no bound
    got = _grads(monkeypatch, True, "bilinear", "smooth", 0.1)
    assert runs == []
    _values_close(got[0], ref[0], True)
    _close(got[1], ref[1], 1e-10)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_paired_add_is_two_additions(dtype):
    """``_add2`` (the scatter's two-lane add) is ``row[i] += a; row[i + 1] += b``, bit for bit,
    also where two pairs overlap (a width-1 image: ``i + 1 == i + W``)."""
    import numba

    @numba.njit
    def pairs(row, i, w, a, b, c, d):
        SN._add2(row, i, a, b)
        SN._add2(row, i + w, c, d)

    rng = np.random.default_rng(0)
    for w in (1, 3):
        row = rng.standard_normal(8).astype(dtype)
        want = row.copy()
        a, b, c, d = (dtype(x) for x in rng.standard_normal(4))
        want[2] += a
        want[3] += b
        want[2 + w] += c
        want[3 + w] += d
        pairs(row, np.int32(2), w, a, b, c, d)
        assert row.tobytes() == want.tobytes()


def test_float32_exponential_within_one_ulp():
    """The float32 kernels' ``exp(−|x|)`` (float32 arithmetic, Cephes' ``expf``): below one ulp of
    the exact value wherever the result is a normal float32 short of the cut at |x| = 87.33, exactly
    0 past it (no floor: see the τ → 0 test), 1 at 0."""
    import numba
    import numpy as np

    @numba.njit
    def ev(xs, out):
        for i in range(xs.shape[0]):
            out[i] = SN._exp_neg_abs_f32(xs[i])

    xs = np.concatenate([np.linspace(-120.0, 120.0, 400_001),
                         np.random.default_rng(0).standard_normal(200_000) * 3.0]).astype(np.float32)
    out = np.empty_like(xs)
    ev(xs, out)
    exact = np.exp(-np.abs(xs.astype(np.float64)))
    m = (np.abs(xs) <= 87.33) & (exact > np.finfo(np.float32).tiny)
    ulp = np.spacing(exact[m].astype(np.float32)).astype(np.float64)
    assert float((np.abs(out[m] - exact[m]) / ulp).max()) < 1.0
    assert np.all(out[np.abs(xs) > 87.33] == 0.0)
    assert np.all(np.abs(out[~m] - exact[~m]) < 1.2e-38)
    assert out[np.abs(xs) == 0].tolist() == [1.0] * int((np.abs(xs) == 0).sum())


def test_coefficient_gradient_never_formed_on_the_kernel(monkeypatch, runs):
    """One view with G-buffer gradients: on the kernel the coefficients reach the backward as their
    factors (``_ssao_chunk.Product``, ``_ViewRecomputeProduct``): the kernel contracts the
    coefficient gradient with them per tile (``view_backward_product``), no ``(4, 4, N)`` gradient
    and no ``_Rows`` backward; the torch path's separate row gradients are stacked (``_Rows``);
    both give the same gradients."""
    import ssao_torch._ssao_chunk as K

    whole, product = [], []
    orig, orig_p = K._Rows.backward, SN.view_backward_product

    def spy(ctx, *g):
        out = orig(ctx, *g)
        whole.append(g[0] is not None and out.data_ptr() == g[0].data_ptr())
        return out

    def spy_p(*a, **kw):
        out = orig_p(*a, **kw)
        product.append(out[1] is not None and out[1].shape == (14, 99))   # dX (14, N)
        return out

    monkeypatch.setattr(K._Rows, "backward", staticmethod(spy))
    monkeypatch.setattr(SN, "view_backward_product", spy_p)
    got = []
    for numba in ("1", "0"):
        monkeypatch.setenv("SSAO_TORCH_NUMBA", numba)
        pos, nrm, mask, P, _, _ = _scene()
        p, n = pos[:1].clone().requires_grad_(True), nrm[:1].clone().requires_grad_(True)
        ao = ssao(p, n, P[:1], radius=0.6, samples=5, tau=0.1, mask=mask[:1])
        got.append(torch.autograd.grad((ao * ao).sum(), (p, n)))
        assert len(product) == 1 and product[0]                  # the kernel only, with its dX
        assert whole == ([] if numba == "1" else [False])        # the torch path: rows stacked
    _close(got[0], got[1], 1e-10)


@pytest.mark.parametrize("numba", ["1", "0"])
@pytest.mark.parametrize("range_check", ["hard", "none"])
def test_piecewise_constant_gradients_are_zeros_not_none(monkeypatch, numba, range_check):
    """τ = 0 with a hard or no range check: AO is piecewise constant, so the G-buffer and
    parameter gradients are zero — as tensors (``torch.autograd.grad`` without ``allow_unused``,
    ``.grad`` after ``backward``), on every backward's route (two views: no ``_Rows`` to fill in
    zeros), with the kernel and on the torch path."""
    monkeypatch.setenv("SSAO_TORCH_NUMBA", numba)
    pos, nrm, mask, P, _, _ = _scene()
    p, n = pos.clone().requires_grad_(True), nrm.clone().requires_grad_(True)
    r = torch.tensor([0.6, 0.9], dtype=F64, requires_grad=True)
    for lookup in ("bilinear", "nearest"):
        for wants in ("pnr", "nr", "r"):                        # G-buffer / normal and parameter / parameter only
            xs = [x for c, x in zip("pnr", (p, n, r)) if c in wants]
            ao = ssao(p if "p" in wants else pos, n if "n" in wants else nrm, P, radius=r, samples=5, tau=0.0,
                      range_check=range_check, lookup=lookup, mask=mask)
            gs = torch.autograd.grad(ao.sum(), xs)
            assert all(g is not None and float(g.abs().max()) == 0.0 for g in gs)
    ssao(p, n, P, radius=r, samples=5, tau=0.0, range_check=range_check, mask=mask).sum().backward()
    assert p.grad is not None and float(p.grad.abs().max()) == 0.0


@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_product_backward_is_the_coefficient_gradient_contracted(dtype):
    """``view_backward_product``'s ``dX``, ``dM`` against ``view_backward``'s coefficient gradient
    ``dA`` contracted with the factors (``Mᵀ · dA``, ``dA · Xᵀ`` on ``M_SUPPORT``, 0 elsewhere) and
    every other gradient equal: the kernel's unrolled layout is ``M_SUPPORT``'s. The factors
    from ``ssao._coefficients`` of one view (``M`` zero off its support)."""
    from ssao_torch._ssao_chunk import M_SUPPORT
    from ssao_torch.kernel import noise_tile

    g = torch.Generator().manual_seed(3)
    sup = torch.zeros(16, 14, dtype=torch.bool)
    sup[tuple(zip(*M_SUPPORT))] = True
    pos, nrm, mask, P, k, wk = _scene(dtype)
    pos, nrm, mask, P = pos[:1], nrm[:1], mask[:1], P[:1]
    H, W = pos.shape[-2:]
    N = H * W
    radius = torch.tensor(0.7, dtype=dtype)
    fac = ssao_mod._coefficients(pos, nrm, mask, noise_tile(0, dtype=dtype), P, radius.view(1),
                                 torch.tensor([0.02], dtype=dtype))
    M, X = fac.M[0], fac.X[0]
    assert bool((M[~sup] == 0).all())                           # M is zero off its support
    A = M @ X
    tex = torch.where(mask, pos[:, 2:3], torch.full_like(pos[:, 2:3], -64.0))
    pz = pos[0, 2].flatten()
    kh = torch.cat((torch.ones(7, 1, dtype=dtype), k), 1)
    gout = torch.rand(N, generator=g, dtype=F64).to(dtype)
    rows = A.view(4, 4, N).unbind(0)
    args = (tex, pz, radius, kh, wk, H, W, "hard", "bilinear", 0.1)
    ref = SN.view_backward(gout, *rows, *args, (True,) * 9)
    got = SN.view_backward_product(gout, M, X, *rows, *args, (True,) * 7)
    dA = torch.cat(ref[:4])                                     # (16, N), row 4 r + m
    tol = dict(rtol=1e-12, atol=1e-12) if dtype == F64 else dict(rtol=1e-5, atol=1e-5)
    assert float(dA.abs().max()) > 1e-2 and float(got[0].abs().max()) > 1e-2
    torch.testing.assert_close(got[1], M.t() @ dA, **tol)
    torch.testing.assert_close(got[0], (dA @ X.t()) * sup, **tol)
    for a, b in zip(got[2:], ref[4:]):
        torch.testing.assert_close(a, b, rtol=0, atol=0)      # the same kernel pass: the same bits


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_positions_without_checks_do_not_crash(monkeypatch, bad):
    """``validate=False`` with a non-finite covered position (the caller's promise broken): the
    forward and both backwards complete on both paths and both lookups — a NaN coordinate once
    became an index of INT64_MIN in the kernel (reads and writes out of bounds, heap corruption)
    and crashed ATen's ``grid_sampler_2d_backward`` on the torch path — and pixels whose samples
    cannot reach the bad texel keep finite values."""
    pos, nrm, mask, P, _, _ = _scene(torch.float32)
    pos, nrm, mask, P = pos[:1], nrm[:1], mask[:1], P[:1]
    mask = torch.ones_like(mask)
    pos = pos.clone()
    pos[0, 2, 0, 10] = bad
    far = (slice(None), slice(None), slice(5, None), slice(0, 4))    # rows 5+, columns 0-3
    for numba in ("1", "0"):
        monkeypatch.setenv("SSAO_TORCH_NUMBA", numba)
        for lookup in ("bilinear", "nearest"):
            for tex_grad in (True, False):
                for _ in range(3):                                  # memory errors did not fail every time
                    p = pos.clone().requires_grad_(tex_grad)
                    r = torch.tensor(0.05, requires_grad=True)
                    ao = ssao(p, nrm, P, radius=r, samples=6, tau=0.1, lookup=lookup, mask=mask, validate=False)
                    ao.sum().backward()
                    assert ao.shape == (1, 1, 9, 11) and r.grad is not None
                    assert torch.isfinite(ao[far]).all()


# ------------------------------------------------------------------------------ the values kernel
@pytest.fixture
def value_runs(monkeypatch):
    """Counts the values kernel's calls (``_ssao_numba.view_values``)."""
    seen = []
    orig = SN.view_values

    def counting(*a, **kw):
        seen.append(a[0].shape[-1])
        return orig(*a, **kw)

    monkeypatch.setattr(SN, "view_values", counting)
    return seen


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("lookup,range_check,tau", COMBOS)
def test_forward_values_kernel_matches_torch_path(monkeypatch, value_runs, dtype, lookup, range_check, tau):
    """The no-grad forward from the fused values kernel (one call per view) against the torch
    loop (several tiles and chunks): equal to a few ulps, bit for bit where every term is 0 or 1
    (tau = 0, hard or no range check, no weights); and equal bit for bit to the
    parameter-gradient forward (the Jacobian pass accumulates the same sums)."""
    pos, nrm, mask, P, k, w = _scene(dtype)
    monkeypatch.setattr(ssao_mod, "_DEFAULT_POINTS_CPU", 36)            # the torch path: tiles of 12 pixels
    for weights in (None, w):
        s = SSAOSettings(radius=0.7, bias=0.02, power=1.5, kernel=k, weights=weights, lookup=lookup,
                         range_check=range_check, tau=tau)
        value_runs.clear()
        monkeypatch.setenv("SSAO_TORCH_NUMBA", "1")
        with torch.no_grad():
            ao = _ssao(s, pos, nrm, P, mask=mask, chunk=3)
        assert value_runs == [99, 99]                                   # one kernel call per view, every pixel
        r = torch.tensor(0.7, dtype=dtype, requires_grad=True)
        ao_j = _ssao(s.replace(radius=r), pos, nrm, P, mask=mask, chunk=3)
        torch.testing.assert_close(ao_j.detach(), ao, rtol=0, atol=0)
        monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")
        with torch.no_grad():
            ao_t = _ssao(s, pos, nrm, P, mask=mask, chunk=3)
        exact = tau == 0 and range_check != "smooth" and weights is None
        torch.testing.assert_close(ao, ao_t, rtol=0, atol=0 if exact else (1e-13 if dtype == F64 else 1e-6))
        assert ao.shape == ao_t.shape and bool(torch.isfinite(ao).all())


def test_forward_values_kernel_pixels_subset(monkeypatch, value_runs):
    """``pixels=``: the kernel evaluates only those columns (repeats and a background pixel
    included), equal to the same pixels of the whole image bit for bit."""
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "1")
    pos, nrm, mask, P, k, w = _scene()
    idx = torch.stack([torch.randperm(99, generator=torch.Generator().manual_seed(b))[:37] for b in range(2)])
    idx[:, -3:] = idx[:, :3]
    idx[1, 0] = 0
    s = SSAOSettings(radius=0.7, kernel=k, weights=w, lookup="bilinear", range_check="smooth", tau=0.05)
    with torch.no_grad():
        full = _ssao(s, pos, nrm, P, mask=mask)
        sub = _ssao(s, pos, nrm, P, mask=mask, pixels=idx)
    assert value_runs == [99, 99, 37, 37]
    torch.testing.assert_close(sub, full.flatten(2).gather(2, idx[:, None]), rtol=0, atol=0)


def test_compiled_forward_calls_the_values_kernel(value_runs):
    """Under ``torch.compile`` without a graph to record, the forward is one graph whose opaque
    no-grad op calls the values kernel (outside dynamo's frame hook) — small images included —
    and equals the eager forward to rounding (the coefficients come from inductor's code)."""
    pos, nrm, mask, P, k, w = _scene(torch.float32)
    s = SSAOSettings(radius=0.7, kernel=k, weights=w, lookup="bilinear", range_check="hard", tau=0.05)
    torch._dynamo.reset()
    f = torch.compile(lambda p, n: ssao(p, n, P, settings=s, mask=mask), fullgraph=True)
    with torch.no_grad():
        got = f(pos, nrm)
        assert value_runs == [99, 99]
        want = ssao(pos, nrm, P, settings=s, mask=mask)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
