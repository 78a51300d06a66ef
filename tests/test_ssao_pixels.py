"""``ssao(..., pixels=)``: the AO of a subset of each view's pixels.

The reference is the obvious one: the full image, gathered at the same indices. A subset call
must give the same values and the same gradients (every input, every backward path), tiled or
not, with repeats and per-view different indices; bad indices are refused naming ``pixels``.
"""
from __future__ import annotations

import importlib

import pytest
import torch

from ssao_torch.kernel import sphere_kernel
from ssao_torch.settings import SSAOSettings
from ssao_torch.ssao import ssao

from test_ssao import wavy
from test_ssao_perf import count_syncs

F64 = torch.float64
ssao_mod = importlib.import_module("ssao_torch.ssao")


def _inputs(device=None, dtype=F64):
    """Two views (9 × 11) of a bumpy surface with a background corner (no depth ties)."""
    pos, nrm, P = wavy(H=9, W=11, seed=5, device=device, dtype=dtype)
    mask = torch.ones(1, 1, 9, 11, dtype=torch.bool, device=device)
    mask[:, :, :2, :3] = False
    pos, nrm = pos * mask, nrm * mask
    return (torch.cat((pos, pos * 1.1)), torch.cat((nrm, nrm)), torch.cat((mask, mask)), torch.cat((P, P)))


def _gather(img, idx):
    """``(B, C, H, W)`` → ``(B, C, M)`` at row-major ``idx (B, M)``."""
    B, C = img.shape[:2]
    return img.flatten(2).gather(2, idx[:, None].expand(B, C, idx.shape[1]))


def _indices(B=2, N=99, M=37, seed=0, device=None):
    g = torch.Generator().manual_seed(seed)
    idx = torch.stack([torch.randperm(N, generator=g)[:M] for _ in range(B)])
    idx[:, -3:] = idx[:, :3]                            # repeats
    idx[1, 0] = 0                                       # a background pixel (top-left corner)
    return idx.to(device)


SETTINGS = [
    dict(lookup="nearest", range_check="hard"),
    dict(lookup="bilinear", range_check="smooth", tau=0.05),
    dict(lookup="nearest", range_check="smooth", tau=0.02, strength=0.7, power=1.4),
]


@pytest.mark.parametrize("kw", SETTINGS)
def test_values_equal_the_full_image_gathered(kw, device):
    pos, nrm, mask, P = _inputs(device)
    s = SSAOSettings(radius=0.35, bias=0.01, samples=12, **kw)
    idx = _indices(device=device)
    full, occ = ssao(pos, nrm, P, settings=s, mask=mask, return_occlusion=True)
    sub, occ_sub = ssao(pos, nrm, P, settings=s, mask=mask, pixels=idx, return_occlusion=True)
    assert sub.shape == occ_sub.shape == (2, 1, idx.shape[1]) and sub.dtype == pos.dtype
    assert float(full.min()) < 0.9                      # occluded somewhere: a real comparison
    torch.testing.assert_close(sub, _gather(full, idx), rtol=0, atol=1e-12)
    torch.testing.assert_close(occ_sub, _gather(occ, idx), rtol=0, atol=1e-12)
    assert float(sub[1, 0, 0]) == 1.0 and float(occ_sub[1, 0, 0]) == 0.0   # background


def test_int32_indices_and_depth_and_weights(device):
    pos, nrm, mask, P = _inputs(device)
    w = torch.linspace(0.2, 1.8, 10, dtype=F64, device=device)
    s = SSAOSettings(radius=0.4, samples=10, weights=w, lookup="bilinear", tau=0.03)
    idx = _indices(M=20, device=device)
    depth = -pos[:, 2:3]
    full = ssao(pos, nrm, P, settings=s, mask=mask, depth=depth)
    sub = ssao(pos, nrm, P, settings=s, mask=mask, depth=depth, pixels=idx.int())
    torch.testing.assert_close(sub, _gather(full, idx), rtol=0, atol=1e-12)


