"""Pixel tiles of the SSAO chunk loop (:func:`ssao_torch._ssao_chunk.occlusion_sums` ``tile``).

Each view's pixels are split into tiles of ``_tile_pixels(chunk, N)`` pixels; every pixel's sum
depends only on its own columns, so a tiled call must give the same values and the same gradients
(every backward path, double backward, forward mode) as the untiled one. The suite's images are
small enough to be one tile at the default budget, so these tests shrink the budget
(``_DEFAULT_POINTS_CPU``) until a view is many tiles, with a ragged last one.
"""
from __future__ import annotations

import pytest
import torch

import importlib

from ssao_torch.kernel import sphere_kernel
from ssao_torch.settings import SSAOSettings

from test_ssao import wavy

F64 = torch.float64
ssao_mod = importlib.import_module("ssao_torch.ssao")


@pytest.fixture
def budget(monkeypatch):
    """``budget(points)``: set the sample points per step (tiles of ``points // chunk`` pixels) on
    the torch path (``SSAO_TORCH_NUMBA=0``: the Numba kernels tile a view on their own, the G-buffer
    backward's never calls the loop over tiles; they are compared with the torch path in
    ``tests/test_ssao_numba.py``). Every loop over tiles that runs afterwards must see more than
    one tile (checked at teardown: a test of the tiled path that silently ran untiled would prove
    nothing)."""
    from ssao_torch import _ssao_chunk as K

    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")                 # the test's untiled reference too
    counts = []
    orig = K._tile_ranges

    def spy(N, T):
        r = orig(N, T)
        counts.append(len(r))
        return r

    armed = []

    def set_(points):
        monkeypatch.setattr(ssao_mod, "_DEFAULT_POINTS_CPU", points)
        monkeypatch.setattr(ssao_mod, "_DEFAULT_POINTS_OTHER", points)
        monkeypatch.setattr(K, "_tile_ranges", spy)
        armed.append(True)
    yield set_
    if armed:
        assert counts and min(counts) > 1, f"a tiled test ran untiled: tiles per loop {counts}"


def _inputs(device):
    """Two views of a bumpy surface with jittered normals (no exact depth ties: a tie's comparison
    could flip with the last bit of a differently blocked product) and a background corner;
    99 pixels, so tiles are ragged."""
    pos, nrm, P = wavy(H=9, W=11, seed=3, device=device)
    mask = torch.ones(1, 1, 9, 11, dtype=torch.bool, device=device)
    mask[:, :, :3, :4] = False
    pos, nrm = pos * mask, nrm * mask
    pos = torch.cat((pos, pos * 1.1))
    nrm, mask, P = torch.cat((nrm, nrm)), torch.cat((mask, mask)), torch.cat((P, P))
    return pos, nrm, mask, P


def test_tile_pixels_keeps_a_step_within_the_budget():
    tp = ssao_mod._tile_pixels
    P, PO = ssao_mod._DEFAULT_POINTS_CPU, ssao_mod._DEFAULT_POINTS_OTHER
    assert tp(32, 10 ** 7) * 32 <= P and tp(32, 10 ** 7) * 32 > P - 32
    assert tp(32, 10 ** 9, "cuda") * 32 <= PO and tp(32, 10 ** 9, "cuda") * 32 > PO - 32   # (no GPU needed)
    assert tp(32, 100) == 100                                    # never more than the view
    assert tp(P * 4, 10 ** 6) == 1                               # at least one pixel
    assert tp(32, 10 ** 7, whole=True) == 10 ** 7                # whole views (compile with a graph)
    # a texture gradient: a step covers at least the view's pixel count of points
    assert tp(32, 10 ** 7, tex_grad=True) * 32 >= 10 ** 7 and tp(32, 10 ** 7, tex_grad=True) < 10 ** 7
    assert ssao_mod._check_chunk(None, 32, 10 ** 6) == 32        # all samples at once, pixels tiled
    assert ssao_mod._check_chunk(None, 32, 2 ** 20, whole=True) == max(1, torch.get_num_threads())
    assert ssao_mod._check_chunk(None, 32, 2 ** 20, "cuda", whole=True) == 16


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check", ["none", "hard", "smooth"])
@pytest.mark.parametrize("tau", [0.0, 0.1])
def test_tiled_forward_equals_untiled(device, budget, lookup, range_check, tau):
    pos, nrm, mask, P = _inputs(device)
    k = sphere_kernel(6, seed=2, dtype=F64, device=device)
    s = SSAOSettings(radius=0.7, bias=0.02, kernel=k, lookup=lookup, range_check=range_check, tau=tau)
    with torch.no_grad():
        ref = ssao_mod._ssao(s, pos, nrm, P, mask=mask, chunk=4)
        budget(4 * 7)                                            # tiles of 7 pixels: 15 per view (last one 1)
        assert ssao_mod._tile_pixels(4, 99, device) == 7
        out = ssao_mod._ssao(s, pos, nrm, P, mask=mask, chunk=4)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-13)
    assert 0.0 < float((1 - ref).abs().max())                    # the case occludes something


