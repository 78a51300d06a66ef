"""Tests of ssao_torch.shading: fast path vs per-pixel loop, analytic cases, memory bound, gradchecks."""
from __future__ import annotations


import pytest
import torch
import torch.nn.functional as F
from torch.utils._python_dispatch import TorchDispatchMode

from ssao_torch.blur import blur_4tap
from ssao_torch.camera import Camera
from ssao_torch.gbuffer import GBuffer
from ssao_torch.scenes import material_face_colors
from ssao_torch.shading import (BlinnPhongShading, PointLights, attenuation, linear_to_srgb, random_lights,
                                render_shaded_frame, shade, shade_loop, tone_map)

from helpers import DTYPES


def _g(seed):
    return torch.Generator().manual_seed(seed)


def _surface(B=2, H=4, W=5, seed=0, dtype=torch.float64, device=None):
    """Random view-space surface points in front of the camera, normals facing the camera."""
    g = _g(seed)
    pos = torch.rand(B, 3, H, W, generator=g, dtype=dtype) * 2 - 1
    pos[:, 2] = -2.0 - torch.rand(B, H, W, generator=g, dtype=dtype) * 2
    n = torch.randn(B, 3, H, W, generator=g, dtype=dtype)
    n = F.normalize(n, dim=1)
    n = torch.where(((n * pos).sum(1, keepdim=True) > 0), -n, n)  # two-sided: face the camera
    ao = torch.rand(B, 1, H, W, generator=g, dtype=dtype)
    albedo = torch.rand(B, 3, H, W, generator=g, dtype=dtype)
    return pos.to(device), n.to(device), ao.to(device), albedo.to(device)


def _lights(L=5, seed=1, dtype=torch.float64, batch=None, device=None):
    g = _g(seed)
    shape = (L, 3) if batch is None else (batch, L, 3)
    pos = torch.rand(*shape, generator=g, dtype=dtype) * 4 - 2
    pos[..., 2] = pos[..., 2] * 0.5 - 1.5
    col = torch.rand(L, 3, generator=g, dtype=dtype)
    inten = 0.5 + torch.rand(L, generator=g, dtype=dtype) * 2
    rad = 1.5 + torch.rand(L, generator=g, dtype=dtype) * 3
    return PointLights(pos, col, inten, rad).to(device=device)


def _cpu_lights(lights: PointLights) -> PointLights:
    return lights.to(device="cpu")