@pytest.mark.parametrize("lookup,tau", [("bilinear", 0.05), ("nearest", 0.02)])
@pytest.mark.parametrize("backward", ["analytic", "checkpoint"])
def test_gradients_equal_the_full_image_gathered(lookup, tau, backward):
    """Gradients to the G-buffer, radius/bias/power, the kernel and the weights: the subset's
    equal the full image's with the loss's weights only on the gathered pixels."""
    pos, nrm, mask, P = _inputs()
    idx = _indices()
    wts = torch.rand(2, 1, idx.shape[1], generator=torch.Generator().manual_seed(1), dtype=F64)

    def leaves():
        return [t.clone().requires_grad_(True) for t in (
            pos, nrm, torch.tensor([0.35, 0.3], dtype=F64), torch.tensor(0.01, dtype=F64),
            torch.tensor(1.3, dtype=F64), sphere_kernel(8, seed=2).double() * 0.9 + 0.05,
            torch.linspace(0.5, 1.5, 8, dtype=F64))]

    def run(sub):
        p, n, r, b, pw, k, w = leaves()
        s = SSAOSettings(radius=r, bias=b, power=pw, kernel=k, weights=w, lookup=lookup, tau=tau,
                         range_check="smooth")
        out = ssao_mod._ssao(s, p, n, P, mask=mask, backward=backward, pixels=idx if sub else None)
        (out if sub else _gather(out, idx)).mul(wts).sum().backward()
        return [t.grad for t in (p, n, r, b, pw, k, w)]

    for name, a, b in zip(("position", "normal", "radius", "bias", "power", "kernel", "weights"),
                          run(True), run(False)):
        assert a is not None and torch.isfinite(a).all(), name
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12, msg=name)
    assert run(True)[0].abs().sum() > 0


