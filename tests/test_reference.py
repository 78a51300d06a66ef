"""Tests of the ray-traced AO reference (ssao_torch.reference, ssao_torch.cache).

Analytic cases: an open plane (AO = 1), a floor point in front of a tall wall (closed form in
c = x/d), the inside of a closed box with d = inf (AO = 0). Plus: the fast Embree path against
the slow per-pixel brute-force loop, the sampler's distribution, the standard-error estimate
(1/sqrt(spp) scaling and calibration over seeds), bit-for-bit reproducibility independent of
threads and chunking, the cache (round trip, tampering, mismatch), the output writer and input
validation. Everything is tiny (a few hundred pixels, <= 4096 rays per pixel).
"""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch

from ssao_torch import Camera, GBuffer, Mesh
from ssao_torch.cache import cached_reference_ao
from ssao_torch.reference import (SAMPLER_VERSION, ReferenceAO, cosine_directions, default_offset, embree_gbuffer,
                                  make_tracer, reference_ao, reference_ao_loop)
from ssao_torch.images import write_reference_outputs

INF = math.inf


# ------------------------------------------------------------------------------------------------
# Geometry helpers
# ------------------------------------------------------------------------------------------------

def quad(c0, c1, c2, c3) -> tuple[np.ndarray, np.ndarray]:
    v = np.array([c0, c1, c2, c3], dtype=np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def make_mesh(*quads, vertex_normals=None) -> Mesh:
    vs, fs, o = [], [], 0
    for v, f in quads:
        vs.append(v)
        fs.append(f + o)
        o += len(v)
    vn = None if vertex_normals is None else torch.as_tensor(vertex_normals, dtype=torch.float32)
    return Mesh(torch.as_tensor(np.concatenate(vs), dtype=torch.float32), torch.as_tensor(np.concatenate(fs)),
                vertex_normals=vn)


def floor_quad(x0, x1, z0, z1, y=0.0):
    return quad((x0, y, z0), (x1, y, z0), (x1, y, z1), (x0, y, z1))


def box_mesh(lo=(-1, -1, -1), hi=(1, 1, 1)) -> Mesh:
    (a, b, c), (A, Bq, C) = lo, hi
    return make_mesh(
        quad((a, b, c), (A, b, c), (A, b, C), (a, b, C)), quad((a, Bq, c), (a, Bq, C), (A, Bq, C), (A, Bq, c)),
        quad((a, b, c), (a, Bq, c), (A, Bq, c), (A, b, c)), quad((a, b, C), (A, b, C), (A, Bq, C), (a, Bq, C)),
        quad((a, b, c), (a, b, C), (a, Bq, C), (a, Bq, c)), quad((A, b, c), (A, Bq, c), (A, Bq, C), (A, b, C)))


def point_gbuffer(mesh: Mesh, points, eye, target=(0.0, 0.0, 0.0)) -> GBuffer:
    """A 1×N G-buffer whose pixels sit exactly on the given world points (face found by search)."""
    V = mesh.vertices.double().numpy()
    F = mesh.faces.numpy()
    pts = np.asarray(points, dtype=np.float64)
    fid = np.empty(len(pts), np.int64)
    bary = np.empty((len(pts), 3))
    for i, p in enumerate(pts):
        for f, tri in enumerate(V[F]):
            e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
            A = np.stack([e1, e2], axis=1)
            uv, *_ = np.linalg.lstsq(A, p - tri[0], rcond=None)
            if np.allclose(A @ uv, p - tri[0], atol=1e-9) and uv.min() >= -1e-12 and uv.sum() <= 1 + 1e-12:
                fid[i], bary[i] = f, (1 - uv.sum(), uv[0], uv[1])
                break
        else:
            raise AssertionError(f"point {p} is on no face")
    n = len(pts)
    cam = Camera.look_at(eye, target, (0.0, 1.0, 0.0) if abs(eye[1] - target[1]) < 1e-9 else (0.0, 0.0, -1.0),
                         60.0, n, 1, dtype=torch.float64)
    view = cam.view[0].numpy()
    pv = pts @ view[:3, :3].T + view[:3, 3]
    pos = torch.from_numpy(pv.T.reshape(1, 3, 1, n))
    face_id = torch.from_numpy(fid).reshape(1, 1, 1, n)
    return GBuffer(position=pos, normal=torch.zeros_like(pos), depth=-pos[:, 2:3], mask=face_id >= 0,
                   face_id=face_id, bary=torch.from_numpy(bary.T.reshape(1, 3, 1, n).copy()), camera=cam)


def wall_scene():
    """Floor y = 0 for x in [-3, 0]; a tall wide wall at x = 0 (y in [0, 5], z in [-5, 5])."""
    return make_mesh(floor_quad(-3.0, 0.0, -5.0, 5.0), quad((0, 0, -5), (0, 0, 5), (0, 5, 5), (0, 5, -5)))


def wall_ao(c: float) -> float:
    """Analytic AO of a floor point at distance x from an (infinite) wall, c = x / d."""
    if c >= 1:
        return 1.0
    return 1.0 - (math.acos(c) - c * math.sqrt(1.0 - c * c)) / math.pi


@pytest.fixture(scope="module")
def small_scene():
    """A floor, a wall and a box on the floor; a 10×8 ray-cast G-buffer of it."""
    mesh = make_mesh(floor_quad(-2, 2, -2, 2), quad((-2, 0, -2), (2, 0, -2), (2, 2, -2), (-2, 2, -2)),
                     *[(v, f) for v, f in _box_quads((-0.5, 0, -0.8), (0.3, 0.6, 0.1))])
    cam = Camera.look_at((1.5, 1.8, 2.5), (0.0, 0.3, -0.5), (0.0, 1.0, 0.0), 60.0, 10, 8)
    return mesh, embree_gbuffer(mesh, cam)


def _box_quads(lo, hi):
    m = box_mesh(lo, hi)
    V, F = m.vertices.double().numpy(), m.faces.numpy()
    return [(V[4 * k:4 * k + 4], np.array([[0, 1, 2], [0, 2, 3]])) for k in range(6)]


# ------------------------------------------------------------------------------------------------
# Analytic cases
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("d", [0.3, 5.0, INF])
@pytest.mark.parametrize("sampler", ["lattice", "random"])
def test_open_plane_is_exactly_one(d, sampler):
    mesh = make_mesh(floor_quad(-10, 10, -10, 10))
    cam = Camera.look_at((0.0, 3.0, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 50.0, 12, 9)
    gb = embree_gbuffer(mesh, cam)
    assert gb.mask.all()
    ao, se = reference_ao(mesh, gb, d, spp=64, sampler=sampler, return_stderr=True)
    assert ao.shape == (1, 1, 9, 12) and se.shape == (1, 1, 9, 12)
    assert bool((ao == 1).all()) and bool((se == 0).all())


@pytest.mark.parametrize("sampler", ["lattice", "random"])
def test_floor_in_front_of_wall_matches_closed_form(sampler):
    mesh = wall_scene()
    d = 1.0
    xs = [0.03, 0.1, 0.25, 0.4, 0.55, 0.7, 0.85, 0.97, 1.2]
    pts = [(-x, 0.0, 0.3 * (i % 3 - 1)) for i, x in enumerate(xs)]
    gb = point_gbuffer(mesh, pts, eye=(-2.0, 1.5, 0.0), target=(-0.5, 0.0, 0.0))
    ao, se = reference_ao(mesh, gb, d, spp=4096, seed=3, sampler=sampler, return_stderr=True)
    ao, se = ao[0, 0, 0].double(), se[0, 0, 0].double()
    want = torch.tensor([wall_ao(x / d) for x in xs], dtype=torch.float64)
    assert ao[-1] == 1.0 and se[-1] == 0.0  # c >= 1: the wall is out of reach
    err = (ao - want).abs()
    assert bool((err[:-1] <= 3 * se[:-1]).all()), (err, se)
    assert bool((se[:-1] > 0).all())
    # the closed form itself: monotone from 0.5 at the wall to 1 at c = 1
    assert abs(wall_ao(0.0) - 0.5) < 1e-12 and wall_ao(1.0) == 1.0


def test_wall_with_unbounded_distance_is_near_half():
    """d = inf: a wall 0.05 from the point covers nearly half the cosine-weighted hemisphere."""
    mesh = wall_scene()
    gb = point_gbuffer(mesh, [(-0.05, 0.0, 0.0)], eye=(-2.0, 1.5, 0.0), target=(-0.5, 0.0, 0.0))
    ao, se = reference_ao(mesh, gb, INF, spp=2048, return_stderr=True)
    # the finite wall (5 high, 10 wide) misses a sliver near the horizon: AO slightly above 0.5
    assert 0.5 <= ao.item() <= 0.53 and se.item() > 0


@pytest.mark.parametrize("spp,sampler", [(16, "lattice"), (64, "lattice"), (64, "random")])
def test_closed_box_unbounded_is_zero(spp, sampler):
    mesh = box_mesh()
    cam = Camera.look_at((0.3, -0.2, 0.5), (-1.0, -1.0, -1.0), (0.0, 1.0, 0.0), 90.0, 10, 8)
    gb = embree_gbuffer(mesh, cam)
    assert gb.mask.all()
    ao, se = reference_ao(mesh, gb, INF, spp=spp, sampler=sampler, return_stderr=True)
    assert bool((ao == 0).all()) and bool((se == 0).all())
    # and with a finite d shorter than any wall distance of the far corner, AO > 0 there
    ao_d = reference_ao(mesh, gb, 0.5, spp=spp)
    assert bool((ao_d > 0).any())


# ------------------------------------------------------------------------------------------------
# Fast path vs slow loop; sampler
# ------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("sampler", ["lattice", "random"])
@pytest.mark.parametrize("d", [0.8, INF])
def test_fast_path_matches_bruteforce_loop(small_scene, sampler, d):
    mesh, gb = small_scene
    spp = 32
    fast, se_f = reference_ao(mesh, gb, d, spp=spp, seed=5, sampler=sampler, return_stderr=True)
    slow, se_s = reference_ao_loop(mesh, gb, d, spp=spp, seed=5, sampler=sampler, return_stderr=True)
    diff = (fast - slow).abs()
    # identical rays up to float32 rounding: at most one grazing ray per pixel may flip
    assert float(diff.max()) <= 1.0 / spp + 1e-6
    assert int((diff > 0).sum()) <= 1
    assert bool(((fast > 0) & (fast < 1)).any())  # the scene is not trivial
    assert bool((fast[~gb.mask] == 1).all()) and bool((se_f[~gb.mask] == 0).all())


def test_fast_directions_equal_definition(small_scene):
    """The fast path's float32 planar directions equal the sampler's direct float64 formula."""
    mesh, gb = small_scene
    tracer = make_tracer(mesh)
    spp, seed = 16, 7
    for sampler in ("lattice", "random"):
        rays = tracer.pixel_rays(gb, spp, seed, sampler=sampler, offset=0.0)  # origins = the points p
        keys, p, nh = rays.keys, rays.points, rays.normals
        org, dirs = rays.chunk(0, len(keys))
        want = cosine_directions(torch.from_numpy(nh), spp, seed, sampler=sampler, keys=keys).numpy()
        np.testing.assert_allclose(dirs.reshape(len(keys), spp, 3), want, atol=2e-6)
        np.testing.assert_array_equal(org.reshape(len(keys), spp, 3), np.repeat(p.astype(np.float32)[:, None], spp, 1))


def test_loop_oracle_has_the_fast_paths_signature():
    import inspect

    import ssao_torch.reference as R

    assert inspect.signature(reference_ao_loop).parameters.keys() == inspect.signature(reference_ao).parameters.keys()
    assert "reference_ao_loop" not in R.__all__


def test_loop_oracle_checks_and_stats_like_the_fast_path(small_scene):
    mesh, gb = small_scene
    st = {}
    reference_ao_loop(mesh, gb, 0.5, spp=4, stats=st, num_threads=3, chunk_rays=7, progress=True)
    assert st["rays"] == int(gb.mask.sum()) * 4 and st["threads"] == 1 and st["cache"] == "off"
    for kw, err in ((dict(num_threads=0), ValueError), (dict(chunk_rays=1.5), TypeError), (dict(spp=1), ValueError)):
        with pytest.raises(err, match=next(iter(kw))):
            reference_ao_loop(mesh, gb, 0.5, **{"spp": 4, **kw})


def test_tracer_seam_is_what_reference_ao_runs(small_scene):
    """make_tracer: trace_pixels == reference_ao; pixel_rays + count_occluded give its counts;
    occluded() is the bare query on the same rays."""
    mesh, gb = small_scene
    tracer = make_tracer(mesh)
    assert "faces" in repr(tracer) and tracer.mesh is mesh
    spp, d = 16, 0.8
    want, se = reference_ao(mesh, gb, d, spp=spp, seed=3, return_stderr=True)
    st = {}
    got = tracer.trace_pixels(gb, d, spp, 3, return_stderr=True, stats=st)
    assert torch.equal(got[0], want) and torch.equal(got[1], se) and st["cache"] == "off"
    exact = tracer.trace_pixels(gb, d, spp, 3, dtype=torch.float64)
    assert exact.dtype == torch.float64 and torch.equal(exact.float(), want)
    rays = tracer.pixel_rays(gb, spp, 3)
    assert len(rays) == int(gb.mask.sum()) and rays.shape == tuple(gb.mask.shape) and rays.spp == spp
    st = {}
    counts = tracer.count_occluded(rays, d, num_threads=1, chunk_rays=40, stats=st)
    assert st["rays"] == len(rays) * spp and st["threads"] == 1
    flat = torch.ones(gb.mask.numel(), dtype=torch.float64)
    flat[torch.from_numpy(rays.keys.astype(np.int64))] = 1.0 - torch.from_numpy(counts).double() / spp
    assert torch.equal(flat.view_as(want).float(), want)
    o, dr = rays.chunk(0, len(rays))
    occ = tracer.occluded(o, dr, d).reshape(len(rays), spp)
    assert np.array_equal(occ.sum(1), counts)
    assert o.shape == dr.shape == (len(rays) * spp, 3) and o.dtype == dr.dtype == np.float32
    np.testing.assert_array_equal(o.reshape(len(rays), spp, 3)[:, 0], rays.origins)
    lo, hi = 3, 7
    o2, d2 = rays.chunk(lo, hi)
    np.testing.assert_array_equal(d2, dr[lo * spp:hi * spp])
    assert tracer.occluded(np.zeros((0, 3)), np.zeros((0, 3))).shape == (0,)
    with pytest.raises(TypeError, match="^mesh: expected a ssao_torch.Mesh"):
        make_tracer("mesh")
    with pytest.raises(ValueError, match="^hi: expected <="):
        rays.chunk(0, len(rays) + 1)
    with pytest.raises(ValueError, match="^directions: expected shape"):
        tracer.occluded(o, dr[:-1])
    with pytest.raises(ValueError, match="^max_distance"):
        tracer.occluded(o, dr, -1.0)
    with pytest.raises(TypeError, match="^rays: expected PixelRays"):
        tracer.count_occluded(o, d)
    with pytest.raises(TypeError, match="^dtype"):
        tracer.trace_pixels(gb, d, spp, dtype=torch.int64)


def test_gbuffer_cache_entry_with_a_stale_fingerprint_still_matches_its_mesh(tmp_path):
    """The fit data set's G-buffer cache recomputes mesh_fingerprint on load (an entry written by
    older code may carry a fingerprint of another definition): reference_ao accepts the buffer."""
    from dataclasses import fields

    from ssao_torch.fit.dataset import gbuffer_cached

    mesh = box_mesh()
    cam = Camera.look_at((0.3, -0.2, 0.5), (-1.0, -1.0, -1.0), (0.0, 1.0, 0.0), 90.0, 6, 5)
    g = gbuffer_cached(mesh, cam, tmp_path)
    (path,) = tmp_path.glob("*.pt")
    blob = torch.load(path, weights_only=True)
    blob["fields"]["mesh_fingerprint"] = "V=1,F=1,0000000000000000"  # as if older code wrote it
    torch.save(blob, path)
    g2 = gbuffer_cached(mesh, cam, tmp_path)
    assert g2.mesh_fingerprint == g.mesh_fingerprint
    assert all(torch.equal(getattr(g, f.name), getattr(g2, f.name)) for f in fields(g)
               if isinstance(getattr(g, f.name), torch.Tensor))
    assert torch.equal(reference_ao(mesh, g2, 1.0, spp=4), reference_ao(mesh, g, 1.0, spp=4))


@pytest.mark.parametrize("sampler", ["lattice", "random"])
def test_directions_are_cosine_weighted(sampler):
    n = torch.nn.functional.normalize(torch.tensor([[0.0, 0.0, 1.0], [0.3, -0.8, 0.2], [0.0, 0.0, -1.0]]), dim=1)
    d = cosine_directions(n, 4096, seed=1, sampler=sampler).numpy()
    nn_ = n.double().numpy()
    np.testing.assert_allclose(np.linalg.norm(d, axis=2), 1.0, atol=1e-12)
    cos = np.einsum("nsc,nc->ns", d, nn_)
    assert cos.min() >= 0
    tol = 0.02 if sampler == "random" else 0.002
    np.testing.assert_allclose(cos.mean(1), 2 / 3, atol=tol)  # E[cos θ] = 2/3
    np.testing.assert_allclose((cos ** 2).mean(1), 1 / 2, atol=tol)  # E[cos² θ] = 1/2
    # the projection on the tangent plane is uniform on the disk: zero mean
    tang = d - cos[..., None] * nn_[:, None]
    np.testing.assert_allclose(tang.mean(1), 0.0, atol=3 * tol)


def test_lattice_is_stratified_in_cos2():
    """Sample j has 1 − cos²θ = u_j in [j/spp, (j+1)/spp): one per stratum."""
    d = cosine_directions(torch.tensor([[0.0, 1.0, 0.0]]), 64, seed=9).numpy()[0]
    u = 1.0 - d[:, 1] ** 2
    assert np.array_equal(np.floor(u * 64 + 1e-9).astype(int), np.arange(64))


# ------------------------------------------------------------------------------------------------
# Standard error
# ------------------------------------------------------------------------------------------------

def test_stderr_scales_like_inverse_sqrt_spp():
    mesh = wall_scene()
    gb = point_gbuffer(mesh, [(-0.3, 0.0, 0.0), (-0.6, 0.0, 0.2)], eye=(-2.0, 1.5, 0.0), target=(-0.5, 0.0, 0.0))
    se = [reference_ao(mesh, gb, 1.0, spp=s, return_stderr=True)[1][0, 0, 0] for s in (256, 1024, 4096)]
    for a, b in zip(se, se[1:]):
        np.testing.assert_allclose((a / b).numpy(), 2.0, rtol=0.05)


def test_stderr_is_calibrated_for_random_and_conservative_for_lattice():
    mesh = wall_scene()
    xs = [0.15, 0.35, 0.55, 0.75]
    gb = point_gbuffer(mesh, [(-x, 0.0, 0.0) for x in xs], eye=(-2.0, 1.5, 0.0), target=(-0.5, 0.0, 0.0))
    want = torch.tensor([wall_ao(x) for x in xs], dtype=torch.float64)
    seeds = range(40)
    ratio = {}
    for sampler in ("random", "lattice"):
        err2, se2 = [], []
        for s in seeds:
            ao, se = reference_ao(mesh, gb, 1.0, spp=64, seed=s, sampler=sampler, return_stderr=True)
            err2.append(((ao[0, 0, 0] - want) ** 2).numpy())
            se2.append((se[0, 0, 0] ** 2).numpy())
        ratio[sampler] = float(np.mean(err2) / np.mean(se2))  # true MSE / estimated variance
    # iid: the estimate is calibrated, ratio ≈ 1 (160 samples: ±0.22 at 2σ)
    assert 0.7 < ratio["random"] < 1.35, ratio
    # stratified lattice: the estimate over-states the error
    assert ratio["lattice"] < 0.5, ratio


# ------------------------------------------------------------------------------------------------
# Reproducibility, batching, options
# ------------------------------------------------------------------------------------------------

def test_seed_reproduces_bit_for_bit_across_threads_and_chunks(small_scene):
    mesh, gb = small_scene
    a = reference_ao(mesh, gb, 0.5, spp=32, seed=11, num_threads=1)
    b = reference_ao(mesh, gb, 0.5, spp=32, seed=11, num_threads=2, chunk_rays=64)
    c = reference_ao(mesh, gb, 0.5, spp=32, seed=11, num_threads=2, chunk_rays=100_000)
    assert torch.equal(a, b) and torch.equal(a, c)
    other = reference_ao(mesh, gb, 0.5, spp=32, seed=12)
    assert not torch.equal(a, other)


def test_batch_of_views(small_scene):
    mesh, gb = small_scene
    gb2 = GBuffer.cat([gb, gb])
    ao = reference_ao(mesh, gb2, 0.5, spp=32, seed=2)
    ao0 = reference_ao(mesh, gb, 0.5, spp=32, seed=2)
    assert ao.shape == (2, 1, 8, 10)
    assert torch.equal(ao[:1], ao0)  # view 0 keys are the same
    assert not torch.equal(ao[0], ao[1])  # view 1 gets its own shifts ...
    assert float((ao[0] - ao[1]).abs().mean()) < 0.1  # ... of the same image


def test_dtype_and_camera_argument(small_scene):
    mesh, gb = small_scene
    g64 = GBuffer(**{k: getattr(gb, k) for k in ("position", "normal", "depth", "mask", "face_id")},
                  bary=gb.bary.double(), camera=None)
    ao = reference_ao(mesh, g64, 0.5, spp=16, camera=gb.camera)
    assert ao.dtype == torch.float64
    assert torch.equal(ao.float(), reference_ao(mesh, gb, 0.5, spp=16))
    with pytest.raises(ValueError, match="camera"):
        reference_ao(mesh, g64, 0.5, spp=16)


def test_normal_options_agree_on_flat_geometry():
    mesh0 = make_mesh(floor_quad(-1, 1, -1, 1), quad((-1, 0, -1), (1, 0, -1), (1, 1, -1), (-1, 1, -1)))
    vn = np.concatenate([np.tile([0.0, -1.0, 0.0], (4, 1)), np.tile([0.0, 0.0, 1.0], (4, 1))])  # floor's flipped
    mesh = Mesh(mesh0.vertices, mesh0.faces, vertex_normals=torch.tensor(vn, dtype=torch.float32))
    cam = Camera.look_at((0.5, 1.0, 1.5), (0.0, 0.2, -0.8), (0.0, 1.0, 0.0), 60.0, 8, 6)
    gb = embree_gbuffer(mesh, cam)
    g = reference_ao(mesh, gb, 0.7, spp=32)
    s = reference_ao(mesh, gb, 0.7, spp=32, normals="shading")
    n = reference_ao(mesh, gb, 0.7, spp=32, normals="gbuffer")
    assert torch.allclose(g, s, atol=1.0 / 32 + 1e-6) and torch.allclose(g, n, atol=1.0 / 32 + 1e-6)
    assert bool((g < 1).any())
    with pytest.raises(ValueError, match="vertex_normals"):
        reference_ao(mesh0, gb, 0.7, spp=8, normals="shading")


def test_tilted_shading_normal_self_occludes():
    """A shading normal tilted 60° from a plane's normal sends rays below the plane: occluded."""
    v, f = floor_quad(-5, 5, -5, 5)
    tilt = np.array([math.sin(math.radians(60)), math.cos(math.radians(60)), 0.0])
    mesh = make_mesh((v, f), vertex_normals=np.tile(tilt, (4, 1)))
    gb = point_gbuffer(mesh, [(0.0, 0.0, 0.0)], eye=(0.0, 2.0, 1.0), target=(0.0, 0.0, 0.0))
    g = reference_ao(mesh, gb, INF, spp=256).item()
    s = reference_ao(mesh, gb, INF, spp=256, normals="shading").item()
    assert g == 1.0 and 0.05 < s < 0.95


def test_module_wraps_function(small_scene):
    mesh, gb = small_scene
    mod = ReferenceAO(0.5, spp=16, seed=4, return_stderr=True)
    ao, se = mod(mesh, gb)
    ao2, se2 = reference_ao(mesh, gb, 0.5, spp=16, seed=4, return_stderr=True)
    assert torch.equal(ao, ao2) and torch.equal(se, se2) and "spp=16" in repr(mod)


def test_stats_and_default_offset(small_scene):
    mesh, gb = small_scene
    st = {}
    reference_ao(mesh, gb, 0.5, spp=16, stats=st)
    assert st["rays"] == int(gb.mask.sum()) * 16 and st["cache"] == "off" and st["trace_s"] >= 0
    eps = default_offset(np.array([[1.0, -20.0, 3.0]]), 10.0)
    assert abs(eps[0] - (1e-4 + 20 * 2 ** -16)) < 1e-15


# ------------------------------------------------------------------------------------------------
# Cache
# ------------------------------------------------------------------------------------------------

def test_cache_round_trip_and_rejects_tampering(small_scene, tmp_path):
    mesh, gb = small_scene
    kw = dict(spp=16, seed=1, return_stderr=True, cache_dir=tmp_path)
    st = {}
    ao, se = cached_reference_ao(mesh, gb, 0.5, stats=st, **kw)
    assert st["cache"] == "miss"
    npz = list(tmp_path.glob("*.npz"))
    js = list(tmp_path.glob("*.json"))
    assert len(npz) == 1 and len(js) == 1
    meta = json.loads(js[0].read_text())
    assert meta["fields"]["sampler_version"] == SAMPLER_VERSION and meta["fields"]["spp"] == 16
    st = {}
    ao2, se2 = cached_reference_ao(mesh, gb, 0.5, stats=st, **kw)
    assert st["cache"] == "hit" and torch.equal(ao, ao2) and torch.equal(se, se2)

    # tamper with the data: a flipped byte → checksum mismatch → recomputed (and rewritten)
    raw = bytearray(npz[0].read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    npz[0].write_bytes(bytes(raw))
    st = {}
    with pytest.warns(UserWarning, match="checksum"):
        ao3, _ = cached_reference_ao(mesh, gb, 0.5, stats=st, **kw)
    assert st["cache"] == "miss" and torch.equal(ao, ao3)

    # a consistent-looking but forged entry (data replaced, checksum updated, fields changed)
    meta = json.loads(js[0].read_text())
    meta["fields"]["spp"] = 17
    js[0].write_text(json.dumps(meta))
    with pytest.warns(UserWarning, match="fields"):
        cached_reference_ao(mesh, gb, 0.5, **kw)

    # corrupt JSON
    js[0].write_text("{not json")
    with pytest.warns(UserWarning, match="metadata"):
        cached_reference_ao(mesh, gb, 0.5, **kw)

    # missing half of an entry
    js[0].unlink()
    with pytest.warns(UserWarning, match="missing"):
        cached_reference_ao(mesh, gb, 0.5, **kw)

    # a different request is a different key: no warning, a second entry
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cached_reference_ao(mesh, gb, 0.5, **{**kw, "seed": 2})
    assert len(list(tmp_path.glob("*.npz"))) == 2


def test_cache_rejects_out_of_range_data(small_scene, tmp_path):
    """Values outside [0, 1] with a matching checksum (a forged entry) are refused."""
    import hashlib
    import io

    mesh, gb = small_scene
    cached_reference_ao(mesh, gb, 0.5, spp=16, cache_dir=tmp_path)
    npz, js = next(tmp_path.glob("*.npz")), next(tmp_path.glob("*.json"))
    with np.load(npz) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["ao"][0, 0, 0, 0] = np.nan
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    npz.write_bytes(buf.getvalue())
    meta = json.loads(js.read_text())
    meta["npz_sha256"] = hashlib.sha256(buf.getvalue()).hexdigest()
    js.write_text(json.dumps(meta))
    with pytest.warns(UserWarning, match="outside"):
        ao = cached_reference_ao(mesh, gb, 0.5, spp=16, cache_dir=tmp_path)
    assert bool(torch.isfinite(ao).all())


# ------------------------------------------------------------------------------------------------
# Outputs and validation
# ------------------------------------------------------------------------------------------------

def test_write_reference_outputs(small_scene, tmp_path):
    from PIL import Image

    mesh, gb = small_scene
    ao, se = reference_ao(mesh, GBuffer.cat([gb, gb]), 0.5, spp=16, return_stderr=True)
    out = write_reference_outputs(ao, se, tmp_path / "o", "sponza_ref", metadata={"spp": 16})
    assert [p.name for p in out["png"]] == ["sponza_ref_view0.png", "sponza_ref_view1.png"]
    img = np.asarray(Image.open(out["png"][0]))
    assert img.shape == (8, 10) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, np.round(ao[0, 0].numpy() * 255).astype(np.uint8))
    with np.load(out["npz"]) as z:
        np.testing.assert_array_equal(z["ao"], ao.numpy())
        np.testing.assert_array_equal(z["stderr"], se.numpy())
    assert json.loads(out["json"].read_text()) == {"spp": 16}
    one = write_reference_outputs(ao[:1], None, tmp_path / "p", "x", view_ids=[3])
    assert [p.name for p in one["png"]] == ["x_view3.png"]
    with pytest.raises(ValueError, match="view_ids"):
        write_reference_outputs(ao, None, tmp_path / "q", "y", view_ids=[1])
    with pytest.raises(ValueError, match="stem"):
        write_reference_outputs(ao, se, tmp_path, "a/b")
    with pytest.raises(ValueError, match="ao"):
        write_reference_outputs(torch.full_like(ao, float("nan")), None, tmp_path, "n")


def test_input_validation(small_scene):
    mesh, gb = small_scene
    with pytest.raises(TypeError, match="mesh"):
        reference_ao("mesh", gb, 1.0)
    with pytest.raises(TypeError, match="gbuffer"):
        reference_ao(mesh, gb.position, 1.0)
    for bad in (-1.0, 0.0, float("nan")):
        with pytest.raises(ValueError, match="max_distance"):
            reference_ao(mesh, gb, bad)
    with pytest.raises(TypeError, match="max_distance"):
        reference_ao(mesh, gb, "far")
    with pytest.raises(ValueError, match="spp"):
        reference_ao(mesh, gb, 1.0, spp=1)
    with pytest.raises(TypeError, match="spp"):
        reference_ao(mesh, gb, 1.0, spp=8.0)
    with pytest.raises(ValueError, match="seed"):
        reference_ao(mesh, gb, 1.0, seed=-1)
    with pytest.raises(ValueError, match="sampler"):
        reference_ao(mesh, gb, 1.0, sampler="sobol")
    with pytest.raises(ValueError, match="normals"):
        reference_ao(mesh, gb, 1.0, normals="smooth")
    with pytest.raises(ValueError, match="offset"):
        reference_ao(mesh, gb, 1.0, offset=-1e-3)
    with pytest.raises(ValueError, match="num_threads"):
        reference_ao(mesh, gb, 1.0, num_threads=0)
    fields = {k: getattr(gb, k) for k in ("position", "normal", "depth", "mask", "face_id", "bary", "camera")}
    bad_fid = gb.face_id.clone()
    bad_fid[0, 0, 0, 0] = mesh.num_faces
    with pytest.raises(ValueError, match="face_id"):
        reference_ao(mesh, GBuffer(**{**fields, "face_id": bad_fid, "mask": bad_fid >= 0}), 1.0)
    bad_mask = gb.mask.clone()
    bad_mask[0, 0, 0, 0] = ~bad_mask[0, 0, 0, 0]
    with pytest.raises(ValueError, match="mask"):
        reference_ao(mesh, GBuffer(**{**fields, "mask": bad_mask}), 1.0)
    bad_bary = gb.bary.clone()
    bad_bary[gb.mask.expand_as(bad_bary)] = float("nan")
    with pytest.raises(ValueError, match="bary"):
        reference_ao(mesh, GBuffer(**{**fields, "bary": bad_bary}), 1.0)
    with pytest.raises(ValueError, match="image size"):
        reference_ao(mesh, gb, 1.0, camera=Camera.look_at((0., 0., 3.), (0., 0., 0.), (0., 1., 0.), 60., 4, 4))
    with pytest.raises(ValueError, match="normal"):
        cosine_directions(torch.zeros(3), 4)


def test_embree_gbuffer_conventions():
    """Row 0 is the top of the image; normals face the camera; depth = -z; positions on the plane."""
    mesh = make_mesh(floor_quad(-10, 10, -10, 10), quad((-10, 0, -3), (10, 0, -3), (10, 8, -3), (-10, 8, -3)))
    cam = Camera.look_at((0.0, 1.0, 3.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0), 80.0, 8, 8)
    gb = embree_gbuffer(mesh, cam)
    assert gb.mask.all()
    inv = torch.linalg.inv(cam.view[0])
    pw = torch.einsum("ij,jhw->ihw", inv[:3, :3], gb.position[0]) + inv[:3, 3, None, None]
    # bottom row sees the floor (y = 0), top row the wall (z = -3)
    assert torch.allclose(pw[1, -1], torch.zeros(8), atol=1e-4)
    assert torch.allclose(pw[2, 0], torch.full((8,), -3.0), atol=1e-4)
    assert bool(((gb.normal * gb.position).sum(1) <= 0).all())
    assert torch.equal(gb.depth, -gb.position[:, 2:3])


def test_against_rasterizer_if_available(small_scene):
    raster = pytest.importorskip("ssao_torch.raster")
    mesh, gb = small_scene
    try:
        rg = raster.rasterize(mesh, gb.camera)
    except NotImplementedError:
        pytest.skip("rasterize not implemented yet")
    agree = (rg.face_id == gb.face_id).float().mean()
    assert float(agree) > 0.9
    a = reference_ao(mesh, rg, 0.5, spp=32)
    b = reference_ao(mesh, gb, 0.5, spp=32)
    same = (rg.face_id == gb.face_id)
    assert float((a - b).abs()[same].mean()) < 0.05


def test_offset_prevents_self_intersection_on_a_tilted_plane_far_from_the_origin():
    """float32 origins are not on a tilted plane; the default ε (scaled with |p|) keeps AO = 1."""
    rot = torch.linalg.matrix_exp(torch.tensor([[0.0, -0.4, 0.3], [0.4, 0.0, -0.5], [-0.3, 0.5, 0.0]],
                                               dtype=torch.float64))
    centre = torch.tensor([700.0, -300.0, 1200.0], dtype=torch.float64)
    v, f = floor_quad(-50, 50, -50, 50)
    verts = torch.from_numpy(v) @ rot.T + centre
    mesh = Mesh(verts.float(), torch.from_numpy(f))
    up = rot[:, 1]
    cam = Camera.look_at(centre + 20 * up + 5 * rot[:, 0], centre, rot[:, 2], 60.0, 12, 9)
    gb = embree_gbuffer(mesh, cam)
    assert gb.mask.all()
    ao = reference_ao(mesh, gb, INF, spp=32)
    assert bool((ao == 1).all())
    bad = reference_ao(mesh, gb, INF, spp=32, offset=0.0)  # no offset: rays hit their own plane
    assert float(bad.mean()) < 0.95


def test_cache_round_trip_is_exact_for_float64_and_any_spp(small_scene, tmp_path):
    mesh, gb = small_scene
    g64 = GBuffer(**{k: getattr(gb, k) for k in ("position", "normal", "depth", "mask", "face_id", "camera")},
                  bary=gb.bary.double())
    a, sa = cached_reference_ao(mesh, g64, 0.5, spp=10, return_stderr=True, cache_dir=tmp_path)
    st = {}
    b, sb = cached_reference_ao(mesh, g64, 0.5, spp=10, return_stderr=True, cache_dir=tmp_path, stats=st)
    assert st["cache"] == "hit" and a.dtype == b.dtype == torch.float64
    assert torch.equal(a, b) and torch.equal(sa, sb)
    st = {}
    c = cached_reference_ao(mesh, gb, 0.5, spp=10, cache_dir=tmp_path, stats=st)  # same bary values: same key
    assert st["cache"] == "hit" and c.dtype == torch.float32 and torch.equal(c, a.float())


# ------------------------------------------------------------------------------------------------
# Reliability (issue #9): distances, spp and memory limits, unwritable caches
# ------------------------------------------------------------------------------------------------

def test_huge_max_distance_is_unbounded_and_bad_ones_are_refused(small_scene):
    mesh, gb = small_scene
    want = reference_ao(mesh, gb, INF, spp=16)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy overflow warning, no Embree traceback
        for d in (1e300, 1e39, np.float64(1e308), 10 ** 400, torch.tensor(1e300, dtype=torch.float64)):
            assert torch.equal(reference_ao(mesh, gb, d, spp=16), want)
            assert torch.equal(reference_ao_loop(mesh, gb, d, spp=4), reference_ao_loop(mesh, gb, INF, spp=4))
        assert ReferenceAO(1e300, spp=16).max_distance == INF
    for bad in (-INF, float("nan"), -1e300, 0):
        with pytest.raises(ValueError, match=r"^max_distance: expected > 0"):
            reference_ao(mesh, gb, bad)


def test_spp_beyond_the_documented_maximum_is_refused_fast(small_scene):
    import time

    from ssao_torch.reference import MAX_SPP

    mesh, gb = small_scene
    t0 = time.perf_counter()
    for spp in (10 ** 9, MAX_SPP + 1):
        with pytest.raises(ValueError, match=r"^spp: expected an int in \[2, 1048576\]"):
            reference_ao(mesh, gb, 1.0, spp=spp)
        with pytest.raises(ValueError, match=r"^spp: "):
            reference_ao_loop(mesh, gb, 1.0, spp=spp)
        with pytest.raises(ValueError, match=r"^spp: "):
            ReferenceAO(1.0, spp=spp)
        with pytest.raises(ValueError, match=r"^spp: "):
            cosine_directions(torch.tensor([[0.0, 0.0, 1.0]]), spp)
    assert time.perf_counter() - t0 < 1.0
    one = point_gbuffer(wall_scene(), [(-1.0, 0.0, 0.0)], eye=(-2.0, 2.0, 0.0), target=(-1.0, 0.0, 0.0))
    ao = reference_ao(wall_scene(), one, 2.0, spp=MAX_SPP, num_threads=1)  # the maximum itself is traced
    assert abs(float(ao) - wall_ao(1.0 / 2.0)) < 1e-3


def test_memory_guard_names_the_argument_and_the_env_var(small_scene, monkeypatch):
    from ssao_torch._checks import MEMORY_LIMIT_ENV

    mesh, gb = small_scene
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "16K")  # 10 x 8 pixels x 480 B = 38 KB
    with pytest.raises(ValueError, match=r"^gbuffer \(1 view\(s\) of 10 x 8 pixels\): would need .* "
                                         r"SSAO_TORCH_MAX_BYTES"):
        reference_ao(mesh, gb, 1.0, spp=16)
    with pytest.raises(ValueError, match=r"^camera \(1 view\(s\) of 10 x 8 pixels\)"):
        embree_gbuffer(mesh, gb.camera)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, "2M")  # the G-buffer fits; 2 threads x 65536 rays x 100 B do not
    with pytest.raises(ValueError, match=r"^spp/chunk_rays/num_threads \(2 thread\(s\) x 65536 rays in flight\)"):
        reference_ao(mesh, gb, 1.0, spp=16, num_threads=2)
    ok = reference_ao(mesh, gb, 1.0, spp=16, num_threads=2, chunk_rays=1024)  # smaller work items fit
    monkeypatch.delenv(MEMORY_LIMIT_ENV)
    assert torch.equal(ok, reference_ao(mesh, gb, 1.0, spp=16))  # chunking never changes the result