# --------------------------------------------------------------------------------- vs the loop
@pytest.mark.parametrize("chunk_size", [1, 2, 16])
def test_shade_equals_per_pixel_loop(device, chunk_size):
    pos, n, ao, albedo = _surface(device=device)
    mask = (torch.rand(2, 1, 4, 5, generator=_g(3)) > 0.2).to(device)
    lights = _lights(5, device=device)
    kw = dict(albedo=albedo, mask=mask, ambient=torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64, device=device),
              specular=0.7, shininess=16.0, background=(0.1, 0.0, 0.5))
    fast = shade(pos, n, ao, lights, chunk_size=chunk_size, **kw)
    cpu = {k: v.cpu() if isinstance(v, torch.Tensor) else v for k, v in kw.items()}
    ref = shade_loop(pos.cpu(), n.cpu(), ao.cpu(), _cpu_lights(lights), **cpu)
    torch.testing.assert_close(fast.cpu(), ref, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_shade_equals_per_pixel_loop_in_each_dtype(device, dtype):
    pos, n, ao, albedo = _surface(dtype=dtype, device=device)
    lights = _lights(5, dtype=dtype, device=device)
    kw = dict(albedo=albedo, specular=0.7, shininess=16.0, ao_blur="4tap")
    fast = shade(pos, n, ao, lights, chunk_size=2, **kw)
    assert fast.dtype == dtype and fast.device == pos.device
    ref = shade_loop(pos.cpu(), n.cpu(), ao.cpu(), _cpu_lights(lights), albedo=albedo.cpu(), specular=0.7,
                     shininess=16.0, ao_blur="4tap")
    torch.testing.assert_close(fast.cpu(), ref, **(dict(rtol=1e-10, atol=1e-12) if dtype == torch.float64 else
                                                   dict(rtol=1e-4, atol=1e-5)))


def test_shade_batched_light_positions_and_default_material_equal_loop(device):
    pos, n, ao, _ = _surface(seed=4, device=device)
    lights = _lights(3, seed=5, batch=2, device=device)
    fast = shade(pos, n, ao, lights, default_albedo=(0.9, 0.5, 0.2), ao_blur="4tap")
    ref = shade_loop(pos.cpu(), n.cpu(), ao.cpu(), _cpu_lights(lights), default_albedo=(0.9, 0.5, 0.2), ao_blur="4tap")
    torch.testing.assert_close(fast.cpu(), ref, rtol=1e-10, atol=1e-12)
    # each view uses its own light positions
    one = shade(pos[1:], n[1:], ao[1:], PointLights(lights.position[1], lights.color, lights.intensity,
                                                      lights.radius), default_albedo=(0.9, 0.5, 0.2), ao_blur="4tap")
    torch.testing.assert_close(fast[1:], one, rtol=1e-12, atol=1e-12)


def test_fused_4tap_equals_standalone_blur(device):
    pos, n, ao, albedo = _surface(seed=6, device=device)
    mask = (torch.rand(2, 1, 4, 5, generator=_g(7)) > 0.3).to(device)
    lights = _lights(4, seed=8, device=device)
    fused = shade(pos, n, ao, lights, albedo=albedo, mask=mask, ao_blur="4tap")
    manual = shade(pos, n, blur_4tap(ao, mask), lights, albedo=albedo, mask=mask)
    torch.testing.assert_close(fused, manual, rtol=0, atol=1e-14)


# ------------------------------------------------------------------------------------ analytic
def test_attenuation_properties():
    r = torch.tensor(3.0, dtype=torch.float64)
    d = torch.linspace(0, 5, 101, dtype=torch.float64)
    a = attenuation(d * d, r)
    assert a[0] == 1.0
    assert (a[d >= 3] == 0).all() and (a[d < 3] > 0).all()
    assert (a[1:] <= a[:-1]).all()  # monotone falloff
    assert abs(float(a[20]) - (1 - (1 / 3) ** 4) ** 2 / 2) < 1e-12  # d = 1


def test_ambient_times_ao_only_when_lights_are_out_of_range(device):
    pos, n, ao, albedo = _surface(seed=9, device=device)
    far = PointLights(torch.tensor([[0.0, 0.0, 50.0]], dtype=torch.float64), torch.ones(1, 3, dtype=torch.float64),
                      torch.ones(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64)).to(device=device)
    out = shade(pos, n, ao, far, albedo=albedo, ambient=0.25)
    torch.testing.assert_close(out, 0.25 * albedo * ao, rtol=0, atol=1e-15)


def test_head_on_light_diffuse_and_specular_analytic():
    # Surface at z=-2 facing the camera, light at the eye: n·l = n·h = 1, d = 2.
    pos = torch.tensor([0.0, 0.0, -2.0], dtype=torch.float64).view(1, 3, 1, 1)
    n = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).view(1, 3, 1, 1)
    lights = PointLights(torch.zeros(1, 3, dtype=torch.float64), torch.tensor([[1.0, 0.5, 0.25]], dtype=torch.float64),
                         torch.tensor([2.0], dtype=torch.float64), torch.tensor([4.0], dtype=torch.float64))
    att = (1 - (2 / 4) ** 4) ** 2 / (4 + 1)
    out = shade(pos, n, None, lights, ambient=0.0, specular=0.3, default_albedo=0.5).flatten()
    expect = 2.0 * torch.tensor([1.0, 0.5, 0.25], dtype=torch.float64) * att * (0.5 + 0.3)
    torch.testing.assert_close(out, expect, rtol=1e-12, atol=0)
    # a light behind the surface contributes nothing (n·l < 0)
    behind = PointLights(torch.tensor([[0.0, 0.0, -3.0]], dtype=torch.float64), lights.color, lights.intensity,
                         lights.radius)
    assert (shade(pos, n, None, behind, ambient=0.0) == 0).all()