def _grads(pos, nrm, mask, P, lookup, range_check, tau, mode, wants, chunk=4, create_graph=False):
    p = pos.clone().requires_grad_("position" in wants)
    n = nrm.clone().requires_grad_("normal" in wants)
    r = torch.tensor([0.6, 0.9], dtype=F64, device=pos.device, requires_grad=True)
    b = torch.tensor(0.02, dtype=F64, device=pos.device, requires_grad=True)
    k = sphere_kernel(6, seed=2, dtype=F64, device=pos.device).requires_grad_("kernel" in wants)
    wts = torch.linspace(0.3, 2.0, 6, dtype=F64, device=pos.device).requires_grad_("weights" in wants)
    s = SSAOSettings(radius=r, bias=b, kernel=k, weights=wts, lookup=lookup, range_check=range_check, tau=tau)
    ao = ssao_mod._ssao(s, p, n, P, mask=mask, chunk=chunk, backward=mode)
    w = torch.linspace(0.5, 1.5, ao.numel(), dtype=F64, device=pos.device).view_as(ao)
    xs = [x for x in (p, n, r, b, k, wts) if x.requires_grad]
    gs = torch.autograd.grad((ao * w).sum(), xs, allow_unused=True, create_graph=create_graph)
    gs = [torch.zeros_like(x) if g is None else g for g, x in zip(gs, xs)]
    if create_graph:  # a second-order term through every first-order gradient
        gg = torch.autograd.grad(sum((g * g).sum() for g in gs), xs, allow_unused=True)
        gs = gs + [torch.zeros_like(x) if g is None else g for g, x in zip(gg, xs)]
    return ao.detach(), [g.detach() for g in gs]


# (what needs a gradient) → the path taken: the texture needs one with "position" (_ViewRecompute,
# recomputed per chunk in backward); else the per-pixel Jacobian (_ViewOcclusion), with the kernel /
# weights the per-sample Jacobian as well
WANTS = [("position", "normal"), ("normal",), ("kernel", "weights"), ("position", "kernel")]


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check", ["hard", "smooth"])
@pytest.mark.parametrize("wants", WANTS, ids=["+".join(w) for w in WANTS])
@pytest.mark.parametrize("mode", ["analytic", "checkpoint"])
def test_tiled_gradients_equal_untiled(device, budget, lookup, range_check, wants, mode):
    pos, nrm, mask, P = _inputs(device)
    ao0, g0 = _grads(pos, nrm, mask, P, lookup, range_check, 0.1, mode, wants)
    budget(4 * 10)                                               # tiles of 10 pixels (last one 9)
    ao1, g1 = _grads(pos, nrm, mask, P, lookup, range_check, 0.1, mode, wants)
    torch.testing.assert_close(ao1, ao0, rtol=0, atol=1e-13)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-11)
    assert all(float(g.abs().sum()) > 0 for g in g0[:2])


@pytest.mark.parametrize("wants", [("position",), ("normal", "kernel")], ids=["position", "normal+kernel"])
def test_tiled_double_backward_equals_untiled(device, budget, wants):
    pos, nrm, mask, P = _inputs(device)
    _, g0 = _grads(pos, nrm, mask, P, "bilinear", "smooth", 0.1, "analytic", wants, create_graph=True)
    budget(4 * 8)
    _, g1 = _grads(pos, nrm, mask, P, "bilinear", "smooth", 0.1, "analytic", wants, create_graph=True)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-11)
    assert float(g0[-1].abs().sum()) > 0


