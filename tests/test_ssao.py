"""Tests of the SSAO core (:mod:`ssao_torch.ssao`, :mod:`ssao_torch.kernel`).

Synthetic G-buffers are analytic (:func:`helpers.planes_gbuffer`): every pixel centre's ray is
intersected with a set of planes (nearest positive hit among the planes facing the camera — the
inside of a convex room, so an inner corner is two such planes). The slow per-pixel loop :func:`ssao_loop` is the oracle.
"""
from __future__ import annotations

import math

import pytest
import torch

from ssao_torch.conventions import pixel_centers_ndc
from ssao_torch.kernel import hemisphere_kernel, make_kernel, noise_tile, sphere_kernel
from ssao_torch.ssao import SSAO, position_from_depth, ssao, ssao_loop

from helpers import DTYPES, numba_values_atol, planes_gbuffer, tol, view_camera

F64 = torch.float64


# ----------------------------------------------------------------------------------------------
# analytic G-buffers
# ----------------------------------------------------------------------------------------------

def proj_for(H, W, fov=60.0, dtype=F64):
    return view_camera(H, W, fov, dtype=dtype).proj


def planes(planes_, H, W, fov=60.0, dtype=F64, jitter=0.0, seed=0, device=None):
    """:func:`helpers.planes_gbuffer` of an identity-view camera as ``(position, normal, mask, proj)``
    (``(1, 3, H, W)``, ``(1, 3, H, W)``, ``(1, 1, H, W)``, ``(1, 4, 4)``; view space = world space)."""
    gb = planes_gbuffer(view_camera(H, W, fov), planes_, jitter=jitter, seed=seed, dtype=dtype, device=device)
    return gb.position, gb.normal, gb.mask, gb.camera.proj


def wall(H=12, W=16, z=-2.0, tilt=0.0, **kw):
    return planes([((math.sin(tilt), 0.0, math.cos(tilt)), (0.0, 0.0, z))], H, W, **kw)


def corner(H=12, W=16, **kw):
    """An inner (concave) vertical corner at x = 0, z = −3, opening towards the camera."""
    return planes([((1.0, 0.0, 1.0), (0.0, 0.0, -3.0)), ((-1.0, 0.0, 1.0), (0.0, 0.0, -3.0))], H, W, **kw)


def room(H=12, W=16, **kw):
    """The inside of a box: back wall, floor, ceiling and two side walls."""
    return planes([((0, 0, 1), (0, 0, -4)), ((0, 1, 0), (0, -1, 0)), ((0, -1, 0), (0, 1.2, 0)),
                           ((1, 0, 0), (-1.5, 0, 0)), ((-1, 0, 0), (1.3, 0, 0))], H, W, **kw)


def step(H=12, W=16, device=None, **kw):
    """A floor-like plane with a raised half (depth discontinuity at x = 0) and background above."""
    pos, nrm, mask, P = planes([((0, 0, 1), (0, 0, -3))], H, W, **kw)
    cols = torch.arange(W) >= W // 2
    rows = torch.arange(H) < H // 4
    pos = pos.clone()
    pos[:, 2, :, cols] = pos[:, 2, :, cols] * 0.8  # closer (a slab, normal still +z)
    bg = rows[:, None] & ~cols[None, :]
    pos[:, :, bg] = 0
    nrm = nrm.clone()
    nrm[:, :, bg] = 0
    mask = mask.clone()
    mask[:, :, bg] = False
    return pos.to(device), nrm.to(device), mask.to(device), P.to(device)