def test_background_gets_background_colour_and_nan_does_not_leak(device):
    pos, n, ao, albedo = _surface(seed=10, device=device)
    mask = torch.ones(2, 1, 4, 5, dtype=torch.bool, device=device)
    mask[:, :, 0, 0] = False
    pos[:, :, 0, 0] = float("nan")
    n[:, :, 0, 0] = float("nan")
    lights = _lights(3, device=device)
    alb = albedo.clone().requires_grad_()
    out = shade(pos, n, ao, lights, albedo=alb, mask=mask, background=(0.2, 0.3, 0.4))
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out[:, :, 0, 0], torch.tensor([[0.2, 0.3, 0.4]] * 2, dtype=torch.float64, device=device))
    out.sum().backward()
    assert torch.isfinite(alb.grad).all()


# ------------------------------------------------------------------------------- bounded memory
class _MaxTensor(TorchDispatchMode):
    """Records the largest number of elements of any tensor an op produces."""

    def __init__(self):
        super().__init__()
        self.max_numel = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in (out if isinstance(out, (tuple, list)) else (out,)):
            if isinstance(t, torch.Tensor):
                self.max_numel = max(self.max_numel, t.numel())
        return out


def test_128_lights_bounded_memory_and_chunk_invariant():
    H, W = 16, 20
    pos, n, ao, albedo = _surface(B=1, H=H, W=W, seed=11, dtype=torch.float32)
    lights = random_lights(128, [[-2.0, -2.0, -4.0], [2.0, 2.0, -1.0]], seed=3)
    sizes = {}
    outs = {}
    for L in (16, 128):
        sub = lights.slice(0, L)
        with _MaxTensor() as mode:
            outs[L] = shade(pos, n, ao, sub, albedo=albedo, chunk_size=8)
        sizes[L] = mode.max_numel
    # No intermediate grows with the number of lights: the largest is one chunk's (chunk, H*W) block.
    assert sizes[128] == sizes[16] <= 8 * H * W * 3
    full = shade(pos, n, ao, lights, albedo=albedo, chunk_size=128)
    torch.testing.assert_close(outs[128], full, rtol=1e-5, atol=1e-6)
    assert torch.isfinite(full).all() and (full >= 0).all()


def test_128_lights_backward_memory_bounded_by_checkpointing():
    H, W = 8, 10
    pos, n, ao, albedo = _surface(B=1, H=H, W=W, seed=12, dtype=torch.float32)
    base = random_lights(128, [[-2.0, -2.0, -4.0], [2.0, 2.0, -1.0]], seed=4)
    inten = base.intensity.clone().requires_grad_()
    lights = PointLights(base.position, base.color, inten, base.radius)
    with _MaxTensor() as mode:
        shade(pos, n, ao, lights, albedo=albedo, chunk_size=8).sum().backward()
    assert mode.max_numel <= 8 * H * W * 3
    assert torch.isfinite(inten.grad).all() and (inten.grad >= 0).all() and (inten.grad > 0).any()


# --------------------------------------------------------------------------------------- gradchecks
def test_gradcheck_ao_albedo_ambient_and_lights(device):
    pos, n, ao, albedo = _surface(B=1, H=2, W=3, seed=13, device=device)
    L = _lights(3, seed=14, device=device)
    ao, albedo = ao.requires_grad_(), albedo.requires_grad_()
    amb = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64, device=device, requires_grad=True)
    lp, lc, li, lr = (t.clone().requires_grad_() for t in (L.position, L.color, L.intensity, L.radius))

    def fn(ao, albedo, amb, lp, lc, li, lr):
        return shade(pos, n, ao, PointLights(lp, lc, li, lr), albedo=albedo, ambient=amb, specular=0.5,
                     shininess=8.0, ao_blur="4tap", chunk_size=2)

    assert torch.autograd.gradcheck(fn, (ao, albedo, amb, lp, lc, li, lr))


