"""Tests of ssao_torch.blur: each fast path against its loop, the defining properties, gradchecks."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from ssao_torch.blur import (BilateralBlur, Blur4Tap, BoxBlur4x4, TemporalAccumulation, bilateral_blur,
                             bilateral_blur_loop, blur_4tap, blur_4tap_loop, box_blur_4x4, box_blur_4x4_loop,
                             reproject, temporal_accumulate, temporal_accumulate_loop)
from ssao_torch.camera import Camera
from ssao_torch.conventions import ndc_to_grid, pixel_centers_ndc
from ssao_torch.gbuffer import GBuffer

from helpers import DTYPES, planes_gbuffer, tol


def _rand(*shape, seed=0, dtype=torch.float64, device=None):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype).to(device)


def _rand_mask(B, H, W, seed=1, device=None):
    return _rand(B, 1, H, W, seed=seed, device=device) > 0.3


def _cpu(t):
    return None if t is None else t.cpu()


# ------------------------------------------------------------------------------------------- 4-tap
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("with_mask", [False, True])
def test_4tap_equals_loop(device, dtype, with_mask):
    ao = _rand(2, 1, 5, 7, dtype=dtype, device=device)
    mask = _rand_mask(2, 5, 7, device=device) if with_mask else None
    fast = blur_4tap(ao, mask)
    assert fast.dtype == dtype and fast.device == ao.device
    torch.testing.assert_close(fast.cpu(), blur_4tap_loop(ao.cpu(), _cpu(mask)), **tol(dtype))


def test_4tap_is_one_bilinear_tap_at_half_texel_offset(device):
    # Definition check independent of the loop: a bilinear fetch (clamp-to-edge) at the pixel
    # centre shifted by +1/2 texel right and +1/2 texel down is the 2x2 mean.
    H, W = 6, 5
    ao = _rand(1, 1, H, W, seed=3, device=device)
    ndc = pixel_centers_ndc(H, W, dtype=ao.dtype, device=device)
    ndc = ndc + torch.tensor([1.0 / W, -1.0 / H], dtype=ao.dtype, device=device)  # +1/2 texel in x, 1/2 texel down
    tap = F.grid_sample(ao, ndc_to_grid(ndc)[None], mode="bilinear", padding_mode="border", align_corners=False)
    torch.testing.assert_close(blur_4tap(ao), tap, rtol=0, atol=1e-12)


def test_4tap_mask_keeps_background_and_ignores_it():
    ao = torch.ones(1, 1, 4, 4, dtype=torch.float64)
    ao[..., :, 2:] = 5.0  # background value that must not bleed in
    mask = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    mask[..., :, :2] = True
    out = blur_4tap(ao, mask)
    assert torch.equal(out[..., :, :2], torch.ones(1, 1, 4, 2, dtype=torch.float64))
    assert torch.equal(out[..., :, 2:], ao[..., :, 2:])


# --------------------------------------------------------------------------------------------- box
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("with_mask", [False, True])
@pytest.mark.parametrize("hw", [(7, 9), (3, 2), (1, 1)])
def test_box_equals_glsl_loop(device, dtype, hw, with_mask):
    H, W = hw
    ao = _rand(2, 1, H, W, seed=H * W, dtype=dtype, device=device)
    mask = _rand_mask(2, H, W, device=device) if with_mask else None
    fast = box_blur_4x4(ao, mask)
    assert fast.dtype == dtype and fast.device == ao.device
    torch.testing.assert_close(fast.cpu(), box_blur_4x4_loop(ao.cpu(), _cpu(mask)), **tol(dtype))


def test_box_window_is_learnopengl_offsets():
    # An impulse at (r, c) reaches exactly the outputs whose window (rows i-1..i+2, cols j-2..j+1) holds it:
    # rows r-2..r+1 and cols c-1..c+2, each with weight 1/16 (GL y up = our rows down, half-texel shift).
    H, W, r, c = 9, 10, 4, 5
    ao = torch.zeros(1, 1, H, W, dtype=torch.float64)
    ao[0, 0, r, c] = 1.0
    out = box_blur_4x4(ao)[0, 0]
    expect = torch.zeros(H, W, dtype=torch.float64)
    expect[r - 2:r + 2, c - 1:c + 3] = 1.0 / 16
    torch.testing.assert_close(out, expect, rtol=0, atol=1e-15)


def test_box_clamp_to_edge_preserves_constants_and_mean_of_linear_ramp():
    ao = torch.full((1, 1, 5, 6), 0.37, dtype=torch.float64)
    torch.testing.assert_close(box_blur_4x4(ao), ao, rtol=0, atol=1e-15)
    # Interior of a column ramp: the 4 columns j-2..j+1 average to j - 1/2 (the half-texel shift).
    ramp = torch.arange(12, dtype=torch.float64).expand(1, 1, 8, 12).clone()
    out = box_blur_4x4(ramp)
    torch.testing.assert_close(out[..., 2:-1], ramp[..., 2:-1] - 0.5, rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------- bilateral
def _edge_scene(H=12, W=16, dtype=torch.float64):
    """AO 0.2 on the left half (depth 1), 0.9 on the right half (depth 2), plus mild noise."""
    ao = torch.full((1, 1, H, W), 0.2, dtype=dtype)
    ao[..., W // 2:] = 0.9
    noise = (_rand(1, 1, H, W, seed=7, dtype=dtype) - 0.5) * 0.1
    depth = torch.ones(1, 1, H, W, dtype=dtype)
    depth[..., W // 2:] = 2.0
    return ao + noise, ao, depth


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("with_normal", [False, True])
def test_bilateral_equals_loop(device, dtype, with_normal):
    B, H, W = 2, 6, 7
    ao = _rand(B, 1, H, W, seed=2)
    depth = 1.0 + _rand(B, 1, H, W, seed=3) * 0.2
    depth[0, 0, :2, :3] = 0.0  # background
    normal = F.normalize(_rand(B, 3, H, W, seed=4) - 0.5, dim=1) if with_normal else None
    ao, depth, normal = (None if t is None else t.to(device, dtype) for t in (ao, depth, normal))
    kw = dict(kernel_size=5, sigma_space=1.5, sigma_depth=0.1, sigma_normal=0.5)
    fast = bilateral_blur(ao, depth, normal, **kw)
    assert fast.dtype == dtype and fast.device == ao.device
    torch.testing.assert_close(fast.cpu(), bilateral_blur_loop(ao.cpu(), depth.cpu(), _cpu(normal), **kw),
                               **(dict(rtol=1e-9, atol=1e-9) if dtype == torch.float64 else dict(rtol=1e-5, atol=1e-5)))


def test_bilateral_keeps_depth_edge_that_box_smears(device):
    noisy, clean, depth = (t.to(device) for t in _edge_scene())
    bil = bilateral_blur(noisy, depth, kernel_size=7, sigma_space=2.0, sigma_depth=0.05)
    box = box_blur_4x4(noisy)
    W = noisy.shape[-1]
    cols = slice(W // 2 - 2, W // 2 + 2)  # two columns either side of the edge
    err_bil = (bil - clean)[..., cols].abs().max()
    err_box = (box - clean)[..., cols].abs().max()
    assert err_bil < 0.06  # only the +-0.05 noise, nothing from the other side
    assert err_box > 0.2  # the box mixes 0.2 and 0.9
    # and it still blurs within a surface: the noise drops
    assert (bil - clean)[..., 1:-1, 1:W // 2 - 3].std() < 0.6 * (noisy - clean)[..., 1:-1, 1:W // 2 - 3].std()


def test_bilateral_keeps_normal_edge_at_equal_depth():
    H, W = 8, 10
    ao = torch.full((1, 1, H, W), 0.3, dtype=torch.float64)
    ao[..., W // 2:] = 0.8
    depth = torch.ones(1, 1, H, W, dtype=torch.float64)
    n = torch.zeros(1, 3, H, W, dtype=torch.float64)
    n[:, 2, :, : W // 2] = 1.0
    n[:, 0, :, W // 2:] = 1.0  # a 90-degree crease at equal depth
    out_n = bilateral_blur(ao, depth, n, sigma_normal=0.2)
    out_d = bilateral_blur(ao, depth)  # depth alone cannot see the crease
    assert (out_n - ao).abs().max() < 1e-6
    assert (out_d - ao).abs().max() > 0.1


def test_bilateral_background_untouched_and_not_bleeding():
    ao = torch.full((1, 1, 6, 6), 0.5, dtype=torch.float64)
    depth = torch.ones(1, 1, 6, 6, dtype=torch.float64)
    depth[..., :, 3:] = 0.0
    ao[..., :, 3:] = 7.0
    out = bilateral_blur(ao, depth)
    torch.testing.assert_close(out, ao, rtol=0, atol=1e-12)
    assert torch.isfinite(out).all()


def test_bilateral_module_and_dtype_float32(device):
    noisy, _, depth = (t.to(device) for t in _edge_scene(dtype=torch.float32))
    m = BilateralBlur(kernel_size=5, sigma_space=1.0, sigma_depth=0.1)
    out = m(noisy, depth)
    assert out.dtype == torch.float32 and out.shape == noisy.shape
    torch.testing.assert_close(out, bilateral_blur(noisy, depth, kernel_size=5, sigma_space=1.0, sigma_depth=0.1))
    assert "kernel_size=5" in repr(m)


# ---------------------------------------------------------------------------------------- gradchecks
def test_gradchecks_spatial_blurs():
    ao = _rand(1, 1, 4, 5, seed=11).requires_grad_()
    mask = _rand_mask(1, 4, 5, seed=12)
    depth = 1.0 + _rand(1, 1, 4, 5, seed=13)
    normal = F.normalize(_rand(1, 3, 4, 5, seed=14) - 0.5, dim=1)
    assert torch.autograd.gradcheck(lambda a: blur_4tap(a), (ao,))
    assert torch.autograd.gradcheck(lambda a: blur_4tap(a, mask), (ao,))
    assert torch.autograd.gradcheck(lambda a: box_blur_4x4(a), (ao,))
    assert torch.autograd.gradcheck(lambda a: box_blur_4x4(a, mask), (ao,))
    assert torch.autograd.gradcheck(lambda a: bilateral_blur(a, depth, normal, kernel_size=3), (ao,))
    d = depth.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda dd: bilateral_blur(ao.detach(), dd, kernel_size=3, sigma_depth=0.5), (d,))


# ---------------------------------------------------------------------------------------- temporal
_QUAD = 0.5  # half-size of the occluder quad at z = 2 (the wall is z = 0)


def _planes_gbuffer(camera: Camera, quad_half=_QUAD, device=None) -> GBuffer:
    """Analytic G-buffer: a wall z = 0 (|x|, |y| < 20) and an occluding quad z = 2, |x|, |y| < quad_half."""
    wall, quad = ((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), 20.0), ((0.0, 0.0, 1.0), (0.0, 0.0, 2.0), quad_half)
    return planes_gbuffer(camera, [wall, quad], device=device)


def _cam(eye, H=40, W=48):
    e = torch.tensor(eye, dtype=torch.float64)
    return Camera.look_at(e, e * torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64), (0.0, 1.0, 0.0), 60.0, W, H,
                          dtype=torch.float64)


def _world(gb: GBuffer) -> torch.Tensor:
    inv = torch.linalg.inv(gb.camera.view)[0]
    p = gb.position[0].permute(1, 2, 0)
    return p @ inv[:3, :3].T + inv[:3, 3]  # (H, W, 3)


def _hidden_from(eye, pw: torch.Tensor, half: float) -> torch.Tensor:
    """Is the wall point pw (…, 3) hidden behind the quad (z = 2, half-size ``half``) seen from ``eye``?"""
    e = torch.tensor(eye, dtype=pw.dtype)
    s = (e[2] - 2.0) / (e[2] - pw[..., 2])
    q = e + s[..., None] * (pw - e)
    return (q[..., 0].abs() < half) & (q[..., 1].abs() < half)


def test_reproject_static_is_identity(device):
    gb = _planes_gbuffer(_cam((0.0, 0.0, 6.0)), device=device)
    cam = gb.camera
    ndc, w = reproject(gb.position, cam.view, cam.proj @ cam.view)
    H, W = gb.height, gb.width
    m = gb.mask[0, 0]
    torch.testing.assert_close(ndc[0][m], pixel_centers_ndc(H, W, dtype=ndc.dtype, device=device)[m], rtol=0, atol=1e-9)
    torch.testing.assert_close(w[0][m], gb.depth[0, 0][m], rtol=0, atol=1e-9)


def test_temporal_static_camera_converges_to_mean_over_rotations(device):
    gb = _planes_gbuffer(_cam((0.0, 0.0, 6.0), 20, 24), device=device)
    cam = gb.camera
    frames = [_rand(1, 1, gb.height, gb.width, seed=100 + k, device=device) for k in range(6)]  # 6 noise rotations
    hist, valid = temporal_accumulate(frames[0], None, gb, cam, None)
    assert not valid.any()
    for k, ao in enumerate(frames[1:], start=1):
        hist, valid = temporal_accumulate(ao, hist, gb, cam, gb.depth, alpha=1.0 / (k + 1))
        assert torch.equal(valid, gb.mask)
    mean = torch.stack(frames).mean(0)
    m = gb.mask
    torch.testing.assert_close(hist[m], mean[m], rtol=0, atol=1e-9)

    # A fixed alpha (an EMA) over the repeated cycle settles within alpha-sized ripple of that mean.
    hist = frames[0]
    for rep in range(25):
        for ao in frames:
            hist, _ = temporal_accumulate(ao, hist, gb, cam, gb.depth, alpha=0.05)
    ripple = (torch.stack(frames) - mean).abs().amax(0)
    assert ((hist - mean).abs()[m] <= 0.05 * 6 * ripple[m] + 1e-9).all()
    assert (hist - mean).abs()[m].mean() < 0.1 * (frames[-1] - mean).abs()[m].mean()


def test_temporal_moving_camera_rejects_disocclusion_and_reprojects_history(device):
    eye0, eye1 = (0.0, 0.0, 6.0), (1.9, 0.13, 6.0)
    gb0, gb1 = _planes_gbuffer(_cam(eye0)), _planes_gbuffer(_cam(eye1))
    # History of frame 0 = a smooth function of the world position; frame 1's AO = 0.
    pw0 = _world(gb0)
    f = lambda p: 0.5 + 0.3 * torch.sin(0.7 * p[..., 0]) * torch.cos(0.5 * p[..., 1]) + 0.1 * p[..., 2]
    history = torch.where(gb0.mask, f(pw0)[None, None], 0.0)
    ao1 = torch.zeros(1, 1, gb1.height, gb1.width, dtype=torch.float64)
    alpha = 0.25
    on = lambda t: t.to(device)
    new, valid = temporal_accumulate(on(ao1), on(history), gb1.to(device), gb0.camera.to(device), on(gb0.depth),
                                     alpha=alpha, depth_tolerance=0.05)
    new, valid = new.cpu(), valid.cpu()

    pw1 = _world(gb1)
    on_wall = gb1.mask[0, 0] & (pw1[..., 2].abs() < 1e-9)
    on_quad = gb1.mask[0, 0] & ((pw1[..., 2] - 2.0).abs() < 1e-9)
    px = 2 * 6 * math.tan(math.radians(30)) / gb1.height  # pixel footprint on the wall (world units)
    margin = 1.5 * px
    # Disoccluded: wall points that the quad hid from eye0 (a margin of 1.5 pixel either way).
    surely_hidden = on_wall & _hidden_from(eye0, pw1, _QUAD - 2 * margin / 3)  # the quad is 2/3 of the way
    surely_seen = on_wall & ~_hidden_from(eye0, pw1, _QUAD + 2 * margin / 3)
    # ...and on screen in frame 0 (its half-width at the wall is 6·tan30·aspect).
    half_w, half_h = 6 * math.tan(math.radians(30)) * gb0.width / gb0.height, 6 * math.tan(math.radians(30))
    inside0 = (pw1[..., 0].abs() < half_w - margin) & (pw1[..., 1].abs() < half_h - margin)
    outside0 = (pw1[..., 0].abs() > half_w + margin)
    assert surely_hidden.sum() > 20 and (surely_seen & inside0).sum() > 200 and (outside0 & on_wall).sum() > 50
    v = valid[0, 0]
    assert not v[surely_hidden].any()
    assert v[surely_seen & inside0].all()
    assert not v[outside0 & on_wall].any()
    quad_inner = on_quad & (pw1[..., 0].abs() < _QUAD - margin) & (pw1[..., 1].abs() < _QUAD - margin)
    assert v[quad_inner].all()
    # Reprojected history values: (1 - alpha) f(world) up to bilinear interpolation of f.
    expect = (1 - alpha) * f(pw1)
    good = (surely_seen & inside0) | quad_inner
    assert (new[0, 0][good] - expect[good]).abs().max() < 0.02
    # Rejected pixels restart from the current frame.
    assert torch.equal(new[0, 0][~v], ao1[0, 0][~v])


def test_temporal_equals_loop_nearest(device):
    eye0, eye1 = (0.0, 0.0, 6.0), (1.3, -0.21, 5.7)
    gb0, gb1 = _planes_gbuffer(_cam(eye0, 12, 14)), _planes_gbuffer(_cam(eye1, 12, 14))
    hist = _rand(1, 1, 12, 14, seed=5)
    ao = _rand(1, 1, 12, 14, seed=6)
    on = lambda t: t.to(device)
    fast = temporal_accumulate(on(ao), on(hist), gb1.to(device), on(gb0.camera.proj @ gb0.camera.view), on(gb0.depth),
                               alpha=0.3, history_mode="nearest")
    fast = tuple(t.cpu() for t in fast)
    ref = temporal_accumulate_loop(ao, hist, gb1, gb0.camera, gb0.depth, alpha=0.3, history_mode="nearest")
    assert torch.equal(fast[1], ref[1])
    torch.testing.assert_close(fast[0], ref[0], rtol=0, atol=1e-12)
    assert 0 < int(fast[1].sum()) < int(gb1.mask.sum())  # some accepted, some rejected


@pytest.mark.parametrize("dtype", DTYPES)
def test_temporal_equals_loop_bilinear(device, dtype):
    # the loop's own bilinear read of the history (texel centres, clamped) against grid_sample's
    eye0, eye1 = (0.0, 0.0, 6.0), (1.3, -0.21, 5.7)
    gb0, gb1 = _planes_gbuffer(_cam(eye0, 12, 14)), _planes_gbuffer(_cam(eye1, 12, 14))
    gb0, gb1 = gb0.to(dtype=dtype), gb1.to(dtype=dtype)
    hist = _rand(1, 1, 12, 14, seed=5, dtype=dtype)
    ao = _rand(1, 1, 12, 14, seed=6, dtype=dtype)
    fast = temporal_accumulate(ao.to(device), hist.to(device), gb1.to(device), gb0.camera.to(device),
                               gb0.depth.to(device), alpha=0.3)
    ref = temporal_accumulate_loop(ao, hist, gb1, gb0.camera, gb0.depth, alpha=0.3)
    assert fast[0].dtype == dtype and fast[0].device == ao.to(device).device
    assert torch.equal(fast[1].cpu(), ref[1])
    torch.testing.assert_close(fast[0].cpu(), ref[0], **tol(dtype))
    assert 0 < int(ref[1].sum()) < int(gb1.mask.sum())
    assert not torch.equal(ref[0], temporal_accumulate_loop(ao, hist, gb1, gb0.camera, gb0.depth, alpha=0.3,
                                                            history_mode="nearest")[0])


def test_temporal_gradcheck_and_module():
    gb0, gb1 = _planes_gbuffer(_cam((0.0, 0.0, 6.0), 5, 6)), _planes_gbuffer(_cam((0.4, 0.1, 6.0), 5, 6))
    ao = _rand(1, 1, 5, 6, seed=8).requires_grad_()
    hist = _rand(1, 1, 5, 6, seed=9).requires_grad_()
    fn = lambda a, h: temporal_accumulate(a, h, gb1, gb0.camera, gb0.depth, alpha=0.2)[0]
    assert torch.autograd.gradcheck(fn, (ao, hist))
    mod = TemporalAccumulation(alpha=0.2)
    torch.testing.assert_close(mod(ao, hist, gb1, gb0.camera, gb0.depth)[0], fn(ao, hist))
    assert "alpha=0.2" in repr(mod)


# -------------------------------------------------------------------------------------- bad inputs
def test_bad_inputs_raise_typed_errors():
    ao = torch.rand(1, 1, 4, 4)
    with pytest.raises(ValueError, match="ao"):
        blur_4tap(torch.rand(1, 2, 4, 4))
    with pytest.raises(TypeError, match="ao"):
        box_blur_4x4(ao.numpy())
    with pytest.raises(TypeError, match="ao"):
        box_blur_4x4(torch.ones(1, 1, 4, 4, dtype=torch.int64))
    with pytest.raises(TypeError, match="mask"):
        blur_4tap(ao, torch.ones(1, 1, 4, 4))
    with pytest.raises(ValueError, match="mask"):
        box_blur_4x4(ao, torch.ones(1, 1, 3, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="depth"):
        bilateral_blur(ao, torch.rand(1, 1, 4, 5))
    with pytest.raises(ValueError, match="kernel_size"):
        bilateral_blur(ao, torch.rand(1, 1, 4, 4) + 1, kernel_size=4)
    with pytest.raises(ValueError, match="sigma_depth"):
        bilateral_blur(ao, torch.rand(1, 1, 4, 4) + 1, sigma_depth=-1.0)
    bad_depth = torch.ones(1, 1, 4, 4)
    bad_depth[0, 0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="depth"):
        bilateral_blur(ao, bad_depth, mask=torch.ones(1, 1, 4, 4, dtype=torch.bool))
    with pytest.raises(TypeError, match="dtype"):
        bilateral_blur(ao, torch.ones(1, 1, 4, 4, dtype=torch.float64))
    gb = _planes_gbuffer(_cam((0.0, 0.0, 6.0), 4, 4))
    a64 = ao.double()
    with pytest.raises(ValueError, match="alpha"):
        temporal_accumulate(a64, a64, gb, gb.camera, gb.depth, alpha=1.5)
    with pytest.raises(ValueError, match="depth_tolerance"):
        temporal_accumulate(a64, a64, gb, gb.camera, gb.depth, depth_tolerance=0.0)
    with pytest.raises(ValueError, match="prev_depth"):
        temporal_accumulate(a64, a64, gb, gb.camera, gb.depth[..., :3])
    with pytest.raises(ValueError, match="prev_view_proj"):
        temporal_accumulate(a64, a64, gb, torch.eye(3, dtype=torch.float64), gb.depth)
    with pytest.raises(ValueError, match="history_mode"):
        temporal_accumulate(a64, a64, gb, gb.camera, gb.depth, history_mode="cubic")
    with pytest.raises(TypeError, match="gbuffer"):
        temporal_accumulate(a64, a64, "not a gbuffer", gb.camera, gb.depth)


def test_modules_match_functions():
    ao = _rand(1, 1, 5, 5, seed=21)
    torch.testing.assert_close(Blur4Tap()(ao), blur_4tap(ao))
    torch.testing.assert_close(BoxBlur4x4()(ao), box_blur_4x4(ao))


# ------------------------------------------------------------------------ reliability (issue #9)
def test_background_nan_never_reaches_covered_outputs_or_gradients(device):
    ao = _rand(1, 1, 6, 7, seed=21, device=device).requires_grad_()
    mask = torch.ones(1, 1, 6, 7, dtype=torch.bool, device=device)
    mask[..., 2, 3] = False
    depth = torch.full((1, 1, 6, 7), 2.0, dtype=ao.dtype, device=device)
    for fn in (blur_4tap, box_blur_4x4, lambda a, m: bilateral_blur(a, depth, mask=m)):
        nan_ao = torch.where(mask, ao, torch.tensor(float("nan"), dtype=ao.dtype, device=device))
        out = fn(nan_ao, mask)
        assert bool(torch.isfinite(out[mask]).all()) and bool(torch.isnan(out[~mask]).all())  # kept unchanged
        g, = torch.autograd.grad(out[mask].sum(), ao)
        assert bool(torch.isfinite(g).all())
        # and the covered values are those of any finite background value
        torch.testing.assert_close(out[mask], fn(torch.where(mask, ao, 0.25), mask)[mask], rtol=0, atol=1e-12)


def test_nan_on_covered_pixels_of_bilateral_and_temporal_inputs_is_refused():
    ao = _rand(1, 1, 5, 6, seed=3)
    bad = ao.clone()
    bad[0, 0, 2, 2] = float("nan")
    depth = torch.full_like(ao, 2.0)
    with pytest.raises(ValueError, match=r"^ao: expected finite values"):
        bilateral_blur(bad, depth)
    gb0, gb1 = _planes_gbuffer(_cam((0.0, 0.0, 6.0), 5, 6)), _planes_gbuffer(_cam((0.4, 0.1, 6.0), 5, 6))
    with pytest.raises(ValueError, match=r"^ao: expected finite values"):
        temporal_accumulate(bad, ao, gb1, gb0.camera, gb0.depth)
    with pytest.raises(ValueError, match=r"^history: expected finite values"):
        temporal_accumulate(ao, bad, gb1, gb0.camera, gb0.depth)
    bad_depth = gb0.depth.clone()
    bad_depth[0, 0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match=r"^prev_depth: expected finite values"):
        temporal_accumulate(ao, ao, gb1, gb0.camera, bad_depth)


def test_size_guards_refuse_stride0_giants_fast(monkeypatch):
    import time

    from ssao_torch._checks import MEMORY_LIMIT_ENV, memory_limit

    monkeypatch.delenv(MEMORY_LIMIT_ENV, raising=False)
    if memory_limit() > 2 * 4e8 * 8 * 8:  # 8 float64 temporaries per pixel
        pytest.skip("the default limit of this machine accepts two 20000 x 20000 float64 blurs")
    one = torch.ones(1, 1, 1, 1, dtype=torch.float64)
    big = one.expand(2, 1, 20000, 20000)
    big_mask = torch.ones(1, 1, 1, 1, dtype=torch.bool).expand(2, 1, 20000, 20000)
    t0 = time.perf_counter()
    for fn in (blur_4tap, box_blur_4x4):
        with pytest.raises(ValueError, match=r"^ao \(2 view\(s\) of 20000 x 20000 pixels\).*SSAO_TORCH_MAX_BYTES"):
            fn(big, big_mask)
    with pytest.raises(ValueError, match=r"^ao/kernel_size \(2 view\(s\) of 20000 x 20000 pixels, 7x7 window\)"):
        bilateral_blur(big, big)
    assert time.perf_counter() - t0 < 1.0
    # the bilateral blur's unfolded windows grow with kernel_size², and the env var moves the limit
    ao, depth = _rand(1, 1, 32, 32, seed=1), torch.full((1, 1, 32, 32), 2.0, dtype=torch.float64)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "2M")
    assert bilateral_blur(ao, depth, kernel_size=3).shape == ao.shape
    with pytest.raises(ValueError, match=r"^ao/kernel_size \(1 view\(s\) of 32 x 32 pixels, 15x15 window\)"):
        bilateral_blur(ao, depth, kernel_size=15)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "64M")
    assert bilateral_blur(ao, depth, kernel_size=15).shape == ao.shape


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_inputs_of_bilateral_and_temporal_are_computed_in_float32(device, dtype):
    ao = _rand(1, 1, 6, 8, seed=4, device=device).to(dtype)
    depth = (1.0 + _rand(1, 1, 6, 8, seed=5, device=device)).to(dtype)
    out = bilateral_blur(ao, depth)
    assert out.dtype == dtype
    assert torch.equal(out, bilateral_blur(ao.float(), depth.float()).to(dtype))
    assert blur_4tap(ao).dtype == dtype and box_blur_4x4(ao).dtype == dtype  # plain means: native
    gb0 = _planes_gbuffer(_cam((0.0, 0.0, 6.0), 6, 8), device=device)
    gb1 = _planes_gbuffer(_cam((0.4, 0.1, 6.0), 6, 8), device=device)
    h = lambda g: GBuffer(position=g.position.to(dtype), normal=g.normal.to(dtype), depth=g.depth.to(dtype),
                          mask=g.mask, face_id=g.face_id, bary=g.bary.to(dtype), camera=g.camera.to(dtype=dtype))
    hist = _rand(1, 1, 6, 8, seed=6, device=device).to(dtype).requires_grad_()
    new, valid = temporal_accumulate(ao, hist, h(gb1), h(gb0).camera, h(gb0).depth, alpha=0.25)
    assert new.dtype == dtype and valid.any() and bool(torch.isfinite(new).all())
    g, = torch.autograd.grad(new.float().sum(), hist)
    assert g.dtype == dtype and bool(torch.isfinite(g).all())


def test_empty_images_and_singular_views_raise_typed_errors():
    """Reliability #9 (fuzz): zero-size images and a singular current view name the argument."""
    for fn in (blur_4tap, box_blur_4x4):
        with pytest.raises(ValueError, match=r"^ao: expected B, H, W >= 1"):
            fn(torch.zeros(2, 1, 0, 5))
    gb0, gb1 = _planes_gbuffer(_cam((0.0, 0.0, 6.0), 5, 6)), _planes_gbuffer(_cam((0.4, 0.1, 6.0), 5, 6))
    ao = _rand(1, 1, 5, 6, seed=8)
    with pytest.raises(ValueError, match=r"^view: expected invertible"):
        temporal_accumulate(ao, ao, gb1, gb0.camera, gb0.depth, view=torch.zeros(1, 4, 4, dtype=ao.dtype))