def untied(pos, mask, scale=1e-4, seed=0):
    """``pos`` with each covered pixel's depth moved by up to ``scale`` (relative, uniform noise), so
    that no sample lands exactly on its own pixel's plane. On :func:`step`'s fronto-parallel planes
    a sample's looked-up z equals the pixel's z up to the last bit of the lookup, which sits on the
    kink of ``|z_s − p.z|`` in the relaxed hard range: the subgradient taken there depends on that
    bit, and the bits of the projection GEMM differ between CPUs and between MKL's kernels for
    different shapes (measured: an AMD EPYC with AVX2, where the Numba kernel's lookups and the
    torch path's are not bit-identical as they are on the AVX-512 development machine). Tests that
    compare two backwards at 1e-9 use this; the analytic cases keep the exact planes."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(pos.shape[0], 1, *pos.shape[2:], generator=g, dtype=F64).to(pos.device, pos.dtype)
    z = pos[:, 2:3] * (1.0 + scale * (2.0 * u - 1.0) * mask)
    return torch.cat((pos[:, :2], z), dim=1)


def wavy(H=10, W=12, dtype=F64, seed=0, device=None):
    """A smooth bumpy height field seen from the front, with jittered normals (no ties)."""
    P = proj_for(H, W)
    xy = pixel_centers_ndc(H, W, dtype=F64)
    f = float(P[0, 1, 1])
    g = torch.Generator().manual_seed(seed)
    depth = 2.0 + 0.3 * torch.sin(3 * xy[..., 0] + 0.3) * torch.cos(2 * xy[..., 1]) \
        + 1e-3 * torch.rand(H, W, generator=g, dtype=F64)
    pos = torch.stack((xy[..., 0] * depth * (W / H) / f, xy[..., 1] * depth / f, -depth))[None]
    nrm = torch.randn(1, 3, H, W, generator=g, dtype=F64) * 0.3
    nrm[:, 2] += 1.0
    return pos.to(device, dtype), nrm.to(device, dtype), P.to(device, dtype)


# ----------------------------------------------------------------------------------------------
# kernel and noise
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("S", [1, 16, 32, 64, 7])
def test_hemisphere_kernel_properties(S):
    k = hemisphere_kernel(S, seed=3)
    assert k.shape == (S, 3) and k.dtype == torch.float32
    assert bool((k[:, 2] >= 0).all())
    i = torch.arange(S, dtype=torch.float32)
    bound = 0.1 + 0.9 * (i / S) ** 2
    assert bool((k.norm(dim=1) <= bound + 1e-6).all())
    assert torch.equal(k, hemisphere_kernel(S, seed=3))
    assert not torch.equal(k, hemisphere_kernel(S, seed=4))


def test_kernel_generation_matches_learnopengl_recipe():
    # the documented recipe, written out: 4 uniforms per sample from a seeded CPU generator
    S, seed = 12, 5
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(S, 4, generator=g, dtype=F64)
    want = []
    for i in range(S):
        v = torch.tensor([2 * u[i, 0] - 1, 2 * u[i, 1] - 1, u[i, 2]], dtype=F64)
        v = v / v.norm() * u[i, 3]
        s = i / S
        want.append(v * (0.1 + 0.9 * s * s))
    torch.testing.assert_close(make_kernel(S, seed, dtype=F64), torch.stack(want), rtol=0, atol=1e-15)


def test_sphere_kernel_and_noise(device):
    # drawn on the CPU: the same numbers on every device
    assert torch.equal(hemisphere_kernel(16, seed=2, device=device).cpu(), hemisphere_kernel(16, seed=2))
    assert torch.equal(noise_tile(2, device=device).cpu(), noise_tile(2))
    k = sphere_kernel(256, seed=0)
    assert (k[:, 2] < 0).float().mean().item() == pytest.approx(0.5, abs=0.1)
    nz = noise_tile(7)
    assert nz.shape == (4, 4, 3) and bool((nz[..., 2] == 0).all()) and bool((nz.abs() <= 1).all())
    assert torch.equal(nz, noise_tile(7)) and not torch.equal(nz, noise_tile(8))
    assert noise_tile(1, dtype=F64).dtype == F64


def test_kernel_bad_input():
    with pytest.raises(ValueError, match="samples"):
        hemisphere_kernel(0)
    with pytest.raises(TypeError, match="samples"):
        hemisphere_kernel(4.0)
    with pytest.raises(TypeError, match="seed"):
        noise_tile("a")
    with pytest.raises(ValueError, match="kernel_shape"):
        make_kernel(4, 0, "cube")


# ----------------------------------------------------------------------------------------------
# fast path == per-pixel loop
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check", ["none", "hard", "smooth"])
@pytest.mark.parametrize("tau", [0.0, 0.05])
def test_fast_path_matches_loop(device, lookup, range_check, tau):
    pos, nrm, P = wavy(device=device)
    kw = dict(radius=0.4, bias=0.02, power=1.7, samples=8, seed=1, lookup=lookup, range_check=range_check, tau=tau)
    ao, occ = ssao(pos, nrm, P, return_occlusion=True, **kw)
    ao_ref, occ_ref = ssao_loop(pos, nrm, P, return_occlusion=True, **kw)
    assert ao.shape == (1, 1, 10, 12)
    if tau == 0.0 and range_check != "smooth":
        assert torch.equal(occ, occ_ref)  # integer counts, sample for sample
    torch.testing.assert_close(occ, occ_ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(ao, ao_ref, rtol=0, atol=1e-12)
    assert 0 < occ.mean() < 8  # the scene is neither empty nor saturated


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
def test_fast_path_matches_loop_in_each_dtype(device, dtype, lookup):
    # the loop reads the same (rounded) inputs in float64: float32 agrees to float32 rounding
    pos, nrm, P = wavy(dtype=dtype, device=device)
    kw = dict(radius=0.4, bias=0.02, power=1.7, samples=8, seed=1, lookup=lookup, range_check="smooth", tau=0.05)
    ao, occ = ssao(pos, nrm, P, return_occlusion=True, **kw)
    ao_ref, occ_ref = ssao_loop(pos, nrm, P, return_occlusion=True, **kw)
    assert ao.dtype == ao_ref.dtype == dtype and ao.device == ao_ref.device == pos.device
    torch.testing.assert_close(ao, ao_ref, **tol(dtype))
    torch.testing.assert_close(occ, occ_ref, **(tol(dtype) if dtype == F64 else dict(rtol=0, atol=2e-4)))


@pytest.mark.parametrize("scene", [corner, room, step])
def test_fast_path_matches_loop_scenes(device, scene):
    pos, nrm, mask, P = scene(H=10, W=14, jitter=0.05, device=device)
    for lookup in ("nearest", "bilinear"):
        kw = dict(radius=0.6, samples=8, kernel_shape="sphere", lookup=lookup, mask=mask, range_check="hard")
        _, occ = ssao(pos, nrm, P, return_occlusion=True, **kw)
        _, occ_ref = ssao_loop(pos, nrm, P, return_occlusion=True, **kw)
        assert torch.equal(occ, occ_ref)


def test_batch_and_per_view_parameters_match_single_views(device):
    pos1, nrm1, P1 = wavy(seed=1, device=device)
    pos2, nrm2, mask2, P2 = corner(H=10, W=12, device=device)
    pos = torch.cat((pos1, pos2))
    nrm = torch.cat((nrm1, nrm2))
    mask = torch.cat((pos1[:, 2:3] < 0, mask2))
    P = torch.cat((P1, P2))
    r = torch.tensor([0.3, 0.7], dtype=F64, device=device)
    b = torch.tensor([0.01, 0.05], dtype=F64, device=device)
    pw = torch.tensor([1.0, 2.0], dtype=F64, device=device)
    ao = ssao(pos, nrm, P, r, b, pw, samples=8, mask=mask)
    for i in range(2):
        one = ssao(pos[i:i + 1], nrm[i:i + 1], P[i], float(r[i]), float(b[i]), float(pw[i]), samples=8,
                   mask=mask[i:i + 1])
        torch.testing.assert_close(ao[i:i + 1], one, rtol=0, atol=1e-14)


@pytest.mark.parametrize("chunk", [1, 3, 16])
def test_chunking_does_not_change_result(device, chunk):
    pos, nrm, P = wavy(device=device)
    full = ssao(pos, nrm, P, samples=16, chunk=16)
    torch.testing.assert_close(ssao(pos, nrm, P, samples=16, chunk=chunk), full, rtol=0, atol=1e-13)


# ----------------------------------------------------------------------------------------------
# analytic cases
# ----------------------------------------------------------------------------------------------

def _texel_depth_error(pos):
    """Largest depth step between neighbouring texels: the bias must exceed about half of it."""
    z = pos[0, 2]
    return float((z[:, 1:] - z[:, :-1]).abs().max() + (z[1:] - z[:-1]).abs().max())


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("tilt", [0.0, 0.5])
def test_flat_plane_hemisphere_unoccluded(device, lookup, tilt):
    # On a tilted plane the texel-centre depth differs from the plane at the sample's projection by up
    # to half a texel times the slope: the classic SSAO self-occlusion that the bias exists for.
    pos, nrm, mask, P = wall(H=24, W=32, tilt=tilt, device=device)
    assert bool(mask.all())
    bias = 0.025 + _texel_depth_error(pos)
    assert (bias == 0.025) == (tilt == 0.0)
    ao = ssao(pos, nrm, P, radius=0.5, bias=bias, samples=32, lookup=lookup)
    assert bool((ao == 1).all())
    # without that allowance the tilted plane self-occludes under the nearest lookup
    if tilt and lookup == "nearest":
        assert bool((ssao(pos, nrm, P, radius=0.5, bias=0.0, samples=32, lookup=lookup) < 1).any())


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
def test_flat_plane_sphere_kernel_about_half(device, lookup):
    pos, nrm, mask, P = wall(H=16, W=16, device=device)
    ao = ssao(pos, nrm, P, radius=0.3, bias=0.0, samples=64, kernel_shape="sphere", lookup=lookup,
              range_check="none")
    frac = 1 - ao.mean().item()
    k = sphere_kernel(64)
    assert frac == pytest.approx(0.5, abs=0.1)
    # at bias 0 each sample below the tangent plane occludes (the wall is exactly planar)
    assert frac == pytest.approx((k[:, 2] < 0).double().mean().item(), abs=0.05)


def test_inner_corner_is_occluded_most_near_the_crease(device):
    H, W = 24, 48
    pos, nrm, mask, P = corner(H=H, W=W, device=device)
    ao = ssao(pos, nrm, P, radius=0.8, samples=32, lookup="nearest")
    crease = ao[0, 0, :, W // 2 - 1:W // 2 + 1].mean()
    far = ao[0, 0, :, [0, 1, -2, -1]].mean()
    assert crease < 0.9
    assert crease < far
    # one wall of the corner alone (same pixels, same settings) is much less occluded at the crease:
    # the occlusion there comes from the other wall
    posw, nrmw, _, Pw = planes([((1.0, 0.0, 1.0), (0.0, 0.0, -3.0))], H, W, device=device)
    alone = ssao(posw, nrmw, Pw, radius=0.8, samples=32, lookup="nearest")
    assert crease < alone[0, 0, :, W // 2 - 1:W // 2 + 1].mean() - 0.05


@pytest.mark.parametrize("scene", [corner, room])
def test_occlusion_grows_with_radius(device, scene):
    pos, nrm, mask, P = scene(H=12, W=16, device=device)
    means = [ssao(pos, nrm, P, radius=r, samples=32, range_check="none", mask=mask).mean().item()
             for r in (0.1, 0.2, 0.4, 0.8)]
    assert all(a >= b for a, b in zip(means, means[1:]))
    assert means[0] > means[-1]


def test_background_pixels_are_one_and_background_never_occludes(device):
    pos, nrm, mask, P = step(H=12, W=16, device=device)
    assert not bool(mask.all())
    ao = ssao(pos, nrm, P, radius=0.5, samples=16, mask=mask, kernel_shape="sphere")
    assert bool((ao[~mask] == 1).all())
    # the plane next to the background is not occluded by it (hemisphere kernel, flat surface)
    ao_h = ssao(pos, nrm, P, radius=0.5, samples=16, mask=mask, lookup="nearest")
    left = ~torch.zeros(12, 16, dtype=torch.bool, device=device)
    left[:, 16 // 2 - 2:] = False  # stay away from the step edge
    assert bool((ao_h[0, 0][left] == 1).all())


def test_zero_offset_sample_has_zero_depth_gap(device):
    # k = 0 samples the pixel itself: z_s = p.z exactly, smooth range = 1, test fails by the bias.
    pos, nrm, mask, P = wall(device=device)
    k = torch.zeros(1, 3, dtype=F64, device=device)
    ao, occ = ssao(pos, nrm, P, kernel=k, bias=0.0, lookup="nearest", return_occlusion=True)
    assert bool((occ == 1).all()) and bool((ao == 0).all())  # z_s >= s.z + 0 holds with equality
    ao, occ = ssao(pos, nrm, P, kernel=k, bias=0.01, lookup="nearest", return_occlusion=True)
    assert bool((occ == 0).all())


def test_tau_converges_to_hard_result(device):
    pos, nrm, P = wavy(device=device)
    kw = dict(radius=0.4, samples=16, lookup="bilinear", range_check="hard")
    hard = ssao(pos, nrm, P, **kw)
    errs = [(ssao(pos, nrm, P, tau=t, **kw) - hard).abs().max().item() for t in (1e-1, 1e-2, 1e-3, 1e-6)]
    assert all(a >= b for a, b in zip(errs, errs[1:]))
    assert errs[-1] < 1e-6


def test_depth_buffer_lookup_and_reconstruction(device):
    pos, nrm, mask, P = room(H=10, W=12, device=device)
    depth = -pos[:, 2:3]
    torch.testing.assert_close(ssao(pos, nrm, P, samples=8, depth=depth), ssao(pos, nrm, P, samples=8),
                               rtol=0, atol=0)
    rec = position_from_depth(depth, P)
    torch.testing.assert_close(rec, pos, rtol=0, atol=1e-12)
    # a depth buffer alone (positions rebuilt through the inverse projection) gives the same AO
    torch.testing.assert_close(ssao(rec, nrm, P, samples=8, depth=depth), ssao(pos, nrm, P, samples=8),
                               rtol=0, atol=1e-10)


def test_dtype_and_device_follow_inputs(device):
    pos, nrm, P = wavy(dtype=torch.float32, device=device)
    ao = ssao(pos, nrm, P, samples=8)
    assert ao.dtype == torch.float32 and ao.device == pos.device
    ao64 = ssao(pos.double(), nrm.double(), P.double(), samples=8)
    assert (ao.double() - ao64).abs().max() < 1e-3


# ----------------------------------------------------------------------------------------------
# Module
# ----------------------------------------------------------------------------------------------

def test_module_matches_function_and_learns(device):
    pos, nrm, P = wavy(device=device)
    m = SSAO(radius=0.4, bias=0.03, power=1.5, samples=8, seed=2, tau=0.05, dtype=F64).to(device)
    got = m(pos, nrm, P)
    want = ssao(pos, nrm, P, 0.4, 0.03, 1.5, samples=8, seed=2, tau=0.05)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-12)
    assert {n for n, _ in m.named_parameters()} == {"raw_radius", "raw_bias", "raw_power"}
    assert {n for n, _ in m.named_buffers()} == {"kernel", "noise"}
    got.mean().backward()
    for p in m.parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
    # softplus parametrisation: any raw value is a positive setting
    with torch.no_grad():
        m.raw_bias.fill_(-50.0)
    assert m.bias.item() > 0


def test_module_accepts_gbuffer_and_per_view_parameters(device):
    from ssao_torch.camera import Camera
    from ssao_torch.gbuffer import GBuffer

    pos, nrm, mask, P = room(H=8, W=10, device=device)
    pos, nrm, mask = (torch.cat((x, x)) for x in (pos, nrm, mask))
    cam = Camera(view=torch.eye(4, dtype=F64, device=device), proj=P.expand(2, 4, 4), width=10, height=8)
    gb = GBuffer(position=pos, normal=nrm, depth=-pos[:, 2:3], mask=mask, face_id=torch.zeros_like(mask, dtype=torch.int64),
                 bary=torch.zeros_like(pos), camera=cam)
    m = SSAO(radius=torch.tensor([0.3, 0.6]), samples=8, dtype=F64).to(device)
    ao = m(gb)
    assert ao.shape == (2, 1, 8, 10)
    torch.testing.assert_close(ao[1:], ssao(pos[:1], nrm[:1], P, 0.6, samples=8, mask=mask[:1]), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="bias"):
        SSAO(bias=0.0)
    with pytest.raises(ValueError, match="normal"):
        m(gb, nrm)


# ----------------------------------------------------------------------------------------------
# gradients
# ----------------------------------------------------------------------------------------------

def _grad_inputs(seed=0, device=None):
    pos, nrm, P = wavy(H=5, W=6, seed=seed, device=device)
    return pos, nrm, P


@pytest.mark.parametrize("range_check", ["hard", "smooth"])
def test_gradcheck_parameters(device, range_check):
    pos, nrm, P = _grad_inputs(device=device)
    k = hemisphere_kernel(4, seed=1, dtype=F64, device=device)

    def f(r, b, pw):
        return ssao(pos, nrm, P, r, b, pw, kernel=k, tau=0.3, lookup="bilinear", range_check=range_check)

    r = torch.tensor([0.45], dtype=F64, device=device, requires_grad=True)
    b = torch.tensor(0.031, dtype=F64, device=device, requires_grad=True)
    pw = torch.tensor(1.3, dtype=F64, device=device, requires_grad=True)
    assert torch.autograd.gradcheck(f, (r, b, pw), eps=1e-6, atol=1e-5)


def test_gradcheck_position_and_normal(device):
    pos, nrm, P = _grad_inputs(seed=3, device=device)
    k = hemisphere_kernel(3, seed=2, dtype=F64, device=device)
    nz = noise_tile(1, dtype=F64, device=device)

    def f(p, n):
        return ssao(p, n, P, 0.37, 0.02, 1.2, kernel=k, noise=nz, tau=0.3, lookup="bilinear")

    p = pos.clone().requires_grad_(True)
    n = nrm.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (p, n), eps=1e-7, atol=1e-5)


def _finite_grads(ao, *xs):
    gs = torch.autograd.grad(ao.sum(), xs, allow_unused=True)
    for g in gs:
        assert g is None or bool(torch.isfinite(g).all())
    return gs


@pytest.mark.parametrize("tau", [0.0, 0.1])
@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
def test_gradients_finite_in_edge_cases(device, tau, lookup):
    # background pixels and a depth step; samples leaving the screen (big radius); zero depth gap
    pos, nrm, mask, P = step(H=8, W=10, device=device)
    p = pos.clone().requires_grad_(True)
    n = nrm.clone().requires_grad_(True)
    t64 = lambda v: torch.tensor(v, dtype=F64, device=device)
    r = t64(3.0).requires_grad_(True)
    b = t64(0.0).requires_grad_(True)
    pw = t64(1e-6).requires_grad_(True)  # power near 0
    k = torch.cat((torch.zeros(1, 3, dtype=F64), hemisphere_kernel(7, dtype=F64))).to(device)  # k = 0: |p.z − z_s| = 0
    for rc in ("none", "hard", "smooth"):
        ao = ssao(p, n, P, r, b, pw, kernel=k, mask=mask, tau=tau, lookup=lookup, range_check=rc)
        gp, gn, gr, gb, gpw = _finite_grads(ao, p, n, r, b, pw)
        if gp is not None:
            assert bool((gp[:, :, ~mask[0, 0]] == 0).all())  # background pixels get no gradient
        if tau > 0:
            assert gp is not None and gp.abs().sum() > 0
    # ao = 0 exactly: every sample occludes (a kernel pointing into the surface, no bias)
    k_in = t64([[0.0, 0.0, -0.5]] * 4)
    ao = ssao(p, n, P, 0.2, b, t64(0.7).requires_grad_(True), kernel=k_in, mask=mask,
              tau=0.0, lookup=lookup, range_check="none")
    assert bool((ao[mask] == 0).all())
    _finite_grads(ao, p, n, b)
    pw2 = t64(0.7).requires_grad_(True)
    ao = ssao(p, n, P, 0.2, 0.0, pw2, kernel=k_in, mask=mask, lookup=lookup, range_check="none")
    (g,) = torch.autograd.grad(ao.sum(), pw2)
    assert torch.isfinite(g)


def test_gradients_finite_for_degenerate_noise(device):
    pos, nrm, mask, P = wall(H=8, W=8, device=device)
    n = nrm.clone()
    n[:, :, :4] = torch.tensor([1.0, 0.0, 0.0], dtype=F64, device=device).view(1, 3, 1, 1)  # in the noise plane
    n = n.requires_grad_(True)
    nz = noise_tile(0, dtype=F64, device=device)
    nz[0] = 0.0                                           # zero-length rotation vectors
    nz[1] = torch.tensor([1.0, 0.0, 0.0], dtype=F64)      # parallel to the normal above
    p = pos.clone().requires_grad_(True)
    k8 = sphere_kernel(8, dtype=F64, device=device)
    ao = ssao(p, n, P, 0.5, kernel=k8, noise=nz, tau=0.1)
    assert bool(torch.isfinite(ao).all())
    _finite_grads(ao, p, n)
    _, occ_ref = ssao_loop(pos, n.detach(), P, 0.5, kernel=k8, noise=nz,
                           lookup="bilinear", tau=0.1, return_occlusion=True)
    _, occ = ssao(pos, n.detach(), P, 0.5, kernel=k8, noise=nz, tau=0.1,
                  return_occlusion=True)
    torch.testing.assert_close(occ, occ_ref, rtol=0, atol=1e-12)


def test_gradients_reach_position_through_lookup_and_frame(device):
    pos, nrm, mask, P = corner(H=8, W=10, device=device)
    p = pos.clone().requires_grad_(True)
    n = nrm.clone().requires_grad_(True)
    ao = ssao(p, n, P, 0.8, samples=8, tau=0.1, mask=mask)
    gp, gn = torch.autograd.grad(ao.sum(), (p, n))
    assert gp.abs().sum() > 0 and gn.abs().sum() > 0


# ----------------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------------

def test_bad_input():
    pos, nrm, P = wavy(H=4, W=5)
    with pytest.raises(ValueError, match=r"normal: expected shape"):
        ssao(pos, nrm[:, :, :3], P)
    with pytest.raises(TypeError, match=r"normal: expected dtype"):
        ssao(pos, nrm.float(), P)
    with pytest.raises(TypeError, match=r"position: expected a torch.Tensor"):
        ssao(pos.numpy(), nrm, P)
    with pytest.raises(ValueError, match=r"position: expected shape \(B, 3, H, W\)"):
        ssao(pos[0], nrm, P)
    with pytest.raises(ValueError, match=r"proj: expected shape"):
        ssao(pos, nrm, P[:, :3])
    with pytest.raises(ValueError, match=r"proj: expected shape"):
        ssao(pos, nrm, P.expand(3, 4, 4))
    with pytest.raises(TypeError, match=r"proj: expected dtype"):
        ssao(pos, nrm, P.float())
    bad = pos.clone()
    bad[0, 0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match=r"position: expected finite"):
        ssao(bad, nrm, P)
    zn = nrm.clone()
    zn[0, :, 2, 2] = 0
    with pytest.raises(ValueError, match=r"normal: expected non-zero"):
        ssao(pos, zn, P)
    with pytest.raises(ValueError, match=r"samples: expected an int >= 1, got 0"):
        ssao(pos, nrm, P, samples=0)
    with pytest.raises(ValueError, match=r"kernel: expected at least 1"):
        ssao(pos, nrm, P, kernel=torch.zeros(0, 3, dtype=F64))
    with pytest.raises(ValueError, match=r"kernel: expected shape \(S, 3\)"):
        ssao(pos, nrm, P, kernel=torch.zeros(4, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"noise: expected shape \(4, 4, 3\)"):
        ssao(pos, nrm, P, noise=torch.zeros(4, 4, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"radius: expected > 0, got \[-0.5\]"):
        ssao(pos, nrm, P, radius=-0.5)
    with pytest.raises(ValueError, match=r"power: expected >= 0"):
        ssao(pos, nrm, P, power=-1.0)
    with pytest.raises(ValueError, match=r"radius: expected shape \(\) or \(1,\)"):
        ssao(pos, nrm, P, radius=torch.ones(2, dtype=F64))
    with pytest.raises(ValueError, match=r"bias: expected finite"):
        ssao(pos, nrm, P, bias=float("inf"))
    with pytest.raises(ValueError, match=r"range_check: expected one of \['none', 'hard', 'smooth'\], got 'soft'"):
        ssao(pos, nrm, P, range_check="soft")
    with pytest.raises(ValueError, match=r"lookup: expected one of"):
        ssao(pos, nrm, P, lookup="cubic")
    with pytest.raises(ValueError, match=r"kernel_shape: expected one of"):
        ssao(pos, nrm, P, kernel_shape="cone")
    with pytest.raises(ValueError, match=r"tau: expected a finite float >= 0"):
        ssao(pos, nrm, P, tau=-1.0)
    with pytest.raises(TypeError, match=r"mask: expected a bool tensor"):
        ssao(pos, nrm, P, mask=torch.ones(1, 1, 4, 5))
    with pytest.raises(ValueError, match=r"mask: expected shape"):
        ssao(pos, nrm, P, mask=torch.ones(1, 1, 4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"depth: expected shape"):
        ssao(pos, nrm, P, depth=torch.ones(1, 2, 4, 5, dtype=F64))
    with pytest.raises(ValueError, match=r"chunk: expected an int >= 1"):
        ssao(pos, nrm, P, chunk=0)


# ----------------------------------------------------------------------------------------------
# real scenes through the rasterizer
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["bunny", "cornell_box"])
def test_real_scene_matches_loop(name):
    raster = pytest.importorskip("ssao_torch.raster")
    from ssao_torch.scenes import load_scene

    scene = load_scene(name)
    mesh = scene.mesh
    mesh = type(mesh)(mesh.vertices.double(), mesh.faces) if mesh.vertices.dtype != F64 else mesh
    cam = scene.camera(48, 36, views=[0], dtype=F64)
    gb = raster.rasterize(mesh, cam)
    assert 0.2 < gb.mask.double().mean() <= 1.0
    radius = 0.1 * scene.scale
    kw = dict(radius=radius, bias=0.01 * scene.scale, samples=16, seed=0, lookup="nearest", range_check="hard",
              mask=gb.mask)
    ao, occ = ssao(gb.position, gb.normal, gb.camera.proj, return_occlusion=True, **kw)
    ao_ref, occ_ref = ssao_loop(gb, return_occlusion=True, **kw)
    # same occlusion count on every pixel; a float tie (a sample exactly on a texel edge or exactly at
    # the biased depth) could flip one sample: none are expected in float64, allow at most 0.1 %.
    diff = (occ != occ_ref)
    assert diff.double().mean() <= 1e-3
    assert (occ - occ_ref).abs().max() <= 1
    assert occ[gb.mask].mean() > 0.05  # real occlusion happens
    smooth = dict(kw, range_check="smooth")
    torch.testing.assert_close(ssao(gb.position, gb.normal, gb.camera.proj, **smooth),
                               ssao_loop(gb.position, gb.normal, gb.camera.proj, **smooth),
                               rtol=0, atol=1e-3 if diff.any() else 1e-12)


# ----------------------------------------------------------------------------------------------
# torch.compile
# ----------------------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.numerics
def test_compiled_matches_eager(device):
    """Inductor's fused elementwise form and eager's GEMMs round float32 differently, and so do the
    ATEN_CPU_CAPABILITY levels (default/avx2/avx512): measured |compiled − eager| <= 1e-6 and
    |float32 − float64| <= 1.4e-6 on these G-buffers under all three. Both paths are compared with
    the float64 result at 1e-5 (~7x the measured error, ~80 float32 ulps at 1; a wrong formula is
    off by 1e-2 or more) rather than with each other's last bits."""
    kw = dict(radius=0.4, samples=8, tau=0.05)
    cfn = torch.compile(ssao)
    for seed in (0, 1):
        pos, nrm, P = wavy(H=8, W=8, dtype=torch.float32, seed=seed, device=device)
        got, eager = cfn(pos, nrm, P, **kw), ssao(pos, nrm, P, **kw)
        ref = ssao(pos.double(), nrm.double(), P.double(), **kw)
        assert float(ref.min()) < 0.95  # real occlusion: the comparison is not of constants
        torch.testing.assert_close(eager.double(), ref, rtol=0, atol=1e-5)
        torch.testing.assert_close(got.double(), ref, rtol=0, atol=1e-5)
        torch.testing.assert_close(got, eager, rtol=0, atol=1e-5)


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check", ["none", "hard", "smooth"])
@pytest.mark.parametrize("tau", [0.0, 0.1])
def test_analytic_backward_matches_autograd(device, lookup, range_check, tau):
    from ssao_torch.settings import SSAOSettings
    from ssao_torch.ssao import _ssao  # the one implementation, with the backward mode as an argument

    pos, nrm, mask, P = step(H=8, W=10, device=device)
    pos = torch.cat((pos, pos * 1.1))
    nrm, mask, P = torch.cat((nrm, nrm)), torch.cat((mask, mask)), torch.cat((P, P))
    pos = untied(pos, mask)         # no sample on its pixel's plane: the kink's subgradient is CPU-dependent

    def grads(mode):
        p = pos.clone().requires_grad_(True)
        n = nrm.clone().requires_grad_(True)
        r = torch.tensor([0.6, 0.9], dtype=F64, device=device, requires_grad=True)
        b = torch.tensor(0.02, dtype=F64, device=device, requires_grad=True)
        pw = torch.tensor(1.5, dtype=F64, device=device, requires_grad=True)
        k = sphere_kernel(6, seed=2, dtype=F64, device=device).requires_grad_(True)
        s = SSAOSettings(radius=r, bias=b, power=pw, kernel=k, lookup=lookup, range_check=range_check, tau=tau)
        ao = _ssao(s, p, n, P, mask=mask, chunk=4, backward=mode)
        w = torch.linspace(0.5, 1.5, ao.numel(), dtype=F64, device=device).view_as(ao)
        xs = (p, n, r, b, pw, k)
        gs = torch.autograd.grad((ao * w).sum(), xs, allow_unused=True)
        return ao.detach(), [torch.zeros_like(x) if g is None else g for g, x in zip(gs, xs)]

    ao_a, g_a = grads("analytic")
    ao_c, g_c = grads("checkpoint")
    torch.testing.assert_close(ao_a, ao_c, rtol=0, atol=numba_values_atol(pos))  # the kernel's sums vs the torch loop's
    for ga, gc in zip(g_a, g_c):
        torch.testing.assert_close(ga, gc, rtol=1e-9, atol=1e-10)
    if tau > 0:
        assert all(g.abs().sum() > 0 for g in g_a[:3])


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("range_check", ["none", "hard", "smooth"])
@pytest.mark.parametrize("tau", [0.0, 0.1])
@pytest.mark.parametrize("weighted", [False, True])
def test_forward_jacobian_backward_matches_autograd(device, lookup, range_check, tau, weighted):
    """Gradients to the parameters and normals only (the texture, kernel and weights need none):
    the forward keeps per-pixel Jacobians (``_ViewOcclusion``) and the backward is ``g · J``;
    against the checkpoint backward (autograd's own derivative of the recomputed chunks), and the
    forward value is the no-grad forward's bit for bit (both the torch loop's, or both the fused
    Numba kernel's); the checkpoint backward's forward is the torch loop's, equal to the kernel's to
    rounding (:func:`helpers.numba_values_atol`)."""
    from ssao_torch.settings import SSAOSettings
    from ssao_torch.ssao import _ssao

    pos, nrm, mask, P = step(H=8, W=10, device=device)
    pos = torch.cat((pos, pos * 1.1))
    nrm, mask, P = torch.cat((nrm, nrm)), torch.cat((mask, mask)), torch.cat((P, P))
    k = sphere_kernel(7, seed=2, dtype=F64, device=device)
    wts = torch.linspace(0.3, 2.0, 7, dtype=F64, device=device) if weighted else None

    def grads(mode):
        n = nrm.clone().requires_grad_(True)
        r = torch.tensor([0.6, 0.9], dtype=F64, device=device, requires_grad=True)
        b = torch.tensor(0.02, dtype=F64, device=device, requires_grad=True)
        pw = torch.tensor(1.5, dtype=F64, device=device, requires_grad=True)
        s = SSAOSettings(radius=r, bias=b, power=pw, kernel=k, lookup=lookup, range_check=range_check, tau=tau,
                         weights=wts)
        ao = _ssao(s, pos, n, P, mask=mask, chunk=3, backward=mode)
        w = torch.linspace(0.5, 1.5, ao.numel(), dtype=F64, device=device).view_as(ao)
        xs = (n, r, b, pw)
        gs = torch.autograd.grad((ao * w).sum(), xs, allow_unused=True)
        with torch.no_grad():
            ao0 = _ssao(s, pos, nrm, P, mask=mask, chunk=3)
        atol = 0.0 if mode == "analytic" else numba_values_atol(pos)
        torch.testing.assert_close(ao.detach(), ao0, rtol=0, atol=atol)
        return ao.detach(), [torch.zeros_like(x) if g is None else g for g, x in zip(gs, xs)]

    ao_a, g_a = grads("analytic")
    ao_c, g_c = grads("checkpoint")
    torch.testing.assert_close(ao_a, ao_c, rtol=0, atol=numba_values_atol(pos))
    for ga, gc in zip(g_a, g_c):
        torch.testing.assert_close(ga, gc, rtol=1e-9, atol=1e-10)
    if tau > 0:
        assert all(g.abs().sum() > 0 for g in g_a[:3])