def test_gradcheck_display_transform():
    x = (torch.rand(12, generator=_g(15), dtype=torch.float64) * 3 + 0.01).requires_grad_()
    for method in ("aces", "reinhard"):
        assert torch.autograd.gradcheck(lambda t: linear_to_srgb(tone_map(t, method, 0.7)), (x,))
    z = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    linear_to_srgb(z).sum().backward()
    assert torch.isfinite(z.grad).all()


# -------------------------------------------------------------------------------- display / PNG
def test_tone_map_and_srgb_properties():
    x = torch.linspace(0, 20, 200, dtype=torch.float64)
    for method in ("aces", "reinhard", "clamp"):
        y = tone_map(x, method)
        assert (y >= 0).all() and (y <= 1).all() and (y[1:] >= y[:-1]).all()
    s = linear_to_srgb(torch.linspace(0, 1, 1001, dtype=torch.float64))
    assert s[0] == 0 and abs(float(s[-1]) - 1) < 1e-12 and (s[1:] > s[:-1]).all()
    t = torch.tensor([0.0031308], dtype=torch.float64)
    assert abs(float(linear_to_srgb(t)) - 12.92 * 0.0031308) < 1e-6  # continuous at the knee
    assert abs(float(linear_to_srgb(torch.tensor([0.5]))) - 0.7353569) < 1e-6  # standard value