def test_tiled_forward_mode_equals_untiled(device, budget):
    """torch.func.jvp through the tiled loop (the forward-mode Function per tile) = untiled."""
    pos, nrm, mask, P = _inputs(device)
    k = sphere_kernel(6, seed=2, dtype=F64, device=device)

    def f(r, b):
        s = SSAOSettings(radius=r, bias=b, kernel=k, tau=0.1)
        return ssao_mod._ssao(s, pos, nrm, P, mask=mask, chunk=4)

    prim = (torch.tensor(0.7, dtype=F64, device=device), torch.tensor(0.02, dtype=F64, device=device))
    tang = (torch.tensor(1.0, dtype=F64, device=device), torch.tensor(-0.5, dtype=F64, device=device))
    out0, t0 = torch.func.jvp(f, prim, tang)
    budget(4 * 6)
    out1, t1 = torch.func.jvp(f, prim, tang)
    torch.testing.assert_close(out1, out0, rtol=0, atol=1e-13)
    torch.testing.assert_close(t1, t0, rtol=1e-10, atol=1e-11)
    assert float(t0.abs().sum()) > 0


def test_tiled_gradcheck(device, budget):
    """float64 gradcheck of the tiled path (tiles of 5 pixels) to position, normal and radius."""
    pos, nrm, P = wavy(H=5, W=6, device=device)
    k = sphere_kernel(4, seed=1, dtype=F64, device=device)
    budget(4 * 5)

    def f(p, n, r):
        s = SSAOSettings(radius=r, kernel=k, tau=0.2)
        return ssao_mod._ssao(s, p, n, P, chunk=4)

    r = torch.tensor(0.5, dtype=F64, device=device, requires_grad=True)
    assert torch.autograd.gradcheck(f, (pos.clone().requires_grad_(True), nrm.clone().requires_grad_(True), r),
                                    atol=1e-6, rtol=1e-5)


def test_texture_gradient_is_one_image_per_chunk(device, budget, monkeypatch):
    """With the looked-up depth needing a gradient, the lookup's backward takes the chunk as one
    batch (a (1, 1, H, W) texture gradient per chunk and tile), never (chunk, 1, H, W). (The torch
    path: the Numba backward has no per-chunk lookup backward, tests/test_ssao_numba.py.)"""
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")
    from ssao_torch import _ssao_chunk as K

    calls = []
    orig = K._lookup_backward

    def spy(dzs, tex, grid, need_tex):
        gi, gg = orig(dzs, tex, grid, need_tex)
        calls.append(None if gi is None else tuple(gi.shape))
        return gi, gg

    pos, nrm, mask, P = _inputs(device)
    budget(4 * 10)
    K._lookup_backward = spy
    try:
        _grads(pos, nrm, mask, P, "bilinear", "smooth", 0.1, "analytic", ("position",))
    finally:
        K._lookup_backward = orig
    shapes = {c for c in calls if c is not None}
    T = ssao_mod._tile_pixels(4, 99, device, tex_grad=True)      # >= 99 / 4 points per step: 25 pixels
    assert T == 25
    assert shapes == {(1, 1, 9, 11)} and len(calls) == 2 * 4 * 2   # views × tiles × chunks (6 samples by 4)


def test_compiled_with_a_graph_runs_whole_views_and_matches_eager(device):
    """torch.compile with gradients: whole views in whole-view chunks (a traced tile loop would
    multiply the compile time; the default chunk is then the old one, so a step stays ~2^20
    points, not S·H·W), values and gradients equal to eager (aot_eager: no inductor rounding)."""
    from ssao_torch.kernel import noise_tile

    pos, nrm, P = wavy(H=6, W=7, device=device)
    k = sphere_kernel(5, seed=1, dtype=F64, device=device)
    nz = noise_tile(0, dtype=F64, device=device)
    chunks = []
    orig = ssao_mod._check_chunk

    def spy(*a, **kw):
        c = orig(*a, **kw)
        chunks.append((kw.get("whole", a[4] if len(a) > 4 else False), c))
        return c

    def f(p, r):
        return ssao_mod.ssao(p, nrm, P, radius=r, kernel=k, noise=nz, tau=0.2, validate=False).sum()

    r0 = torch.tensor(0.5, dtype=F64, device=device)
    p = pos.clone().requires_grad_(True)
    r = r0.clone().requires_grad_(True)
    ge = torch.autograd.grad(f(p, r), (p, r))
    ssao_mod._check_chunk = spy
    try:
        cf = torch.compile(f, backend="aot_eager", fullgraph=True)
        p2 = pos.clone().requires_grad_(True)
        r2 = r0.clone().requires_grad_(True)
        gc = torch.autograd.grad(cf(p2, r2), (p2, r2))
    finally:
        ssao_mod._check_chunk = orig
    assert chunks and all(whole for whole, _ in chunks)          # traced as whole views
    for a, b in zip(gc, ge):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-13)
    assert float(ge[0].abs().sum()) > 0