def test_forward_jacobian_path_is_taken_only_without_texture_gradients():
    from ssao_torch import _ssao_chunk

    pos, nrm, P = wavy(H=4, W=5)
    calls = []
    orig = _ssao_chunk._ViewOcclusion.apply

    def spy(*a):
        calls.append(1)
        return orig(*a)

    _ssao_chunk._ViewOcclusion.apply = spy
    try:
        r = torch.tensor(0.4, dtype=F64, requires_grad=True)
        ssao(pos, nrm, P, r, samples=4, tau=0.1).sum().backward()
        assert len(calls) == 1 and r.grad is not None
        ssao(pos.clone().requires_grad_(True), nrm, P, r, samples=4, tau=0.1).sum().backward()
        assert len(calls) == 1                          # position (the texture) needs a gradient
    finally:
        _ssao_chunk._ViewOcclusion.apply = orig


@pytest.mark.parametrize("wrt", ["radius", "kernel"])
@pytest.mark.parametrize("position_grad", [False, True])
def test_batched_jacobian_matches_the_loop(position_grad, wrt):
    # torch.autograd.functional.jacobian(vectorize=True) hands the backward legacy-batched gradients: the
    # fused CPU kernels (no data to read) and the in-place accumulations (no batching rule: the loop's +=,
    # the kept per-sample Jacobian's addmm_) step aside for the out-of-place recomputation; the Jacobian
    # equals the row-by-row one
    pos, nrm, P = _grad_inputs(seed=3, device="cpu")
    p = pos.clone().requires_grad_(position_grad)
    k = hemisphere_kernel(4, seed=1, dtype=F64)

    def f(x):
        if wrt == "radius":
            return ssao(p, nrm, P, x, 0.02, 1.0, kernel=k, tau=0.2).flatten()
        return ssao(p, nrm, P, 0.4, 0.02, 1.0, kernel=x, tau=0.2).flatten()
    x0 = torch.tensor(0.4, dtype=F64) if wrt == "radius" else k
    J = torch.autograd.functional.jacobian(f, x0, vectorize=True)
    torch.testing.assert_close(J, torch.autograd.functional.jacobian(f, x0), rtol=1e-10, atol=1e-12)


