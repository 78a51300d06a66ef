"""Tests of GTAO (:mod:`ssao_torch.gtao`): XeGTAO's main pass, its settings and its literal oracle.

The oracle is :func:`gtao_loop` (the HLSL written out per pixel in float64 Python); real
G-buffers come from the repository's rasterizer on bundled scenes at small sizes, analytic ones
from :func:`helpers.planes_gbuffer`.
"""
from __future__ import annotations

import math

import pytest
import torch

import ssao_torch as st
from ssao_torch.gtao import (GTAO, NOISES, PARAM_NAMES, QUALITY_PRESETS, GTAOSettings, gtao, gtao_loop, gtao_noise,
                             hilbert_index)

from helpers import planes_gbuffer, view_camera

F64 = torch.float64


@pytest.fixture(scope="module")
def scene_gbuffers():
    """Real G-buffers (float64): Sponza and the Cornell box at 32×24, one view each, with ``d``."""
    out = {}
    for name in ("sponza", "cornell_box"):
        sc = st.load_scene(name)
        gb = st.rasterize(sc.mesh, sc.camera(32, 24, views=[0]))
        out[name] = (gb.to(dtype=F64), 0.1 * float(sc.scale))
    return out


def corner_gbuffer(H=10, W=12, dtype=F64, jitter=0.0):
    """An inner vertical corner (two walls meeting at x = 0, z = −3) and a floor, background above."""
    planes = [((1.0, 0.0, 1.0), (0.0, 0.0, -3.0)), ((-1.0, 0.0, 1.0), (0.0, 0.0, -3.0)),
              ((0.0, 1.0, 0.0), (0.0, -0.8, 0.0))]
    gb = planes_gbuffer(view_camera(H, W, 60.0), planes, jitter=jitter, dtype=dtype)
    return gb


# ----------------------------------------------------------------------------------------------
# settings
# ----------------------------------------------------------------------------------------------

def test_settings_defaults_and_presets():
    s = GTAOSettings()
    assert (s.radius, s.radius_multiplier, s.falloff_range, s.sample_distribution_power,
            s.thin_occluder_compensation, s.final_value_power) == (0.5, 1.457, 0.615, 2.0, 0.0, 2.2)
    assert (s.slice_count, s.steps_per_slice) == (3, 3)
    for q, (k, t) in QUALITY_PRESETS.items():
        g = GTAOSettings(quality=q)
        assert (g.slice_count, g.steps_per_slice) == (k, t)
    assert QUALITY_PRESETS == {"low": (1, 2), "medium": (2, 2), "high": (3, 3), "ultra": (9, 3)}
    assert s.replace(quality="ultra").slice_count == 9
    assert GTAOSettings(slice_count=5).slice_count == 5
    assert math.isclose(GTAOSettings.scaled(2.0).effective_radius, 2.0 * 1.457)
    d = GTAOSettings(radius=torch.tensor([0.2, 0.3]), tau=0.1).to_dict()
    back = GTAOSettings.from_dict(d)
    assert back.to_dict() == d and d["estimator"] == "gtao"


@pytest.mark.parametrize("field,value,err,match", [
    ("radius", 0.0, ValueError, "radius: expected > 0"),
    ("radius", float("nan"), ValueError, "radius: expected a finite"),
    ("radius_multiplier", -1.0, ValueError, "radius_multiplier"),
    ("falloff_range", 1.5, ValueError, r"falloff_range: expected \[0, 1\]"),
    ("sample_distribution_power", 0.0, ValueError, "sample_distribution_power"),
    ("thin_occluder_compensation", -0.1, ValueError, "thin_occluder_compensation"),
    ("final_value_power", float("inf"), ValueError, "final_value_power"),
    ("final_value_power", "2", TypeError, "final_value_power: expected a float"),
    ("quality", "extreme", ValueError, "quality: expected one of"),
    ("slice_count", 0, ValueError, "slice_count"),
    ("steps_per_slice", 2.0, TypeError, "steps_per_slice"),
    ("noise", "blue", ValueError, "noise"),
    ("noise_index", 64, ValueError, "noise_index"),
    ("lookup", "cubic", ValueError, "lookup"),
    ("tau", -1.0, ValueError, "tau"),
    ("radius", torch.zeros(2, 2), ValueError, "radius: expected a float or a tensor of shape"),
])
def test_settings_validation(field, value, err, match):
    with pytest.raises(err, match=match):
        GTAOSettings(**{field: value})