def _gbuffer_with_camera(H=6, W=8):
    cam = Camera.look_at((0.0, 1.0, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 50.0, W, H, dtype=torch.float64)
    pos, n, ao, albedo = _surface(B=1, H=H, W=W, seed=17)
    mask = torch.ones(1, 1, H, W, dtype=torch.bool)
    mask[..., 0, :] = False
    return GBuffer(position=pos, normal=n, depth=-pos[:, 2:3], mask=mask, face_id=torch.zeros(1, 1, H, W).long(),
                   bary=torch.zeros_like(pos), albedo=albedo, camera=cam), ao


def test_render_shaded_frame_world_lights_and_module():
    gb, ao = _gbuffer_with_camera()
    world = random_lights(16, [[-3.0, -1.0, -3.0], [3.0, 3.0, 3.0]], seed=2, dtype=torch.float64)
    view = world.to_view(gb.camera)
    # to_view is view @ [p; 1]
    manual = (gb.camera.view[0] @ torch.cat([world.position, torch.ones(16, 1, dtype=torch.float64)], 1).T).T[:, :3]
    torch.testing.assert_close(view.position[0], manual, rtol=1e-12, atol=1e-12)
    a = render_shaded_frame(gb, ao, world, lights_space="world", exposure=0.8)
    b = render_shaded_frame(gb, ao, view, exposure=0.8)
    torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    hdr = shade(gb.position, gb.normal, ao, view, albedo=gb.albedo, mask=gb.mask, ao_blur="4tap")
    torch.testing.assert_close(b, linear_to_srgb(tone_map(hdr, "aces", 0.8)))
    assert a.shape == (1, 3, 6, 8) and (a >= 0).all() and (a <= 1).all()
    mod = BlinnPhongShading(exposure=0.8, lights_space="world")
    torch.testing.assert_close(mod(gb, ao, world), a)
    hdr_mod = BlinnPhongShading(lights_space="world", display=False)(gb, ao, world)
    torch.testing.assert_close(hdr_mod, hdr)


def test_random_lights_seeded_and_in_bounds():
    bounds = torch.tensor([[-1.0, 0.0, 2.0], [3.0, 1.0, 5.0]])
    a = random_lights(128, bounds, seed=7)
    b = random_lights(128, bounds, seed=7)
    c = random_lights(128, bounds, seed=8)
    assert len(a) == 128 and torch.equal(a.position, b.position) and torch.equal(a.color, b.color)
    assert not torch.equal(a.position, c.position)
    assert (a.position >= bounds[0]).all() and (a.position <= bounds[1]).all()
    assert (a.color >= 0).all() and (a.color <= 1).all() and (a.color.amax(1) > 0.99).all()  # value 1
    diag = float((bounds[1] - bounds[0]).norm())
    assert (a.radius >= 0.025 * diag - 1e-5).all() and (a.radius <= 0.075 * diag + 1e-5).all()


# -------------------------------------------------------------------------------------- bad inputs
def test_bad_light_arrays_raise_typed_errors():
    p, c, i, r = torch.zeros(4, 3), torch.ones(4, 3), torch.ones(4), torch.ones(4)
    with pytest.raises(ValueError, match="color"):
        PointLights(p, torch.ones(3, 3), i, r)
    with pytest.raises(ValueError, match="intensity"):
        PointLights(p, c, torch.ones(5), r)
    with pytest.raises(ValueError, match="radius"):
        PointLights(p, c, i, torch.ones(3))
    with pytest.raises(ValueError, match="radius"):
        PointLights(p, c, i, torch.tensor([1.0, -1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match="radius"):
        PointLights(p, c, i, torch.zeros(4))
    bad = c.clone()
    bad[1, 2] = float("inf")
    with pytest.raises(ValueError, match="color"):
        PointLights(p, bad, i, r)
    bad[1, 2] = float("nan")
    with pytest.raises(ValueError, match="color"):
        PointLights(p, bad, i, r)
    with pytest.raises(ValueError, match="color"):
        PointLights(p, -c, i, r)
    with pytest.raises(ValueError, match="intensity"):
        PointLights(p, c, -i, r)
    with pytest.raises(ValueError, match="position"):
        PointLights(torch.zeros(4, 2), c, i, r)
    with pytest.raises(TypeError, match="color"):
        PointLights(p, [[1.0] * 3] * 4, i, r)
    with pytest.raises(TypeError, match="dtype"):
        PointLights(p, c.double(), i, r)
    with pytest.raises(ValueError, match="n"):
        random_lights(0, [[0.0] * 3, [1.0] * 3])
    with pytest.raises(ValueError, match="bounds"):
        random_lights(3, [[0.0, 0.0], [1.0, 1.0]])


def test_bad_shading_inputs_raise_typed_errors():
    pos, n, ao, albedo = _surface(dtype=torch.float32)
    lights = _lights(3, dtype=torch.float32)
    with pytest.raises(ValueError, match="normal"):
        shade(pos, n[:, :, :3], ao, lights)
    with pytest.raises(ValueError, match="ao"):
        shade(pos, n, ao[:, :, :3], lights)
    with pytest.raises(TypeError, match="lights"):
        shade(pos, n, ao, "lights")
    with pytest.raises(ValueError, match="ao_blur"):
        shade(pos, n, ao, lights, ao_blur="gauss")
    with pytest.raises(ValueError, match="shininess"):
        shade(pos, n, ao, lights, shininess=0.0)
    with pytest.raises(ValueError, match="specular"):
        shade(pos, n, ao, lights, specular=-1.0)
    with pytest.raises(ValueError, match="chunk_size"):
        shade(pos, n, ao, lights, chunk_size=0)
    with pytest.raises(ValueError, match="ambient"):
        shade(pos, n, ao, lights, ambient=-0.1)
    with pytest.raises(TypeError, match="lights.position"):
        shade(pos, n, ao, _lights(3, dtype=torch.float64))
    bad = ao.clone()
    bad[0, 0, 1, 1] = float("nan")
    with pytest.raises(ValueError, match="ao"):
        shade(pos, n, bad, lights)
    with pytest.raises(ValueError, match="method"):
        tone_map(pos, "filmic")
    with pytest.raises(ValueError, match="exposure"):
        tone_map(pos, "aces", exposure=0.0)
    with pytest.raises(ValueError, match="lights_space"):
        gb, ao64 = _gbuffer_with_camera()
        render_shaded_frame(gb, ao64, _lights(2), lights_space="screen")
    with pytest.raises(ValueError, match="batched"):
        _lights(2, batch=2).to_view(torch.eye(4, dtype=torch.float64))


def test_material_face_colors_from_config_groups():
    fc = material_face_colors(6, (0.2, 0.3, 0.4), [{"faces": [0, 2], "albedo": [1.0, 0.0, 0.0]}, (1, 4, 0.5)])
    expect = torch.tensor([[1, 0, 0], [0.5] * 3, [0.5] * 3, [0.5] * 3, [0.2, 0.3, 0.4], [0.2, 0.3, 0.4]])
    torch.testing.assert_close(fc, expect.float())
    with pytest.raises(ValueError, match="groups"):
        material_face_colors(6, 0.5, [(4, 9, 0.5)])
    with pytest.raises(ValueError, match="albedo"):
        material_face_colors(6, 0.5, [(0, 1, (2.0, 0.0, 0.0))])
    with pytest.raises(ValueError, match="default"):
        material_face_colors(6, float("nan"))


# ------------------------------------------------------------------ reliability (issue #9)
def test_light_count_and_memory_guards_refuse_fast_without_allocating(monkeypatch):
    import time

    from ssao_torch._checks import MEMORY_LIMIT_ENV, memory_limit
    from ssao_torch.shading import MAX_LIGHTS

    box = [[0.0, 0.0, 0.0], [10.0, 5.0, 4.0]]
    monkeypatch.delenv(MEMORY_LIMIT_ENV, raising=False)
    t0 = time.perf_counter()
    with _MaxTensor() as mt:
        with pytest.raises(ValueError, match=r"^n: expected an int in \[1, 16777216\] \(MAX_LIGHTS\), got 100000000"):
            random_lights(100_000_000, box)
    assert time.perf_counter() - t0 < 1.0 and mt.max_numel < 1000
    # within the count limit the memory estimate (~230 B per light) decides, under the env var
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "100K")
    with pytest.raises(ValueError, match=r"^n \(1000 lights\): would need about .*SSAO_TORCH_MAX_BYTES"):
        random_lights(1000, box)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "1M")
    assert len(random_lights(1000, box)) == 1000
    if memory_limit() < MAX_LIGHTS * 240:
        with pytest.raises(ValueError, match=r"^n \("):
            random_lights(MAX_LIGHTS, box)
    # shade: more than MAX_LIGHTS lights are refused before any work (the limit lowered to keep
    # the test's PointLights small; the real one is 2**24)
    import ssao_torch.shading as shading_mod

    assert MAX_LIGHTS == 2 ** 24
    monkeypatch.setattr(shading_mod, "MAX_LIGHTS", 1000)
    pos, n, ao, albedo = _surface(B=1, H=2, W=3)
    many = _lights(1001)
    with _MaxTensor() as mt:
        with pytest.raises(ValueError, match=r"^lights: expected at most 1000 lights"):
            shade(pos, n, ao, many)
    assert mt.max_numel < 1000
    assert shade(pos, n, ao, _lights(1000)).shape == (1, 3, 2, 3)
    monkeypatch.undo()
    monkeypatch.delenv(MEMORY_LIMIT_ENV, raising=False)
    # shade's working memory: refused under a small limit, fine under a larger one
    pos, n, ao, albedo = _surface(B=2, H=16, W=20)
    lights = _lights(8)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "8K")
    with pytest.raises(ValueError, match=r"^position/lights/chunk_size \(2 view\(s\) of 20 x 16 pixels, 8 lights"):
        shade(pos, n, ao, lights)
    with pytest.raises(ValueError, match=r"^position/lights/chunk_size"):
        render_shaded_frame(GBuffer(position=pos, normal=n, depth=-pos[:, 2:3], mask=torch.ones_like(ao, dtype=torch.bool),
                                    face_id=torch.zeros_like(ao, dtype=torch.int64), bary=pos), ao, lights)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "8M")
    assert torch.isfinite(shade(pos, n, ao, lights)).all()
    # a stride-0 20000 x 20000 image under the default limit: refused before reading it
    monkeypatch.delenv(MEMORY_LIMIT_ENV)
    if memory_limit() < 4e8 * 24 * 8:
        big = lambda t: t[:1, :, :1, :1].expand(1, t.shape[1], 20000, 20000)
        t0 = time.perf_counter()
        with pytest.raises(ValueError, match=r"^position/lights/chunk_size \(1 view\(s\) of 20000 x 20000"):
            shade(big(pos), big(n), big(ao), lights)
        assert time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_inputs_are_shaded_in_float32_with_finite_light_gradients(device, dtype):
    """In half precision the ``1e-12`` guards underflow: a pixel at the eye (background, zeroed)
    gave 0/0 in the view direction and NaN light-position gradients (float16)."""
    pos, n, ao, albedo = _surface(B=1, H=6, W=8, seed=3, device=device)
    mask = torch.ones(1, 1, 6, 8, dtype=torch.bool, device=device)
    mask[..., :2, :2] = False
    pos = torch.where(mask, pos, 0.0)
    h = lambda t: t.to(dtype)
    lights = _lights(4, device=device)
    lp = h(lights.position).requires_grad_()
    hl = PointLights(lp, h(lights.color), h(lights.intensity), h(lights.radius))
    a = h(ao).requires_grad_()
    out = shade(h(pos), h(n), a, hl, albedo=h(albedo), mask=mask, ao_blur="4tap")
    assert out.dtype == dtype and bool(torch.isfinite(out).all())
    out.float().sum().backward()
    assert bool(torch.isfinite(lp.grad).all()) and bool(torch.isfinite(a.grad).all()) and lp.grad.abs().sum() > 0
    f = lambda t: t.detach().float()
    ref = shade(f(h(pos)), f(h(n)), f(a), PointLights(f(lp), f(hl.color), f(hl.intensity), f(hl.radius)),
                albedo=f(h(albedo)), mask=mask, ao_blur="4tap")
    assert torch.equal(out, ref.to(dtype))  # exactly the float32 computation, cast back