def test_double_backward(device):
    # the fitter builds Jacobians from two reverse passes (create_graph=True)
    pos, nrm, P = _grad_inputs(seed=5, device=device)
    k = hemisphere_kernel(3, seed=2, dtype=F64, device=device)

    def f(r, b):
        return ssao(pos, nrm, P, r, b, 1.0, kernel=k, tau=0.3, lookup="bilinear", range_check="hard")

    r = torch.tensor(0.41, dtype=F64, device=device, requires_grad=True)
    b = torch.tensor(0.027, dtype=F64, device=device, requires_grad=True)
    assert torch.autograd.gradgradcheck(f, (r, b), eps=1e-6, atol=1e-5)


def test_torch_func_jacrev_matches_autograd(device):
    # inside torch.func transforms value checks on wrapped parameters are skipped and the plain
    # autograd graph is used (no custom Function / checkpoint)
    pos, nrm, P = wavy(H=5, W=6, device=device)
    k = hemisphere_kernel(4, seed=1, dtype=F64, device=device)
    nz = noise_tile(0, dtype=F64, device=device)

    def f(x):
        return ssao(pos, nrm, P, x[0], x[1], x[2], kernel=k, noise=nz, tau=0.2).flatten()

    x = torch.tensor([0.4, 0.02, 1.3], dtype=F64, device=device)
    J = torch.func.jacrev(f)(x)
    J_ref = torch.autograd.functional.jacobian(f, x)
    assert J.shape == (30, 3) and J.abs().sum() > 0
    torch.testing.assert_close(J, J_ref, rtol=1e-10, atol=1e-12)