def test_unwritable_cache_warns_and_keeps_the_result(small_scene, tmp_path, monkeypatch):
    mesh, gb = small_scene
    want = reference_ao(mesh, gb, 0.5, spp=16)
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a file where the cache folder should be")
    st = {}
    with pytest.warns(UserWarning, match=r"reference cache: could not write .*not_a_dir.*returning the result uncached"):
        got = cached_reference_ao(mesh, gb, 0.5, spp=16, cache_dir=blocker, stats=st)
    assert torch.equal(got, want) and st["cache"] == "write-failed"
    assert blocker.read_text().startswith("a file")  # nothing clobbered

    # a read-only folder (simulated: root ignores permission bits) behaves the same
    from ssao_torch import cache as cache_mod

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied", str(tmp_path / "ro"))

    monkeypatch.setattr(cache_mod, "_atomic_write", refuse)
    with pytest.warns(UserWarning, match=r"PermissionError"):
        got = cached_reference_ao(mesh, gb, 0.5, spp=16, cache_dir=tmp_path / "ro", return_stderr=True)
    assert torch.equal(got[0], want)
    assert not list((tmp_path / "ro").glob("*.npz"))
    # a cache folder that cannot even be searched: a miss with a warning, then the same result
    monkeypatch.undo()
    real_is_file = type(tmp_path).is_file

    def no_search(self):
        if "ro2" in str(self):
            raise PermissionError(13, "Permission denied", str(self))
        return real_is_file(self)

    monkeypatch.setattr(type(tmp_path), "is_file", no_search)
    with pytest.warns(UserWarning, match=r"cannot look it up"):
        got = cached_reference_ao(mesh, gb, 0.5, spp=16, cache_dir=tmp_path / "ro2")
    assert torch.equal(got, want)
    with pytest.raises(TypeError, match=r"^cache_dir: expected None, a str or an os.PathLike, got int"):
        cached_reference_ao(mesh, gb, 0.5, spp=16, cache_dir=123)