def test_from_dict_refuses_unknown_keys():
    with pytest.raises(ValueError, match="unknown GTAO setting"):
        GTAOSettings.from_dict({"radius": 1.0, "bias": 0.1})
    with pytest.raises(ValueError, match="estimator"):
        GTAOSettings.from_dict({"estimator": "ssao"})


# ----------------------------------------------------------------------------------------------
# noise
# ----------------------------------------------------------------------------------------------

def test_hilbert_index_is_a_curve():
    """A bijection of the 64×64 grid onto 0..4095 whose consecutive indices are 4-neighbours."""
    pos = {}
    for y in range(64):
        for x in range(64):
            pos[hilbert_index(x, y)] = (x, y)
    assert sorted(pos) == list(range(4096))
    assert all(abs(pos[i][0] - pos[i + 1][0]) + abs(pos[i][1] - pos[i + 1][1]) == 1 for i in range(4095))
    assert sorted(hilbert_index(x, y, 2) for x in range(4) for y in range(4)) == list(range(16))


def test_noise_periods_and_range():
    n = gtao_noise(70, 130, "hilbert")
    assert n.shape == (70, 130, 2) and bool(((n >= 0) & (n < 1)).all())
    assert torch.equal(n[:, :64], n[:, 64:128]) and torch.equal(n[:6], n[64:70])
    t = gtao_noise(9, 9, "tile4")
    assert torch.equal(t[:4, :4], t[4:8, 4:8]) and len(set(t[:4, :4, 0].flatten().tolist())) == 16
    assert not bool(gtao_noise(4, 4, "none").any())
    assert not torch.equal(gtao_noise(8, 8, "hilbert", 1), gtao_noise(8, 8, "hilbert", 0))


# ----------------------------------------------------------------------------------------------
# fast path == literal loop
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
@pytest.mark.parametrize("tau", [0.0, 0.05])
@pytest.mark.parametrize("scene", ["sponza", "cornell_box"])
def test_fast_path_equals_loop_on_real_gbuffers(scene_gbuffers, scene, lookup, tau):
    gb, d = scene_gbuffers[scene]
    s = GTAOSettings.scaled(d, lookup=lookup, tau=tau, thin_occluder_compensation=0.3)
    a, va = gtao(gb, s, return_visibility=True)
    b, vb = gtao_loop(gb, s, return_visibility=True)
    assert a.shape == (1, 1, 24, 32)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    torch.testing.assert_close(va, vb, rtol=0, atol=1e-12)
    assert bool((a[~gb.mask] == 1).all())
    occluded = a[gb.mask]
    assert float(occluded.min()) < 0.9 and float(occluded.max()) <= 1.5   # occludes; overshoot stored <= 1.5


@pytest.mark.parametrize("quality,noise", [("low", "hilbert"), ("medium", "tile4"), ("ultra", "none"),
                                           ("high", "tile4")])
def test_presets_and_noises_equal_loop(scene_gbuffers, quality, noise):
    gb, d = scene_gbuffers["cornell_box"]
    gb = gb[0]
    s = GTAOSettings.scaled(d, quality=quality, noise=noise, falloff_range=0.0 if noise == "none" else 0.615)
    torch.testing.assert_close(gtao(gb, s), gtao_loop(gb, s), rtol=0, atol=1e-12)


def test_float32_close_to_loop(scene_gbuffers):
    gb, d = scene_gbuffers["sponza"]
    s = GTAOSettings.scaled(d, lookup="bilinear")
    a = gtao(gb.to(dtype=torch.float32), s)
    assert a.dtype == torch.float32
    torch.testing.assert_close(a.double(), gtao_loop(gb, s), rtol=0, atol=2e-4)