def test_tiled_subset_equals_untiled(monkeypatch):
    """Tiles of a subset (a tiny point budget: ragged tiles of the M columns) give the same values
    and gradients as one tile."""
    from ssao_torch import _ssao_chunk as K

    pos, nrm, mask, P = _inputs()
    idx = _indices(M=41)
    s = SSAOSettings(radius=0.35, samples=8, lookup="bilinear", tau=0.04)

    def run():
        r = torch.tensor(0.35, dtype=F64, requires_grad=True)
        out = ssao(pos, nrm, P, settings=s.replace(radius=r), mask=mask, pixels=idx)
        out.square().sum().backward()
        return out.detach(), r.grad

    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")                 # the torch path's tiles (the kernel tiles on its own)
    ref = run()
    tiles = []
    orig = K._tile_ranges
    monkeypatch.setattr(K, "_tile_ranges", lambda N, T: tiles.append(len(orig(N, T))) or orig(N, T))
    monkeypatch.setattr(ssao_mod, "_DEFAULT_POINTS_CPU", 8 * 6)
    monkeypatch.setattr(ssao_mod, "_DEFAULT_POINTS_OTHER", 8 * 6)
    got = run()
    assert tiles and min(tiles) > 1, tiles
    torch.testing.assert_close(got[0], ref[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(got[1], ref[1], rtol=1e-10, atol=1e-12)


def test_gradcheck_through_the_subset():
    pos, nrm, mask, P = _inputs()
    pos, nrm, mask, P = pos[:1, :, 3:8, 4:10], nrm[:1, :, 3:8, 4:10], mask[:1, :, 3:8, 4:10], P[:1]
    idx = torch.tensor([[0, 7, 13, 13, 29]])
    k = sphere_kernel(4, seed=1).double() * 0.8 + 0.1

    def f(p, r, kern):
        s = SSAOSettings(radius=r, kernel=kern, lookup="bilinear", tau=0.1, range_check="smooth")
        return ssao(p, nrm, P, settings=s, mask=mask, pixels=idx)

    r = torch.tensor(0.3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(f, (pos.clone().requires_grad_(True), r, k.clone().requires_grad_(True)))


def test_one_sync_with_checks_and_none_without():
    pos, nrm, mask, P = _inputs()
    idx = _indices()
    s = SSAOSettings(radius=0.35, samples=8)
    ssao(pos, nrm, P, settings=s, mask=mask, pixels=idx)
    with count_syncs() as seen:
        ssao(pos, nrm, P, settings=s, mask=mask, pixels=idx)
    assert len(seen) == 1, seen
    with count_syncs() as seen:
        ssao(pos, nrm, P, settings=s, mask=mask, pixels=idx, validate=False)
    assert seen == []


@pytest.mark.parametrize("bad,err,msg", [
    ([[0, 1], [2, 3]], TypeError, "pixels: expected a \\(B, M\\) integer tensor"),
    (torch.zeros(2, 3), TypeError, "pixels: expected an integer dtype"),
    (torch.zeros(2, dtype=torch.long), ValueError, "pixels: expected shape \\(B, M\\) = \\(2, M >= 1\\)"),
    (torch.zeros(1, 3, dtype=torch.long), ValueError, "pixels: expected shape"),
    (torch.zeros(2, 0, dtype=torch.long), ValueError, "pixels: expected shape"),
    (torch.tensor([[0, 99], [1, 2]]), ValueError, "pixels: expected row-major pixel indices in \\[0, H \\* W\\) = "
                                                  "\\[0, 99\\).*got 1 outside, e.g. 99"),
    (torch.tensor([[0, 1], [-1, 2]]), ValueError, "got 1 outside, e.g. -1"),
])
def test_bad_pixels_are_refused_naming_the_argument(bad, err, msg):
    pos, nrm, mask, P = _inputs()
    with pytest.raises(err, match=msg):
        ssao(pos, nrm, P, radius=0.3, samples=4, mask=mask, pixels=bad)


def test_compiled_subset_matches_eager():
    """``torch.compile(fullgraph=True)`` with ``validate=False`` (aot_eager: the capture, not
    inductor's numerics) gives the eager subset."""
    pos, nrm, mask, P = _inputs(dtype=torch.float32)
    idx = _indices()
    s = SSAOSettings(radius=0.35, samples=8, lookup="bilinear", tau=0.05)

    def f(p):
        return ssao(p, nrm, P, settings=s, mask=mask, pixels=idx, validate=False)

    got = torch.compile(f, fullgraph=True, backend="aot_eager")(pos)
    torch.testing.assert_close(got, f(pos), rtol=0, atol=1e-6)


def test_module_forward_takes_pixels():
    from ssao_torch.ssao import SSAO

    pos, nrm, mask, P = _inputs()
    m = SSAO.from_settings(SSAOSettings(radius=0.35, samples=8), dtype=F64)
    idx = _indices()
    torch.testing.assert_close(m(pos, nrm, P, mask=mask, pixels=idx), _gather(m(pos, nrm, P, mask=mask), idx),
                               rtol=0, atol=1e-12)


@pytest.mark.parametrize("kw", SETTINGS[:2])
def test_fast_subset_matches_the_loop_reference(kw):
    """The per-pixel loop oracle (:func:`ssao_torch.ssao.ssao_loop`, the same ``pixels`` argument)."""
    from ssao_torch.ssao import ssao_loop

    pos, nrm, mask, P = _inputs()
    s = SSAOSettings(radius=0.35, bias=0.01, samples=6, **kw)
    idx = _indices(M=15)
    got = ssao(pos, nrm, P, settings=s, mask=mask, pixels=idx, return_occlusion=True)
    ref = ssao_loop(pos, nrm, P, settings=s, mask=mask, pixels=idx, return_occlusion=True)
    assert ref[0].shape == (2, 1, 15)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


def test_kernel_and_weights_gradients_without_a_gbuffer_gradient():
    """Only the parameters and the kernel/weights require grad: the per-sample Jacobian path
    (``_ViewOcclusion`` with sample rows) on a subset equals the full image gathered."""
    from ssao_torch import _ssao_chunk as K

    pos, nrm, mask, P = _inputs()
    idx = _indices()
    wts = torch.rand(2, 1, idx.shape[1], generator=torch.Generator().manual_seed(2), dtype=F64)
    seen = []
    real = K._ViewOcclusion.apply

    def run(sub):
        k = (sphere_kernel(8, seed=4).double() * 0.9 + 0.05).requires_grad_(True)
        w = torch.linspace(0.5, 1.5, 8, dtype=F64).requires_grad_(True)
        r = torch.tensor(0.35, dtype=F64, requires_grad=True)
        s = SSAOSettings(radius=r, kernel=k, weights=w, lookup="bilinear", tau=0.05, range_check="smooth")
        out = ssao(pos, nrm, P, settings=s, mask=mask, pixels=idx if sub else None)
        (out if sub else _gather(out, idx)).mul(wts).sum().backward()
        return k.grad, w.grad, r.grad

    K._ViewOcclusion.apply = lambda *a: seen.append(1) or real(*a)
    try:
        got, ref = run(True), run(False)
    finally:
        K._ViewOcclusion.apply = real
    assert seen
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-13)


def test_forward_mode_through_a_subset():
    """``torch.func.jvp`` in the radius and bias (the forward-mode Function) on a subset."""
    pos, nrm, mask, P = _inputs()
    idx = _indices()
    s = SSAOSettings(samples=8, lookup="bilinear", tau=0.05, range_check="smooth")

    def f(r, b, sub):
        out = ssao(pos, nrm, P, settings=s.replace(radius=r, bias=b), mask=mask, pixels=idx if sub else None)
        return out if sub else _gather(out, idx)

    r, b = torch.tensor(0.35, dtype=F64), torch.tensor(0.01, dtype=F64)
    t = (torch.tensor(1.0, dtype=F64), torch.tensor(-0.5, dtype=F64))
    got = torch.func.jvp(lambda r, b: f(r, b, True), (r, b), t)
    ref = torch.func.jvp(lambda r, b: f(r, b, False), (r, b), t)
    assert float(ref[1].abs().max()) > 0
    for a, c in zip(got, ref):
        torch.testing.assert_close(a, c, rtol=1e-10, atol=1e-12)


def test_tiled_subset_with_a_position_gradient(monkeypatch):
    """A position gradient (texture scatter) through a tiled subset: the tile rule uses the
    texture's H·W (not M) as its lower bound, and the gradient equals the untiled one."""
    from ssao_torch import _ssao_chunk as K

    pos, nrm, mask, P = _inputs()
    idx = _indices(M=41)
    s = SSAOSettings(radius=0.35, samples=8, lookup="bilinear", tau=0.04)

    def run():
        p = pos.clone().requires_grad_(True)
        ssao(p, nrm, P, settings=s, mask=mask, pixels=idx).square().sum().backward()
        return p.grad

    monkeypatch.setenv("SSAO_TORCH_NUMBA", "0")                 # the torch path's tiles (the kernel tiles on its own)
    ref = run()
    tiles = []
    orig = K._tile_ranges
    monkeypatch.setattr(K, "_tile_ranges", lambda N, T: tiles.append(len(orig(N, T))) or orig(N, T))
    monkeypatch.setattr(ssao_mod, "_DEFAULT_POINTS_CPU", 8)     # 1 pixel per tile without the rule
    monkeypatch.setattr(ssao_mod, "_DEFAULT_POINTS_OTHER", 8)
    assert ssao_mod._tile_pixels(8, 41, tex_grad=True, tex_pixels=99) == 13   # ceil(99 / 8) pixels
    got = run()
    assert tiles and min(tiles) == 4, tiles                      # 41 pixels in tiles of 13
    torch.testing.assert_close(got, ref, rtol=1e-10, atol=1e-13)
