"""Tests of the ray-marched yardstick (:mod:`ssao_torch.raymarch`) against its per-pixel loop."""
from __future__ import annotations

import pytest
import torch

import ssao_torch as st
from ssao_torch.raymarch import RaymarchSettings, raymarch_ao, raymarch_ao_loop

from helpers import planes_gbuffer, view_camera

F64 = torch.float64


@pytest.fixture(scope="module")
def cornell():
    sc = st.load_scene("cornell_box")
    gb = st.rasterize(sc.mesh, sc.camera(12, 9, views=[0, 1])).to(dtype=F64)
    return gb, 0.1 * float(sc.scale)


@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("tau", [0.0, 0.05])
def test_fast_equals_loop(cornell, lookup, tau):
    gb, d = cornell
    s = RaymarchSettings.scaled(d, rays=12, steps=5, lookup=lookup, tau=tau)
    a = raymarch_ao(gb, s, chunk=5)
    b = raymarch_ao_loop(gb, s)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert bool((a[~gb.mask] == 1).all()) and float(a[gb.mask].min()) < 0.9


def test_thickness_is_monotone_and_flat_wall_is_open():
    """At tau = 0 a larger thickness occludes a superset of points: AO never increases; a wall
    facing the camera (nothing in front of it) is unoccluded."""
    cam = view_camera(10, 12, 60.0)
    corner = planes_gbuffer(cam, [((1.0, 0.0, 1.0), (0.0, 0.0, -3.0)), ((-1.0, 0.0, 1.0), (0.0, 0.0, -3.0))],
                            dtype=F64)
    aos = [raymarch_ao(corner, RaymarchSettings(radius=0.8, thickness=t, bias=0.01, rays=32, steps=8,
                                                lookup="bilinear")) for t in (0.05, 0.2, 1.0)]
    assert bool((aos[1] <= aos[0]).all()) and bool((aos[2] <= aos[1]).all())
    assert float(aos[2].mean()) < float(aos[0].mean())
    wall = planes_gbuffer(cam, [((0.0, 0.0, 1.0), (0.0, 0.0, -3.0))], dtype=F64)
    ao = raymarch_ao(wall, RaymarchSettings(radius=0.5, thickness=0.2, bias=0.01, rays=32, steps=8,
                                            lookup="bilinear"))
    assert float(ao.min()) == 1.0


def test_gradcheck():
    cam = view_camera(4, 5, 60.0)
    gb = planes_gbuffer(cam, [((1.0, 0.0, 1.0), (0.0, 0.0, -3.0)), ((-1.0, 0.0, 1.0), (0.0, 0.0, -3.0))],
                        dtype=F64, jitter=0.05)
    pos = gb.position.clone().requires_grad_(True)
    ts = [torch.tensor(v, dtype=F64, requires_grad=True) for v in (0.7, 0.3, 0.02)]

    def f(p, r, t, b):
        s = RaymarchSettings(radius=r, thickness=t, bias=b, rays=4, steps=3, lookup="bilinear", tau=0.1)
        return raymarch_ao(p, s, gb.normal, cam.proj, mask=gb.mask)
    assert torch.autograd.gradcheck(f, (pos, *ts), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_bad_input(cornell):
    gb, d = cornell
    with pytest.raises(ValueError, match="thickness"):
        RaymarchSettings(thickness=0.0)
    with pytest.raises(ValueError, match="rays"):
        RaymarchSettings(rays=0)
    with pytest.raises(TypeError, match="steps"):
        RaymarchSettings(steps=2.5)
    with pytest.raises(ValueError, match="lookup"):
        RaymarchSettings(lookup="cubic")
    with pytest.raises(TypeError, match="settings"):
        raymarch_ao(gb, {"radius": 1.0})
    with pytest.raises(ValueError, match="radius: expected finite values > 0"):
        raymarch_ao(gb, RaymarchSettings(radius=torch.tensor(-1.0, dtype=F64)))
    with pytest.raises(ValueError, match="position: expected shape"):
        raymarch_ao(gb.depth, RaymarchSettings(), gb.normal, gb.camera.proj)