def test_depth_and_position_forms_agree(scene_gbuffers):
    gb, d = scene_gbuffers["sponza"]
    s = GTAOSettings.scaled(d)
    a = gtao(gb, s)
    b = gtao(gb.depth, s, gb.normal, gb.camera.proj, mask=gb.mask)
    c = gtao(gb.position, s, gb.normal, gb.camera.proj, mask=gb.mask)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    assert torch.equal(a, c)
    assert torch.equal(GTAO(s)(gb), a)
    assert torch.equal(GTAO(s, validate=False)(gb), a)          # the module's switch: same values
    bad = gb.depth.clone()
    bad[:, :, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="depth"):
        GTAO(s)(bad, gb.normal, gb.camera.proj, mask=gb.mask)
    with pytest.raises(TypeError, match="validate: expected a bool"):
        GTAO(s, validate=1)


@pytest.mark.parametrize("chunk", [1, 2])
def test_chunks_equal_forward_and_backward(scene_gbuffers, chunk):
    gb, d = scene_gbuffers["sponza"]
    def run(ch):
        r = torch.tensor(d, dtype=F64, requires_grad=True)
        fr = torch.tensor(0.5, dtype=F64, requires_grad=True)
        nrm = gb.normal.clone().requires_grad_(True)
        s = GTAOSettings(radius=r, falloff_range=fr, lookup="bilinear", tau=0.05)
        ao = gtao(gb.depth, s, nrm, gb.camera.proj, mask=gb.mask, chunk=ch)
        (ao * torch.linspace(0, 1, ao.numel(), dtype=F64).view_as(ao)).sum().backward()
        return ao.detach(), r.grad, fr.grad, nrm.grad
    for x, y in zip(run(chunk), run(None)):
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-12)