def test_non_finite_background_values_do_not_leak(device):
    pos, nrm, mask, P = step(H=8, W=10, device=device)
    pos, nrm = pos.clone(), nrm.clone()
    bg = ~mask[0, 0]
    pos[:, :, bg] = float("nan")
    nrm[:, :, bg] = float("inf")
    p = pos.requires_grad_(True)
    n = nrm.requires_grad_(True)
    r = torch.tensor(0.5, dtype=F64, device=device, requires_grad=True)
    pw = torch.tensor(1.2, dtype=F64, device=device, requires_grad=True)
    for lookup in ("nearest", "bilinear"):
        ao = ssao(p, n, P, r, 0.02, pw, samples=8, mask=mask, tau=0.1, lookup=lookup)
        assert bool(torch.isfinite(ao).all()) and bool((ao[~mask] == 1).all())
        gp, gn, gr, gpw = torch.autograd.grad(ao.sum(), (p, n, r, pw))
        for g in (gp, gn, gr, gpw):
            assert bool(torch.isfinite(g).all())
        assert bool((gp[:, :, bg] == 0).all())
    clean = pos.detach().clone()
    clean[:, :, bg] = 0
    torch.testing.assert_close(ssao(pos.detach(), nrm.detach(), P, samples=8, mask=mask),
                               ssao(clean, torch.where(mask, nrm.detach(), 0), P, samples=8, mask=mask),
                               rtol=0, atol=0)