def test_nan_on_covered_pixels_is_refused(device):
    pos, n, ao, albedo = _surface(B=1, H=3, W=4, device=device)
    lights = _lights(2, device=device)
    for name in ("position", "normal", "ao", "albedo"):
        args = dict(position=pos, normal=n, ao=ao, albedo=albedo)
        bad = args[name].clone()
        bad[0, 0, 1, 1] = float("nan")
        args[name] = bad
        with pytest.raises(ValueError, match=rf"^{name}: expected finite values"):
            shade(args["position"], args["normal"], args["ao"], lights, albedo=args["albedo"])


def test_hostile_shading_arguments_and_background_nan_gradients():
    """Reliability #9 (fuzz): arguments of the wrong type are named; NaN on background pixels of
    ``ao``/``albedo`` reaches no gradient (it used to, as 0 · NaN, through the fused 4-tap)."""
    box = [[0.0, 0.0, 0.0], [10.0, 5.0, 4.0]]
    with pytest.raises(TypeError, match=r"^radius: expected a range"):
        random_lights(2, box, radius=3.0)
    with pytest.raises(ValueError, match=r"^saturation: expected a range within \[0, 1\]"):
        random_lights(2, box, saturation=(1.0, 1e30))
    with pytest.raises(TypeError, match=r"^bounds: "):
        random_lights(2, None)
    with pytest.raises(TypeError, match=r"^margin: "):
        random_lights(2, box, margin="0.1")
    with pytest.raises(TypeError, match=r"^exposure: expected a float"):
        tone_map(torch.ones(1, 3, 2, 2), exposure=[0.5])
    with pytest.raises(ValueError, match=r"^exposure: expected a scalar"):
        tone_map(torch.ones(1, 3, 2, 2), exposure=torch.ones(2))
    pos, n, ao, albedo = _surface(B=1, H=5, W=6, seed=4)
    with pytest.raises(TypeError, match=r"^ambient: "):
        shade(pos, n, ao, _lights(2), ambient=None)
    mask = torch.ones(1, 1, 5, 6, dtype=torch.bool)
    mask[..., 2, 3] = False
    nan = torch.tensor(float("nan"), dtype=pos.dtype)
    a = torch.where(mask, ao, nan).requires_grad_()
    alb = torch.where(mask, albedo, nan).requires_grad_()
    out = shade(pos, n, a, _lights(3), albedo=alb, mask=mask, ao_blur="4tap")
    out.sum().backward()
    assert bool(torch.isfinite(out).all()) and bool(torch.isfinite(a.grad).all()) and bool(torch.isfinite(alb.grad).all())