def test_row_blocks_equal_one_block(monkeypatch):
    """Tiny chunks (every row its own block) give the same result and gradients as one block."""
    import importlib
    G = importlib.import_module("ssao_torch.gtao")  # ssao_torch.gtao is the function (package export)
    gb = corner_gbuffer(6, 9)
    def run(backward="analytic"):
        r = torch.tensor(0.4, dtype=F64, requires_grad=True)
        ao = G._gtao(GTAOSettings(radius=r, tau=0.02), gb, backward=backward)
        ao.sum().backward()
        return ao.detach(), r.grad
    a = run()
    monkeypatch.setattr(G, "_POINTS_CPU", 1)
    b = run()
    torch.testing.assert_close(a[0], b[0], rtol=0, atol=1e-12)
    torch.testing.assert_close(a[1], b[1], rtol=1e-10, atol=1e-12)
    for budget in (2 ** 40, 0):         # the autograd reference: the whole graph / every chunk checkpointed
        monkeypatch.setattr(G, "_GRAPH_BUDGET", budget)
        c = run("autograd")
        torch.testing.assert_close(a[0], c[0], rtol=0, atol=1e-12)
        torch.testing.assert_close(a[1], c[1], rtol=1e-10, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# gradients
# ----------------------------------------------------------------------------------------------

def _small_inputs(H=6, W=7, seed=0):
    gb = corner_gbuffer(H, W, jitter=0.05)
    return gb.depth.clone(), gb.normal.clone(), gb.camera.proj, gb.mask


def test_gradcheck_settings_and_gbuffer():
    depth, normal, proj, mask = _small_inputs()
    vals = [torch.tensor(v, dtype=F64, requires_grad=True) for v in (0.6, 1.3, 0.5, 1.7, 0.2, 1.8)]
    depth.requires_grad_(True)
    normal.requires_grad_(True)

    def f(dep, nrm, *p):
        s = GTAOSettings(**dict(zip(PARAM_NAMES, p)), lookup="bilinear", tau=0.05, quality="medium")
        return gtao(dep, s, nrm, proj, mask=mask)
    assert torch.autograd.gradcheck(f, (depth, normal, *vals), eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)
    # the settings alone, full Jacobian (also the nearest lookup, without the distribution power)
    assert torch.autograd.gradcheck(lambda *p: f(depth.detach(), normal.detach(), *p), tuple(vals), eps=1e-6,
                                    atol=1e-6, rtol=1e-4)


def test_gradients_match_loop_finite_differences(scene_gbuffers):
    """The fast path's gradient to each setting equals central differences of the literal loop."""
    gb, d = scene_gbuffers["cornell_box"]
    base = dict(radius=d, radius_multiplier=1.3, falloff_range=0.5, sample_distribution_power=1.7,
                thin_occluder_compensation=0.2, final_value_power=1.8)
    w = torch.linspace(0.5, 1.5, 24 * 32, dtype=F64).view(1, 1, 24, 32)
    ts = {k: torch.tensor(v, dtype=F64, requires_grad=True) for k, v in base.items()}
    (gtao(gb, GTAOSettings(**ts, lookup="bilinear", tau=0.05)) * w).sum().backward()
    for k, v in base.items():
        h = 1e-5 * max(1.0, abs(v))
        lo = (gtao_loop(gb, GTAOSettings(**{**base, k: v - h}, lookup="bilinear", tau=0.05)) * w).sum()
        hi = (gtao_loop(gb, GTAOSettings(**{**base, k: v + h}, lookup="bilinear", tau=0.05)) * w).sum()
        fd = float(hi - lo) / (2 * h)
        assert math.isclose(float(ts[k].grad), fd, rel_tol=1e-3, abs_tol=1e-4), (k, float(ts[k].grad), fd)
        assert float(ts[k].grad) != 0.0 or k == "thin_occluder_compensation"


def test_nearest_gradients_reach_every_setting_but_the_distribution_power(scene_gbuffers):
    gb, d = scene_gbuffers["sponza"]
    ts = {k: torch.tensor(v, dtype=F64, requires_grad=True)
          for k, v in zip(PARAM_NAMES, (d, 1.457, 0.615, 2.0, 0.1, 2.2))}
    gtao(gb, GTAOSettings(**ts, tau=0.05)).sum().backward()
    for k, t in ts.items():
        assert torch.isfinite(t.grad)
        assert (float(t.grad) == 0.0) == (k == "sample_distribution_power"), k


@pytest.mark.parametrize("tau", [0.0, 1e-12, 1e-6, 1e-3])
@pytest.mark.parametrize("lookup", ["nearest", "bilinear"])
def test_no_nan_gradients_small_tau_grazing_and_border(tau, lookup):
    """Normals facing the camera exactly (cos n = 1), grazing normals (⊥ the view vector, and ⊥ the
    slice plane), samples far off-screen (huge radius), falloff 0 and power 0: finite gradients."""
    H, W = 6, 8
    cam = view_camera(H, W, 90.0)
    gb = planes_gbuffer(cam, [((0.0, 0.0, 1.0), (0.0, 0.0, -2.0))], dtype=F64)
    depth = gb.depth.clone().requires_grad_(True)
    nrm = gb.normal.clone()
    pos = gb.position
    vv = -pos / pos.norm(dim=1, keepdim=True)
    graze = torch.linalg.cross(vv, torch.tensor([0.0, 1.0, 0.0], dtype=F64).view(1, 3, 1, 1).expand_as(vv), dim=1)
    nrm[:, :, :, :3] = graze[:, :, :, :3] / graze[:, :, :, :3].norm(dim=1, keepdim=True)   # ⊥ view vector
    nrm[:, :, 0, 5] = torch.tensor([0.0, 1.0, 0.0], dtype=F64)                                 # in the image plane
    nrm = nrm.requires_grad_(True)
    for radius, fr, fvp in ((0.3, 0.615, 2.2), (50.0, 0.0, 0.0), (1e-3, 1.0, 5.0)):
        ts = [torch.tensor(v, dtype=F64, requires_grad=True) for v in (radius, fr, fvp)]
        s = GTAOSettings(radius=ts[0], falloff_range=ts[1], final_value_power=ts[2], lookup=lookup, tau=tau,
                         thin_occluder_compensation=torch.tensor(0.3, dtype=F64, requires_grad=True))
        ao = gtao(depth, s, nrm, cam.proj, mask=gb.mask)
        assert bool(torch.isfinite(ao).all())
        g = torch.autograd.grad(ao.sum(), [depth, nrm, *ts], allow_unused=True)
        for x in g:
            assert x is None or bool(torch.isfinite(x).all())


# ----------------------------------------------------------------------------------------------
# properties of the estimator
# ----------------------------------------------------------------------------------------------

def test_corner_is_darker_than_the_open_wall():
    gb = corner_gbuffer(24, 32)
    ao = gtao(gb, GTAOSettings(radius=0.5, quality="ultra"))
    assert bool((ao[~gb.mask] == 1).all())
    row = ao[0, 0, 8]
    mid = row[14:18].mean()
    assert float(mid) < float(row[2:6].mean()) - 0.05 and float(mid) < float(row[-6:-2].mean()) - 0.05


def test_larger_radius_occludes_more_in_a_room():
    gb = planes_gbuffer(view_camera(24, 32), [((0, 0, 1), (0, 0, -4)), ((0, 1, 0), (0, -1, 0)),
                                             ((1, 0, 0), (-1.5, 0, 0)), ((-1, 0, 0), (1.3, 0, 0))], dtype=F64)
    means = [float(gtao(gb, GTAOSettings(radius=r, quality="ultra"))[gb.mask].mean()) for r in (0.05, 0.3, 1.0)]
    assert means[0] > means[1] > means[2]


def test_views_are_independent(scene_gbuffers):
    """A view's result does not depend on the other views of the batch (background depth per view)."""
    gs, _ = scene_gbuffers["sponza"]
    gc, d = scene_gbuffers["cornell_box"]
    both = st.GBuffer.cat([gs, gc])
    s = GTAOSettings.scaled(d)
    out = gtao(both, s)
    torch.testing.assert_close(out[1:], gtao(gc, s), rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# bad input
# ----------------------------------------------------------------------------------------------

def test_bad_input_raises_typed_errors(scene_gbuffers):
    gb, d = scene_gbuffers["sponza"]
    s = GTAOSettings.scaled(d)
    P = gb.camera.proj
    with pytest.raises(TypeError, match="settings: expected a GTAOSettings"):
        gtao(gb, {"radius": 1.0})
    with pytest.raises(TypeError, match="position: expected a GBuffer"):
        gtao([1.0], s)
    with pytest.raises(ValueError, match="position: expected shape"):
        gtao(torch.zeros(1, 2, 4, 4, dtype=F64), s, gb.normal, P)
    with pytest.raises(ValueError, match="normal: expected shape"):
        gtao(gb.depth, s, gb.normal[:, :2], P)
    bad = gb.depth.clone()
    bad[gb.mask] = float("nan")
    with pytest.raises(ValueError, match="depth: expected finite"):
        gtao(bad, s, gb.normal, P, mask=gb.mask)
    neg = gb.depth.clone()
    neg[gb.mask] = -1.0
    with pytest.raises(ValueError, match="depth: expected a positive linear depth"):
        gtao(neg, s, gb.normal, P, mask=gb.mask)
    zn = gb.normal.clone()
    zn[gb.mask.expand_as(zn)] = 0.0
    with pytest.raises(ValueError, match="normal: expected non-zero normals"):
        gtao(gb.depth, s, zn, P, mask=gb.mask)
    ortho = P.clone()
    ortho[:, 3] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=F64)
    with pytest.raises(ValueError, match="proj: expected OpenGL perspective"):
        gtao(gb.depth, s, gb.normal, ortho)
    skew = P.clone()
    skew[:, 0, 1] = 0.1
    with pytest.raises(ValueError, match="proj: expected P01 = P10"):
        gtao(gb.depth, s, gb.normal, skew)
    with pytest.raises(TypeError, match="proj: expected a torch.Tensor"):
        gtao(gb.depth, s, gb.normal, None)
    with pytest.raises(ValueError, match="radius: expected > 0"):
        gtao(gb, s.replace(radius=torch.tensor(-1.0, dtype=F64)))
    with pytest.raises(ValueError, match="falloff_range: expected"):
        gtao(gb, s.replace(falloff_range=torch.tensor([2.0], dtype=F64)))
    with pytest.raises(ValueError, match="radius: expected finite"):
        gtao(gb, s.replace(radius=torch.tensor(float("inf"), dtype=F64)))
    with pytest.raises(ValueError, match="chunk: expected an int >= 1"):
        gtao(gb, s, chunk=0)
    with pytest.raises(TypeError, match="return_visibility"):
        gtao(gb, s, return_visibility=1)
    with pytest.raises(TypeError, match="normal: expected dtype"):
        gtao(gb.depth, s, gb.normal.float(), P)


# ----------------------------------------------------------------------------------------------
# the GLSL port on the real driver (Mesa llvmpipe through EGL; no mock, no skip)
# ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("over", [{}, {"quality": "low", "noise": "tile4"},
                                  {"quality": "medium", "noise": "none", "falloff_range": 0.0,
                                   "thin_occluder_compensation": 0.5, "final_value_power": 1.0, "noise_index": 7}])