def test_module_float32_matches_function(device):
    pos, nrm, P = wavy(dtype=torch.float32, device=device)
    m = SSAO(radius=0.4, samples=8, seed=3).to(device)
    torch.testing.assert_close(m(pos, nrm, P), ssao(pos, nrm, P, 0.4, samples=8, seed=3), rtol=0, atol=1e-6)


def test_view_result_does_not_depend_on_the_rest_of_the_batch(device):
    # a view with background pixels, batched with a far-away wall: background texels must read the
    # same (per-view) background depth either way (review finding: z_bg was batch-wide)
    pos, nrm, mask, P = step(H=24, W=32, device=device)
    pos2, nrm2, mask2, P2 = wall(H=24, W=32, z=-45.0, device=device)
    assert not bool(mask.all())
    for seed in range(4):
        kw = dict(radius=0.5, samples=64, lookup="bilinear", kernel_shape="sphere", range_check="none",
                  seed=seed, bias=0.0)
        alone = ssao(pos, nrm, P, mask=mask, **kw)
        both = ssao(torch.cat((pos, pos2)), torch.cat((nrm, nrm2)), torch.cat((P, P2)),
                       mask=torch.cat((mask, mask2)), **kw)
        assert torch.equal(alone, both[:1])


@pytest.mark.parametrize("H", [5, 8, 13, 16])
def test_noise_texture_for_gl_rotates_the_same_pixels(H):
    from ssao_torch.kernel import noise_texture_for_gl

    n = noise_tile(3)
    tex = noise_texture_for_gl(n, H)
    for i in range(H):  # row from the top here; GL row from the bottom is H - 1 - i, texel row (H-1-i) % 4
        assert torch.equal(tex[(H - 1 - i) % 4], n[i % 4])
    with pytest.raises(ValueError, match="height"):
        noise_texture_for_gl(n, 0)