@pytest.mark.slow
def test_compiled_without_a_graph_over_several_tiles(device, budget):
    """torch.compile without gradients over several tiles: one opaque op looping over tiles of
    a separately compiled chunk (inductor); equal to eager within float32 rounding of the fused
    form (compared with the float64 result, as test_ssao.test_compiled_matches_eager does)."""
    pos, nrm, P = wavy(H=8, W=9, dtype=torch.float32, device=device)
    kw = dict(radius=0.4, samples=8, tau=0.05)
    with torch.no_grad():
        ref = ssao_mod.ssao(pos.double(), nrm.double(), P.double(), **kw)
        budget(8 * 20)                                           # tiles of 20 pixels: 4, the last 12
        eager = ssao_mod.ssao(pos, nrm, P, **kw)
        got = torch.compile(ssao_mod.ssao)(pos, nrm, P, **kw)
    assert float(ref.min()) < 0.95
    torch.testing.assert_close(eager.double(), ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(got.double(), ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize("wants", [("normal",), ("normal", "kernel", "weights")], ids=["normal", "normal+kernel"])
def test_jacobian_forward_in_smaller_steps_equals_one_step(device, monkeypatch, wants):
    """The Jacobian forward (_ViewOcclusion: no texture gradient) runs in steps of at most
    ``_JACOBIAN_POINTS_CPU`` sample points on the CPU, fewer pixels than the caller's tile: the
    values and every gradient are those of one step per view (each pixel's Jacobian is its own)."""
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")  # the torch path's internals (Numba: tests/test_ssao_numba.py)
    from ssao_torch import _ssao_chunk as K

    pos, nrm, mask, P = _inputs(device)
    ao0, g0 = _grads(pos, nrm, mask, P, "bilinear", "smooth", 0.1, "analytic", wants, chunk=6)
    counts = []
    orig = K._tile_ranges
    monkeypatch.setattr(K, "_tile_ranges", lambda N, T: counts.append(len(orig(N, T))) or orig(N, T))
    monkeypatch.setattr(K, "_JACOBIAN_POINTS_CPU", 6 * 8)          # steps of 8 pixels: 13 per view (last 3)
    ao1, g1 = _grads(pos, nrm, mask, P, "bilinear", "smooth", 0.1, "analytic", wants, chunk=6)
    if torch.device(device).type == "cpu":
        assert counts and max(counts) == 13, counts                 # both views in 13 steps
    torch.testing.assert_close(ao1, ao0, rtol=0, atol=1e-13)
    for a, b in zip(g1, g0):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-11)
    assert all(float(g.abs().sum()) > 0 for g in g0)


@pytest.mark.parametrize("wants", [("position", "normal"), ("normal",), ("normal", "kernel")],
                         ids=["position+normal", "normal", "normal+kernel"])
def test_samples_behind_the_eye_plane_analytic_equals_checkpoint(device, monkeypatch, wants):
    """Samples at or behind the eye plane (clip w clamped to 1e-6): their w derivative is masked
    out. Here some are (checked), and the analytic gradients (texture recomputation, per-pixel and
    per-sample Jacobians) equal autograd's own through the checkpointed forward."""
    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")  # the torch path's internals (Numba: tests/test_ssao_numba.py)
    from ssao_torch import _ssao_chunk as K

    pos, nrm, mask, P = _inputs(device)
    pos = pos * 0.2                                              # depth ~0.4, radius 0.6-0.9: samples behind the eye
    clamped = []
    orig = K._project_and_lookup

    def spy(*args, **kw):
        pr = orig(*args, **kw)
        if pr.valid is not None:
            clamped.append(float(pr.valid.to(torch.float64).min()) == 0.0)
        return pr
    monkeypatch.setattr(K, "_project_and_lookup", spy)
    ao0, g0 = _grads(pos, nrm, mask, P, "bilinear", "smooth", 0.1, "analytic", wants)
    assert clamped and any(clamped)                              # the mask masked something
    ao1, g1 = _grads(pos, nrm, mask, P, "bilinear", "smooth", 0.1, "checkpoint", wants)
    torch.testing.assert_close(ao0, ao1, rtol=0, atol=1e-13)
    for a, b in zip(g0, g1):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
    assert all(float(g.abs().sum()) > 0 for g in g0[:2])