def test_glsl_port_equals_gtao_on_the_real_driver(gl_runner, gl_gbuffers, over, record_property):
    from ssao_torch.gtao_glsl import verify_gtao_glsl

    gb, d = gl_gbuffers
    checks, ok = verify_gtao_glsl(gb, GTAOSettings.scaled(d, **over), runner=gl_runner)
    record_property("gtao_glsl", [(c.within, c.exact, c.max_abs) for c in checks])
    assert ok, checks
    assert all(c.within >= 0.999 and c.covered > 100 and c.background_ok for c in checks)


def test_glsl_verify_detects_a_wrong_shader(gl_runner, gl_gbuffers):
    from ssao_torch.gtao_glsl import gtao_fragment_shader, verify_gtao_glsl

    gb, d = gl_gbuffers
    s = GTAOSettings.scaled(d)
    wrong = gtao_fragment_shader(s.replace(radius_multiplier=1.2))
    checks, ok = verify_gtao_glsl(gb, s, runner=gl_runner, source=wrong)
    assert not ok and max(c.max_abs for c in checks) > 1e-2


def test_glsl_refuses_what_it_does_not_implement():
    from ssao_torch.gtao_glsl import gtao_fragment_shader

    with pytest.raises(ValueError, match="lookup"):
        gtao_fragment_shader(GTAOSettings(lookup="bilinear"))
    with pytest.raises(ValueError, match="tau"):
        gtao_fragment_shader(GTAOSettings(tau=0.1))
    with pytest.raises(ValueError, match="radius: expected one value"):
        gtao_fragment_shader(GTAOSettings(radius=torch.tensor([0.1, 0.2])))
    with pytest.raises(TypeError, match="settings"):
        gtao_fragment_shader({"radius": 1.0})


def test_export_gtao_shader_writes_and_refuses_overwrite(tmp_path, gl_runner, gl_gbuffers):
    import json

    from ssao_torch.gtao_glsl import export_gtao_shader, verify_gtao_glsl

    gb, d = gl_gbuffers
    s = GTAOSettings.scaled(d, quality="low")
    paths = export_gtao_shader(s, tmp_path / "ship", provenance={"run": "test"})
    meta = json.loads(paths["settings"].read_text())
    assert meta["settings"]["slice_count"] == 1 and meta["provenance"]["run"] == "test"
    assert set(meta["provenance"]) == {"run", "package_version"} and meta["format"] == "ssao_torch.export"
    assert GTAOSettings.from_dict(meta["settings"]).to_dict() == s.to_dict()
    checks, ok = verify_gtao_glsl(gb, s, runner=gl_runner, source=paths["shader"].read_text())
    assert ok
    with pytest.raises(ValueError, match="out_dir"):
        export_gtao_shader(s, tmp_path / "ship")
    export_gtao_shader(s.replace(quality="high"), tmp_path / "ship", overwrite=True)