# ----------------------------------------------------------------------------------------------
# reliability (issue #9): one projection rule, size guard, half dtypes
# ----------------------------------------------------------------------------------------------

def _bad_projs(P):
    """Matrices that are not finite non-singular OpenGL perspectives, keyed by what is wrong."""
    ortho = torch.eye(4, dtype=P.dtype)
    ortho[2, 2] = -0.1
    near0 = P.clone()
    near0[..., 2, 3] = 0.0  # near = 0: depth collapses, det = 0
    focal0 = P.clone()
    focal0[..., 0, 0] = 0.0
    nan = P.clone()
    nan[..., 1, 1] = float("nan")
    scaled_w = P.clone()
    scaled_w[..., 3, 2] = -2.0  # w = −2z: not the OpenGL convention the rasterizer keys on
    return {"zero": torch.zeros(4, 4, dtype=P.dtype), "identity": torch.eye(4, dtype=P.dtype), "ortho": ortho,
            "near0": near0, "focal0": focal0, "nan": nan, "scaled_w": scaled_w}


@pytest.mark.parametrize("kind", ["zero", "identity", "ortho", "near0", "focal0", "nan", "scaled_w"])
def test_proj_must_be_a_finite_nonsingular_perspective(kind):
    pos, nrm, P = wavy(H=4, W=5)
    bad = _bad_projs(P)[kind]
    with pytest.raises(ValueError, match=r"^proj: expected (finite values|OpenGL perspective|a non-singular)"):
        ssao(pos, nrm, bad)
    with pytest.raises(ValueError, match=r"^proj: expected (finite values|OpenGL perspective|a non-singular)"):
        ssao_loop(pos, nrm, bad, samples=2)
    with pytest.raises(ValueError, match=r"^proj: expected (finite values|OpenGL perspective|a non-singular)"):
        position_from_depth(-pos[:, 2:3], bad)
    with pytest.raises(ValueError, match=r"^proj: "):
        SSAO(samples=4)(pos.float(), nrm.float(), bad.float())
    # one bad matrix in a batch is enough
    batch = torch.cat([P, bad.reshape(1, 4, 4)])
    with pytest.raises(ValueError, match=r"^proj: "):
        ssao(pos.expand(2, 3, 4, 5), nrm.expand(2, 3, 4, 5), batch)