def test_tone_map_aces_is_finite_for_huge_inputs_and_names_bad_exposure():
    """Fuzz findings: ACES was inf/inf = NaN for inputs ≥ ~1e19 (float32) and a str exposure gave an
    unnamed error. Capping x at 64 (the fit is clamped to 1 from x ≈ 7.24 on) changes no value."""
    x = torch.tensor([0.0, 0.5, 7.0, 7.3, 100.0, 1e30, float("inf")])
    y = tone_map(x, "aces")
    assert torch.isfinite(y).all() and float(y[-3:].min()) == 1.0
    ref = x[:4] * (2.51 * x[:4] + 0.03) / (x[:4] * (2.43 * x[:4] + 0.59) + 0.14)
    assert torch.equal(y[:4], ref.clamp(0, 1))
    assert torch.isfinite(tone_map(torch.full((4,), 6e4, dtype=torch.float16), "aces")).all()
    with pytest.raises(TypeError, match="exposure"):
        tone_map(x, "aces", exposure="0.5")


@pytest.mark.parametrize("kw", [{"background": "red"}, {"background": None}, {"default_albedo": "red"}])
def test_shade_names_bad_colour_arguments(kw):
    pos = torch.zeros(1, 3, 2, 2)
    pos[:, 2] = -2.0
    nrm = torch.zeros(1, 3, 2, 2)
    nrm[:, 2] = 1.0
    lights = PointLights(torch.tensor([[0.0, 0.0, 0.0]]), torch.ones(1, 3), torch.ones(1), torch.tensor([5.0]))
    with pytest.raises(TypeError, match=next(iter(kw))):
        shade(pos, nrm, None, lights, **kw)