def test_proj_rule_is_the_rasterizers():
    from ssao_torch import Camera, Mesh
    from ssao_torch._checks import check_perspective
    from ssao_torch.raster import rasterize

    pos, nrm, P = wavy(H=4, W=5)
    check_perspective(P)  # a real perspective passes, in float64 and float16
    check_perspective(P.half())
    mesh = Mesh(torch.tensor([[-1.0, -1, 0], [1, -1, 0], [0, 1, 0]], dtype=F64), torch.tensor([[0, 1, 2]]))
    view = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 5, 4, dtype=F64).view
    for kind, bad in _bad_projs(P).items():
        cam = Camera(view=view, proj=bad.reshape(1, 4, 4), width=5, height=4) if kind != "nan" else None
        if cam is None:
            continue  # Camera itself refuses non-finite matrices
        with pytest.raises(ValueError, match=r"^camera\.proj: .*perspective"):
            rasterize(mesh, cam)
        with pytest.raises(ValueError, match=r"^proj: "):
            cam.near_far


def test_size_guard_refuses_before_allocating_and_env_var_overrides(monkeypatch):
    from ssao_torch._checks import MEMORY_LIMIT_ENV, memory_limit

    pos, nrm, P = wavy(H=8, W=8)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "64K")
    with pytest.raises(ValueError, match=r"^position/samples/chunk \(1 view\(s\) of 8 x 8 pixels, 16 samples.*"
                                         r"GiB.*SSAO_TORCH_MAX_BYTES"):
        ssao(pos, nrm, P, samples=16)
    with pytest.raises(ValueError, match="position/samples/chunk"):
        SSAO(samples=16, dtype=F64)(pos, nrm, P)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "64M")
    assert ssao(pos, nrm, P, samples=16).shape == (1, 1, 8, 8)
    # a stride-0 20000 × 20000 G-buffer costs nothing to pass in; the default limit refuses it fast
    monkeypatch.delenv(MEMORY_LIMIT_ENV)
    if memory_limit() > 2 ** 40:
        pytest.skip("this machine has more than 1 TiB: the default limit would accept 20000 x 20000")
    big_p = pos[:, :, :1, :1].expand(1, 3, 20000, 20000)
    big_n = nrm[:, :, :1, :1].expand(1, 3, 20000, 20000)
    import time

    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"^position/samples/chunk \(1 view\(s\) of 20000 x 20000"):
        ssao(big_p, big_n, P)
    with pytest.raises(ValueError, match=r"^depth \(1 view\(s\) of 20000 x 20000"):
        position_from_depth(torch.ones(1, 1, 1, 1, dtype=F64).expand(1, 1, 20000, 20000), P)
    assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_inputs_are_computed_in_float32_with_finite_gradients(device, dtype):
    """Half inputs run the float32 path: computed natively in half, the parameter gradients' sums
    lost their sign (48 × 64, 64 samples in one chunk) or overflowed to NaN (192 × 256), and the
    nearest lookup's index arithmetic left the texture (IndexError at 48 × 64)."""
    pos, nrm, mask, P = room(H=48, W=64, dtype=dtype, device=device)
    r = torch.tensor(0.5, dtype=dtype, device=device, requires_grad=True)
    b = torch.tensor(0.025, dtype=dtype, device=device, requires_grad=True)
    pw = torch.tensor(1.5, dtype=dtype, device=device, requires_grad=True)
    p = pos.clone().requires_grad_()
    kw = dict(samples=64, tau=0.05, range_check="hard", mask=mask, chunk=64)
    ao = ssao(p, nrm, P, radius=r, bias=b, power=pw, **kw)
    assert ao.dtype == dtype and bool(torch.isfinite(ao).all())
    grads = torch.autograd.grad(ao.mean(), (r, b, pw, p))
    for g, like in zip(grads, (r, b, pw, p)):
        assert g.dtype == like.dtype and bool(torch.isfinite(g).all())
    # the same as the float32 computation on the (rounded) half inputs
    f = lambda t: t.detach().float().requires_grad_()
    r32, b32, pw32, p32 = f(r), f(b), f(pw), f(p)
    ref = ssao(p32, nrm.float(), P.float(), radius=r32, bias=b32, power=pw32, **kw)
    assert torch.equal(ao, ref.to(dtype))
    ref_grads = torch.autograd.grad(ref.mean(), (r32, b32, pw32))
    for g, g32 in zip(grads[:3], ref_grads):
        assert abs(float(g) - float(g32)) <= 1e-2 * abs(float(g32)) + 1e-3
    assert float(grads[0]) < 0  # a larger radius occludes more
    # nearest lookup
    ao = ssao(pos, nrm, P, samples=16, lookup="nearest", mask=mask)
    assert ao.dtype == dtype and bool(torch.isfinite(ao).all())
    # the module and position_from_depth follow the same rule
    assert SSAO(samples=8).to(device)(pos, nrm, P, mask=mask).dtype == dtype
    rec = position_from_depth(-pos[:, 2:3], P, mask)
    assert rec.dtype == dtype
    torch.testing.assert_close(rec.float(), pos.float(), rtol=2e-2, atol=2e-2)


def test_position_from_depth_with_a_far_plane_at_infinity_and_other_hostile_projs():
    """Reliability #9 (fuzz): unprojecting NDC z = +1 of an infinite-far perspective divided by
    zero (every output NaN); the 2×2 solve is exact there. A proj whose image axes ignore x/y and
    a kernel with more than MAX_SAMPLES samples are refused."""
    from ssao_torch.kernel import MAX_SAMPLES

    pos, nrm, mask, P = room(H=6, W=8)
    inf_far = P.clone()
    inf_far[0, 2, 2] = -1.0
    inf_far[0, 2, 3] = -2 * 0.1
    rec = position_from_depth(-pos[:, 2:3], inf_far, mask)
    torch.testing.assert_close(rec, pos, rtol=0, atol=1e-12)  # x, y only depend on rows 0, 1 and w
    assert bool(torch.isfinite(ssao(pos, nrm, inf_far, mask=mask, samples=4)).all())
    skew = P.clone()
    skew[0, 0, :2] = torch.tensor([1.0, 2.0])
    skew[0, 1, :2] = torch.tensor([0.5, 1.0])  # rank-1 2×2 block: x_ndc and y_ndc see one direction
    with pytest.raises(ValueError, match=r"^proj: expected a non-singular"):
        position_from_depth(-pos[:, 2:3], skew, mask)
    import time

    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"^samples: expected an int in \[1, 1048576\]"):
        ssao(pos, nrm, P, samples=2 ** 40)
    with pytest.raises(ValueError, match=r"^samples: "):
        SSAO(samples=MAX_SAMPLES + 1)
    with pytest.raises(ValueError, match=r"^kernel: expected at most 1048576 samples"):
        ssao(pos, nrm, P, kernel=torch.zeros(1, 3, dtype=F64).expand(MAX_SAMPLES + 1, 3))
    assert time.perf_counter() - t0 < 1.0