def test_half_gradient_saturates_instead_of_inf_with_a_light_on_the_surface():
    """A light exactly on a surface: the float32 derivative is ~1e6, beyond float16's range; the
    half input's gradient saturates at ±65504 (fuzz finding: it was −inf)."""
    from ssao_torch.shading import PointLights, shade
    pos = torch.zeros(1, 3, 4, 4)
    pos[:, 2] = -2
    pos[:, 0] = torch.linspace(-1, 1, 4)[None]
    nrm = torch.zeros(1, 3, 4, 4)
    nrm[:, 2] = 1
    grads = {}
    for dt in (torch.float32, torch.float16):
        p = pos.clone().to(dt).requires_grad_()
        lights = PointLights(position=torch.tensor([[float(pos[0, 0, 1, 1]), 0.0, -2.0]], dtype=dt),
                             color=torch.ones(1, 3, dtype=dt), intensity=torch.ones(1, dtype=dt),
                             radius=torch.full((1,), 5.0, dtype=dt))
        shade(p, nrm.to(dt), None, lights).sum().backward()
        grads[dt] = p.grad
    assert grads[torch.float32].abs().max() > 65504           # the case really is out of float16's range
    g16 = grads[torch.float16]
    assert torch.isfinite(g16).all() and g16.abs().max() == 65504
    # away from the clamp the half gradient is the float32 one rounded
    ok = grads[torch.float32].abs() < 1000
    torch.testing.assert_close(g16[ok].float(), grads[torch.float32][ok], rtol=2e-2, atol=2e-2)


def test_to_compute_saturating_cast():
    from ssao_torch._math import to_compute
    x = torch.ones(3, dtype=torch.float16, requires_grad=True)
    y = to_compute(x, torch.float32)
    assert y.dtype == torch.float32
    (y * torch.tensor([1e6, -1e6, float("nan")])).sum().backward()
    assert x.grad[0] == 65504 and x.grad[1] == -65504 and torch.isnan(x.grad[2])   # NaN is not hidden
    z = torch.ones(2)
    assert to_compute(z, torch.float32) is z and to_compute(None, torch.float32) is None
