"""Tests of the torch rasterizer (ssao_torch.raster) against its per-pixel ray-casting oracle.

Every tensor is made on the session's ``device`` fixture (``pytest --device cuda``; default cpu).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ssao_torch.camera import Camera
from ssao_torch.mesh import Mesh, load_mesh
from ssao_torch.raster import (Fragments, Rasterizer, _coverage_counts, _depth_gaps_loop, interpolate, rasterize,
                               rasterize_fragments, rasterize_loop)
from ssao_torch.scenes import SCENE_DIR, load_scene


# ----------------------------------------------------------------------------------------------
# helpers


def _ident_camera(W, H, dtype=torch.float64, near=0.01, far=100.0, device="cpu"):
    """View = identity; proj maps view (X, Y, −1) to NDC (X, Y): pixel col = (X + 1)·W/2 exactly."""
    P = torch.zeros(4, 4, dtype=dtype, device=device)
    P[0, 0] = P[1, 1] = 1.0
    P[2, 2] = (far + near) / (near - far)
    P[2, 3] = 2 * far * near / (near - far)
    P[3, 2] = -1.0
    return Camera(view=torch.eye(4, dtype=dtype, device=device), proj=P, width=W, height=H)


def _pix_to_view(col, row, W, H, z=-1.0):
    """Pixel coordinates (col, row) on the plane z (identity camera) → view-space point."""
    x = (2.0 * col / W - 1.0) * (-z)
    y = (1.0 - 2.0 * row / H) * (-z)
    return [x, y, z]


def _random_soup(n, seed, dtype=torch.float64, device="cpu"):
    g = torch.Generator().manual_seed(seed)  # drawn on the CPU: the same soup on every device
    c = (torch.rand(n, 1, 3, generator=g, dtype=dtype) - 0.5) * torch.tensor([3.0, 2.4, 2.0], dtype=dtype)
    v = c + 1.2 * (torch.rand(n, 3, 3, generator=g, dtype=dtype) - 0.5)
    return Mesh(v.reshape(-1, 3).to(device), torch.arange(3 * n, device=device).reshape(n, 3))


def _compare_with_reference(mesh, cam, *, tol_margin=1e-7, tol_gap=1e-6):
    """Compare rasterize against the loop oracle on pixels without exact/near ties; return #ties."""
    g = rasterize(mesh, cam)
    ref = _loop(mesh, cam)
    fid = _np(g.face_id[:, 0])
    rf = ref["face_id"]
    # unambiguous pixels: the ray hits no edge (margin) and the nearest hit is separated (gap).
    # The oracle's triangles are closed (edge ties count as hits), so a pixel it calls
    # background is a miss for every triangle and must be background here too.
    clear = ((rf < 0) | ((ref["margin"] > tol_margin) & (ref["gap"] > tol_gap)))
    assert (fid[clear] == rf[clear]).all(), f"{int((fid[clear] != rf[clear]).sum())} pixels differ"
    both = clear & (rf >= 0)
    depth = _np(g.depth[:, 0])
    np.testing.assert_allclose(depth[both], ref["depth"][both], rtol=1e-5)
    pos = _np(g.position.permute(0, 2, 3, 1))
    np.testing.assert_allclose(pos[both], ref["position"][both], rtol=1e-5, atol=1e-6 * float(np.abs(ref["depth"]).max()))
    bary = _np(g.bary.permute(0, 2, 3, 1))
    np.testing.assert_allclose(bary[both], ref["bary"][both], atol=1e-5)
    return int((~clear).sum())


def _np(t: torch.Tensor) -> np.ndarray:
    """A tensor on any device as a numpy array (float64 for floating tensors)."""
    t = t.detach().cpu()
    return (t.double() if t.is_floating_point() else t).numpy()


def _loop(mesh, cam, **kw):
    """:func:`rasterize_loop` as numpy ``(B, H, W, ...)`` arrays, with the tie diagnostics: ``margin``
    (the hit's smallest barycentric: near 0 on an edge) and ``gap`` (depth to the next hit)."""
    g = rasterize_loop(mesh, cam, **kw)
    out = {"face_id": _np(g.face_id[:, 0]), "depth": _np(g.depth[:, 0])}
    out.update({k: _np(getattr(g, k).permute(0, 2, 3, 1)) for k in ("position", "bary", "normal")})
    out["margin"] = out["bary"].min(axis=-1)
    out["gap"] = _depth_gaps_loop(mesh, cam)
    return out


# ----------------------------------------------------------------------------------------------
# against the per-pixel reference


def test_random_soup_matches_reference(device):
    mesh = _random_soup(40, seed=0, device=device)
    cam = Camera.look_at((0.3, 0.2, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 55.0, 24, 18, dtype=torch.float64,
                         device=device)
    ties = _compare_with_reference(mesh, cam)
    assert ties < 5
    g = rasterize(mesh, cam)
    assert 0.2 < g.mask.double().mean() < 1.0  # the soup is actually on screen, with overlaps


def test_random_soup_float32_matches_reference(device):
    mesh = _random_soup(30, seed=1, dtype=torch.float32, device=device)
    cam = Camera.look_at((-0.4, 0.5, 2.5), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 20, 16, device=device)
    _compare_with_reference(mesh, cam)


def test_bunny_matches_reference(device):
    sc = load_scene("bunny", device=device)
    cam = sc.camera(24, 18, views=[0], device=device)
    ties = _compare_with_reference(sc.mesh, cam)
    assert ties < 0.05 * 24 * 18


# ----------------------------------------------------------------------------------------------
# shared edges: exactly-once coverage


def test_grid_on_pixel_centres_covered_exactly_once(device):
    """A grid whose vertices sit exactly on pixel centres and pixel corners: many exact ties."""
    W, H = 32, 32  # powers of two: pixel ↔ NDC conversions are exact
    cam = _ident_camera(W, H, device=device)
    cols = [2.5, 5.0, 9.5, 12.0, 16.5, 19.0, 23.5, 26.0, 29.5]  # centres and corners
    rows = [2.5, 5.0, 9.5, 12.5, 16.0, 19.5, 21.5]
    verts = [_pix_to_view(c, r, W, H) for r in rows for c in cols]
    nc = len(cols)
    faces = []
    for r in range(len(rows) - 1):
        for c in range(nc - 1):
            a, b, d, e = r * nc + c, r * nc + c + 1, (r + 1) * nc + c, (r + 1) * nc + c + 1
            faces += [[a, b, e], [a, e, d]] if (r + c) % 2 else [[a, b, d], [b, e, d]]
    mesh = Mesh(torch.tensor(verts, dtype=torch.float64, device=device), torch.tensor(faces, device=device))
    cnt = _coverage_counts(mesh, cam)[0, 0]
    assert int(cnt.max()) == 1  # no double coverage anywhere
    jj, ii = torch.meshgrid(torch.arange(W, device=device) + 0.5, torch.arange(H, device=device) + 0.5, indexing="xy")
    inside = (jj > cols[0]) & (jj < cols[-1]) & (ii > rows[0]) & (ii < rows[-1])
    assert bool((cnt[inside] == 1).all())  # no cracks
    # the outer boundary follows the top-left rule: left and top edges in, right and bottom out
    on_left = (jj == cols[0]) & (ii > rows[0]) & (ii < rows[-1])
    on_right = (jj == cols[-1]) & (ii > rows[0]) & (ii < rows[-1])
    on_top = (ii == rows[0]) & (jj > cols[0]) & (jj < cols[-1])
    on_bottom = (ii == rows[-1]) & (jj > cols[0]) & (jj < cols[-1])
    assert bool((cnt[on_left] == 1).all()) and bool((cnt[on_right] == 0).all())
    assert bool((cnt[on_top] == 1).all()) and bool((cnt[on_bottom] == 0).all())
    assert min(int(on_left.sum()), int(on_right.sum()), int(on_top.sum()), int(on_bottom.sum())) > 0
    # and visibility agrees: every covered pixel has a face, barycentrics sum to one
    frag = rasterize_fragments(mesh, cam)
    assert bool((frag.mask[0, 0] == (cnt > 0)).all())
    assert torch.allclose(frag.bary.sum(1)[frag.mask[:, 0]], torch.ones((), dtype=torch.float64, device=device))


def test_jittered_grid_in_depth_covered_exactly_once(device):
    """A random perturbed grid at varying depth, seen in perspective, with a duplicated (unwelded)
    copy of each triangle's vertices: no cracks, no double coverage."""
    g = torch.Generator().manual_seed(3)
    n = 9
    u = torch.linspace(-1.0, 1.0, n, dtype=torch.float64)
    X, Y = torch.meshgrid(u, u, indexing="xy")
    J = 0.08 * (torch.rand(n, n, 2, generator=g, dtype=torch.float64) - 0.5)
    J[0, :] = 0
    J[-1, :] = 0
    J[:, 0] = 0
    J[:, -1] = 0
    Z = 0.3 * torch.rand(n, n, generator=g, dtype=torch.float64)
    Z[0, :] = 0  # the outline stays the flat square's
    Z[-1, :] = 0
    Z[:, 0] = 0
    Z[:, -1] = 0
    P = torch.stack([X + J[..., 0], Y + J[..., 1], Z], -1).reshape(-1, 3)
    faces = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            faces += [[a, b, e], [a, e, d]] if (r * 7 + c * 3) % 2 else [[a, d, b], [b, d, e]]
    faces = torch.tensor(faces)
    # unweld: every face gets its own vertices (identical coordinates)
    mesh = Mesh(P[faces].reshape(-1, 3).to(device), torch.arange(3 * faces.shape[0], device=device).reshape(-1, 3))
    cam = Camera.look_at((0.4, -0.3, 3.0), (0.0, 0.0, 0.1), (0.1, 1.0, 0.0), 50.0, 40, 30, dtype=torch.float64,
                         device=device)
    cnt = _coverage_counts(mesh, cam)[0, 0]
    assert int(cnt.max()) == 1
    # interior: pixels whose 3x3 neighbourhood is covered are not on the outer boundary
    cov = (cnt > 0).double()[None, None]
    interior = torch.nn.functional.max_pool2d(1 - cov, 3, 1, 1)[0, 0] == 0
    assert int(interior.sum()) > 300
    # every pixel strictly inside the convex outline (the square's image) is covered exactly once
    square = torch.tensor([[-1., -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=torch.float64, device=device)
    ref = _loop(Mesh(square, torch.tensor([[0, 1, 2], [0, 2, 3]], device=device)), cam)
    # (the square's outline is the grid's outline: its border vertices are not moved)
    strictly = torch.from_numpy((ref["face_id"][0] >= 0) & (ref["margin"][0] > 1e-3)).to(device)
    assert bool((cnt[strictly] == 1).all())


@pytest.mark.parametrize("k", [5, 8, 13])
def test_fan_around_a_pixel_centre_covered_exactly_once(k, device):
    """A fan whose shared centre vertex is exactly a pixel centre (all its edges tie there)."""
    W, H = 32, 32
    cam = _ident_camera(W, H, device=device)
    cx, cy = 16.5, 15.5
    # angles in (col, row) order, counter-clockwise there; two of them make axis-aligned edges
    ang = sorted([2 * math.pi * (i + 0.3) / (k - 2) for i in range(k - 2)] + [0.0, 1.5 * math.pi])
    rim = [(cx + 12 * math.cos(a), cy + 12 * math.sin(a)) for a in ang]
    rim[0] = (cx + 12.0, cy)  # exactly on the centre's row
    rim[ang.index(1.5 * math.pi)] = (cx, cy - 12.0)  # exactly on its column
    verts = [_pix_to_view(cx, cy, W, H)] + [_pix_to_view(c, r, W, H) for c, r in rim]
    faces = [[0, 1 + i, 1 + (i + 1) % k] for i in range(k)]
    mesh = Mesh(torch.tensor(verts, dtype=torch.float64, device=device), torch.tensor(faces, device=device))
    cnt = _coverage_counts(mesh, cam)[0, 0]
    assert int(cnt.max()) == 1
    assert int(cnt[int(cy - 0.5), int(cx - 0.5)]) == 1  # the centre pixel, owned by exactly one face
    # pixel centres strictly inside the rim polygon (convex): covered exactly once
    jj, ii = torch.meshgrid(torch.arange(W, dtype=torch.float64, device=device) + 0.5,
                            torch.arange(H, dtype=torch.float64, device=device) + 0.5, indexing="xy")
    inside = torch.ones(H, W, dtype=torch.bool, device=device)
    for i in range(k):
        (x0, y0), (x1, y1) = rim[i], rim[(i + 1) % k]
        e = (x1 - x0) * (ii - y0) - (y1 - y0) * (jj - x0)
        inside &= e > 1e-9  # rim order is counter-clockwise in (col, row)
    assert int(inside.sum()) > 100
    assert bool((cnt[inside] == 1).all())


# ----------------------------------------------------------------------------------------------
# near plane


def test_triangle_crossing_near_plane_renders_its_visible_part(device):
    """A floor triangle running from behind the camera to far in front."""
    mesh = Mesh(torch.tensor([[-3.0, -1.0, 4.0], [3.0, -1.0, 4.0], [0.0, -1.0, -20.0]], dtype=torch.float64,
                             device=device), torch.tensor([[0, 1, 2]], device=device))
    cam = Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 90.0, 24, 18, near=0.5,
                         dtype=torch.float64, device=device)
    g = rasterize(mesh, cam)
    ref = _loop(mesh, cam)
    assert 0 < int(g.mask.sum()) < 24 * 9  # only the lower half can see the floor
    assert bool((_np(g.mask[0, 0]) == (ref["face_id"][0] >= 0)).all())
    m = _np(g.mask[0, 0])
    np.testing.assert_allclose(_np(g.depth[0, 0])[m], ref["depth"][0][m], rtol=1e-9)
    assert float(g.depth[g.mask].min()) >= 0.5  # nothing nearer than the near plane
    # the same triangle with its behind-camera part clipped explicitly by the near plane
    # (z = -0.5) must cover the same pixels; test with the camera looking down at it instead
    cam2 = Camera.look_at((0.0, 1.0, 0.0), (0.0, -1.0, -1.5), (0.0, 1.0, 0.0), 100.0, 20, 20, near=0.3,
                          dtype=torch.float64, device=device)
    _compare_with_reference(mesh, cam2)


def test_near_plane_cuts_through_triangles(device):
    """Triangles straddling the near plane in front of the camera: the cut is at depth = near."""
    near = 1.0
    mesh = Mesh(torch.tensor([[-2.0, -2.0, -0.5], [2.0, -1.5, -2.5], [0.0, 2.0, -1.5],
                              [-1.0, 1.0, -3.0], [1.5, 1.5, -0.2], [0.5, -2.0, -1.2]], dtype=torch.float64,
                             device=device), torch.tensor([[0, 1, 2], [3, 4, 5]], device=device))
    cam = Camera(view=torch.eye(4, dtype=torch.float64, device=device),
                 proj=Camera.look_at((0., 0, 0), (0., 0, -1), (0., 1, 0), 90.0, 30, 30, near=near,
                                     dtype=torch.float64, device=device).proj, width=30, height=30)
    g = rasterize(mesh, cam)
    ref = _loop(mesh, cam)
    d = ref["depth"][0]
    # skip pixels whose hit lies within 1e-9 of the near plane (an exact tie of the cut)
    rf = ref["face_id"][0]
    clear = (rf < 0) | (np.abs(d - near) > 1e-9)
    assert (_np(g.face_id[0, 0])[clear] == rf[clear]).all()
    assert float(g.depth[g.mask].min()) >= near - 1e-9
    assert int(g.mask.sum()) > 100


def test_far_plane_clips_per_pixel(device):
    """A floor running from depth 2 to 20 with far = 8: pixels whose surface is beyond far are
    background, a nearer surface in front of far still wins, as in the oracle."""
    mesh = Mesh(torch.tensor([[-6.0, -1.0, -2.0], [6.0, -1.0, -2.0], [0.0, -1.0, -20.0],
                              [-0.5, -0.8, -7.0], [0.5, -0.8, -7.0], [0.0, 0.5, -7.0]], dtype=torch.float64,
                             device=device), torch.tensor([[0, 1, 2], [3, 4, 5]], device=device))
    cam = Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 60.0, 24, 18, near=0.5, far=8.0,
                         dtype=torch.float64, device=device)
    g = rasterize(mesh, cam)
    assert float(g.depth[g.mask].max()) <= 8.0
    ref = _loop(mesh, cam)
    d = ref["depth"][0]
    clear = np.abs(d - 8.0) > 1e-9
    assert (_np(g.face_id[0, 0])[clear] == ref["face_id"][0][clear]).all()
    far_cam = Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 60.0, 24, 18, near=0.5,
                             far=100.0, dtype=torch.float64, device=device)
    assert int(rasterize(mesh, far_cam).mask.sum()) > int(g.mask.sum())  # the far part is really cut
    assert bool((g.bary.abs().sum(1)[~g.mask[:, 0]] == 0).all())


def test_triangle_behind_camera_is_skipped(device):
    mesh = Mesh(torch.tensor([[-1.0, -1.0, 2.0], [1.0, -1.0, 2.0], [0.0, 1.0, 2.0]], device=device),
                torch.tensor([[0, 1, 2]], device=device))
    cam = Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 60.0, 16, 12, device=device)
    g = rasterize(mesh, cam)
    assert not bool(g.mask.any())
    assert bool((g.face_id == -1).all()) and bool((g.position == 0).all()) and bool((g.normal == 0).all())


def _box(half=1.0, dtype=torch.float64, device="cpu"):
    import trimesh
    tm = trimesh.creation.box(extents=(2 * half,) * 3)
    return Mesh(torch.tensor(np.asarray(tm.vertices), dtype=dtype, device=device),
                torch.tensor(np.asarray(tm.faces), device=device))


@pytest.mark.parametrize("eye,target", [((0.1, -0.2, 0.3), (0.7, 0.1, -0.4)), ((0.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
                                        ((-0.5, 0.6, 0.2), (0.3, -0.5, -0.2))])
def test_camera_inside_closed_box_sees_walls_everywhere(eye, target, device):
    mesh = _box(2.0, device=device)
    cam = Camera.look_at(eye, target, (0.0, 1.0, 0.0), 100.0, 40, 30, near=0.05, dtype=torch.float64, device=device)
    g = rasterize(mesh, cam)
    assert bool(g.mask.all())
    assert int(_coverage_counts(mesh, cam).max()) == 1  # shared wall edges covered exactly once
    # positions lie on the box, normals unit and facing the camera (inward)
    pw = torch.einsum("ij,bjhw->bihw", torch.linalg.inv(cam.view[0])[:3, :3], g.position) + \
        torch.linalg.inv(cam.view[0])[:3, 3, None, None]
    two = torch.full((1, 30, 40), 2.0, dtype=torch.float64, device=device)
    assert torch.allclose(pw.abs().amax(1), two, atol=1e-9)
    assert torch.allclose(g.normal.norm(dim=1), torch.ones((), dtype=torch.float64, device=device))
    assert bool(((g.normal * g.position).sum(1) <= 0).all())
    # and the oracle agrees on (a crop of) it
    small = Camera.look_at(eye, target, (0.0, 1.0, 0.0), 100.0, 12, 9, near=0.05, dtype=torch.float64, device=device)
    _compare_with_reference(mesh, small)


# ----------------------------------------------------------------------------------------------
# batching, chunking, dtype


def test_batched_cameras_equal_one_at_a_time(device):
    sc = load_scene("cornell_box", device=device)
    cam = sc.camera(40, 30, device=device)
    g = rasterize(sc.mesh, cam)
    for b in range(cam.batch_size):
        gb = rasterize(sc.mesh, cam[b])
        assert torch.equal(g.face_id[b:b + 1], gb.face_id)
        assert torch.equal(g.mask[b:b + 1], gb.mask)
        # (float32 batched vs single matrix products round differently)
        assert torch.allclose(g.position[b:b + 1], gb.position, atol=1e-5)
        assert torch.allclose(g.normal[b:b + 1], gb.normal, atol=1e-5)
        assert torch.allclose(g.bary[b:b + 1], gb.bary, atol=1e-6)
    # the batched buffer keeps the batched camera
    assert g.camera is cam


@pytest.mark.parametrize("scene,size", [("cornell_box", (64, 48)), ("bunny", (48, 36))])
def test_chunk_size_does_not_change_the_result(scene, size, device):
    """Small chunks: many window chunks and (bunny: 16k faces) many triangle batches."""
    sc = load_scene(scene, device=device)
    cam = sc.camera(*size, views=[0], device=device)
    a = rasterize_fragments(sc.mesh, cam)
    b = rasterize_fragments(sc.mesh, cam, chunk_size=1024)
    assert torch.equal(a.face_id, b.face_id) and torch.equal(a.bary, b.bary)
    assert int(a.mask.sum()) > 0.2 * size[0] * size[1]


def test_large_triangles_use_tiles_and_match_small_windows(device):
    """A screen-filling quad at a size that needs many tiles: full coverage, exact planarity."""
    mesh = Mesh(torch.tensor([[-5.0, -5.0, -2.0], [5.0, -5.0, -2.5], [5.0, 5.0, -3.0], [-5.0, 5.0, -2.5]],
                             device=device), torch.tensor([[0, 1, 2], [0, 2, 3]], device=device))
    cam = Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 60.0, 150, 110, device=device)
    g = rasterize(mesh, cam)
    assert bool(g.mask.all())
    assert int(_coverage_counts(mesh, cam).max()) == 1
    # positions lie on the plane through the 4 (coplanar) vertices
    v = mesh.vertices.double()
    n = torch.linalg.cross(v[1] - v[0], v[2] - v[0])
    n = n / n.norm()
    off = torch.einsum("c,bchw->bhw", n, g.position.double()) - (n * v[0]).sum()
    assert float(off.abs().max()) < 1e-5


def test_float64_and_float32_agree(device):
    sc = load_scene("bunny", device=device)
    c32 = sc.camera(48, 36, views=[0], device=device)
    c64 = sc.camera(48, 36, views=[0], dtype=torch.float64, device=device)
    g32 = rasterize(sc.mesh, c32)
    g64 = rasterize(sc.mesh.to(dtype=torch.float64), c64)
    same = g32.face_id == g64.face_id
    assert float(same.double().mean()) > 0.98  # only near-ties may differ
    s = same[:, 0] & g32.mask[:, 0]
    assert torch.allclose(g32.depth[:, 0][s].double(), g64.depth[:, 0][s], rtol=1e-5)


# ----------------------------------------------------------------------------------------------
# gradients


def test_interpolate_gradcheck_positions(device):
    sc = load_scene("cornell_box", device=device)
    mesh = sc.mesh.to(dtype=torch.float64)
    cam = sc.camera(10, 8, views=[0], dtype=torch.float64, device=device)
    frag = rasterize_fragments(mesh, cam)
    assert int(frag.mask.sum()) > 40
    view = cam.view

    def f(v):
        pv = torch.einsum("bij,vj->bvi", view[:, :3, :3], v) + view[:, None, :3, 3]
        return interpolate(pv, mesh.faces, frag)

    v = mesh.vertices.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (v,), eps=1e-6, atol=1e-7)


def test_rasterize_position_and_normal_gradcheck(device):
    """End to end: rasterize's position/normal/depth w.r.t. the vertices (visibility piecewise const;
    pixel centres are far from the edges so finite differences do not change it)."""
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 50.0, 8, 8, dtype=torch.float64,
                         device=device)
    faces = torch.tensor([[0, 1, 2]], device=device)
    v0 = torch.tensor([[-1.01, -0.97, 0.1], [1.03, -0.99, -0.2], [0.02, 1.04, 0.3]], dtype=torch.float64,
                      device=device)

    def f(v):
        g = rasterize(Mesh(v, faces), cam)
        return g.position, g.normal, g.depth

    frag = rasterize_fragments(Mesh(v0, faces), cam)
    assert int(frag.mask.sum()) > 8
    v = v0.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (v,), eps=1e-6, atol=1e-6)


def test_gradients_stay_finite_with_degenerate_faces(device):
    """Real meshes hold zero-area faces; their normals must not put NaN into the gradients."""
    v = torch.tensor([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.5, 0.0]],
                     dtype=torch.float64, device=device, requires_grad=True)
    f = torch.tensor([[0, 1, 2], [3, 3, 3], [0, 1, 1]], device=device)  # one real face, two degenerate ones
    vn = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], dtype=torch.float64,
                      device=device)
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 50.0, 12, 10, dtype=torch.float64,
                         device=device)
    for normals in ("geometric", "vertex"):
        g = rasterize(Mesh(v, f, vertex_normals=vn), cam, normals=normals)
        assert bool(g.mask.any()) and bool(torch.isfinite(g.normal).all())
        (gx,) = torch.autograd.grad((g.position.sum() + g.normal.sum() + g.depth.sum()), v)
        assert bool(torch.isfinite(gx).all())


def test_position_gradient_analytic_plane_motion(device):
    """Analytic: the pixel centre is fixed, the surface moves. Sliding a planar mesh within its
    plane leaves every pixel's position unchanged (zero gradient); pushing it by ε along its unit
    normal n moves the seen point along the pixel ray d by d / (n·d) per unit ε."""
    v0 = torch.tensor([[-1.0, -1.0, -0.2], [1.0, -1.0, 0.1], [1.0, 1.0, 0.4], [-1.0, 1.0, 0.1]],
                      dtype=torch.float64, device=device)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]], device=device)
    cam = Camera.look_at((0.3, 0.2, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 50.0, 12, 10, dtype=torch.float64,
                         device=device)
    R = cam.view[0, :3, :3]
    n_w = torch.linalg.cross(v0[1] - v0[0], v0[2] - v0[0])
    n_w = n_w / n_w.norm()
    slide = torch.linalg.cross(n_w, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64, device=device))
    for u, expect_zero in ((slide, True), (n_w, False)):
        eps = torch.zeros((), dtype=torch.float64, device=device)
        g = rasterize(Mesh(v0 + eps * u, f), cam)
        m = g.mask[0, 0]
        assert int(m.sum()) > 20
        pos = g.position[0].permute(1, 2, 0)[m].detach()  # (P, 3) view space
        jac = torch.autograd.functional.jacobian(
            lambda e: rasterize(Mesh(v0 + e * u, f), cam).position[0].permute(1, 2, 0)[m], eps.detach())
        if expect_zero:
            assert float(jac.abs().max()) < 1e-9
        else:
            n_v = R @ n_w
            d = pos / pos.norm(dim=1, keepdim=True)  # pixel ray direction (view space)
            assert torch.allclose(jac, d / (d @ n_v)[:, None], atol=1e-9)


# ----------------------------------------------------------------------------------------------
# G-buffer fields on a real scene


def test_bunny_gbuffer_is_plausible(device):
    sc = load_scene("bunny", device=device)
    cam = sc.camera(64, 48, views=[0], device=device)
    g = rasterize(sc.mesh, cam)
    m = g.mask[:, 0]
    frac = float(m.double().mean())
    assert 0.2 < frac < 0.95  # bunny + ground plane, background above
    for t in (g.position, g.normal, g.depth, g.bary):
        assert bool(torch.isfinite(t).all())
    assert torch.allclose(g.normal.norm(dim=1)[m], torch.ones((), device=device), atol=1e-5)
    assert bool(((g.normal * g.position).sum(1)[m] <= 0).all())
    assert bool((g.depth[:, 0][m] > 0).all())
    assert torch.allclose(g.depth, -g.position[:, 2:3])
    assert torch.allclose(g.bary.sum(1)[m], torch.ones((), device=device), atol=1e-5)
    bg = ~m
    assert bool((g.position.abs().sum(1)[bg] == 0).all()) and bool((g.normal.abs().sum(1)[bg] == 0).all())
    assert bool((g.face_id[:, 0][bg] == -1).all()) and bool((g.depth[:, 0][bg] == 0).all())
    assert g.camera is cam
    if sc.mesh.face_colors is None:
        assert g.albedo is None
    else:  # scene materials: per-face albedo, 0 on background
        fcol = sc.mesh.face_colors[g.face_id[0, 0][m[0]]]
        assert torch.equal(g.albedo[0].permute(1, 2, 0)[m[0]], fcol)
        assert bool((g.albedo.abs().sum(1)[bg] == 0).all())
    # the ground plane is seen from above: its normal points up in world space
    ground = g.face_id[:, 0] >= sc.mesh.num_faces - 2
    assert int(ground.sum()) > 20
    nw = torch.einsum("ji,bjhw->bihw", cam.view[0, :3, :3], g.normal)  # view → world (rotation)
    assert bool((nw[:, 1][ground] > 0.99).all())


def test_vertex_normals_are_unit_and_close_to_geometric(device):
    mesh = load_mesh(SCENE_DIR / "bunny_stanford_res2.ply", vertex_normals=True, device=device)
    sc = load_scene("bunny", device=device)
    cam = sc.camera(48, 36, views=[0], device=device)
    gg = rasterize(mesh, cam)
    gv = rasterize(mesh, cam, normals="vertex")
    m = gv.mask[:, 0]
    assert torch.equal(gg.face_id, gv.face_id)
    assert torch.allclose(gv.normal.norm(dim=1)[m], torch.ones((), device=device), atol=1e-5)
    assert bool(((gv.normal * gv.position).sum(1)[m] <= 0).all())
    cos = (gg.normal * gv.normal).sum(1)[m]
    assert float(cos.median()) > 0.9  # smooth shading normals follow the surface
    assert not torch.allclose(gg.normal, gv.normal)


def test_albedo_from_face_and_vertex_colors(device):
    v = torch.tensor([[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0]], device=device)
    f = torch.tensor([[0, 1, 2], [0, 2, 3]], device=device)
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 16, 12, device=device)
    fc = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], device=device)
    g = rasterize(Mesh(v, f, face_colors=fc), cam)
    m = g.mask[0, 0]
    assert torch.allclose(g.albedo[0].permute(1, 2, 0)[m], fc[g.face_id[0, 0][m]])
    vc = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]], device=device)
    g2 = rasterize(Mesh(v, f, vertex_colors=vc), cam)
    exp = interpolate(vc, f, rasterize_fragments(Mesh(v, f), cam))
    assert torch.allclose(g2.albedo, exp)
    assert bool((g2.albedo[:, :, ~m] == 0).all())


def test_module_wraps_function(device):
    sc = load_scene("cornell_box", device=device)
    cam = sc.camera(20, 16, views=[0], device=device)
    r = Rasterizer(normals="geometric", chunk_size=4096)
    assert "geometric" in repr(r)
    a, b = r(sc.mesh, cam), rasterize(sc.mesh, cam)
    assert torch.equal(a.face_id, b.face_id) and torch.equal(a.normal, b.normal)


# ----------------------------------------------------------------------------------------------
# bad input


def test_bad_inputs_raise_typed_errors(device):
    sc = load_scene("cornell_box", device=device)
    cam = sc.camera(8, 6, views=[0], device=device)
    mesh = sc.mesh
    with pytest.raises(TypeError, match="mesh"):
        rasterize("not a mesh", cam)
    with pytest.raises(TypeError, match="camera"):
        rasterize(mesh, "not a camera")
    with pytest.raises(TypeError, match="camera"):
        rasterize_fragments(mesh, torch.eye(4, device=device))
    with pytest.raises(TypeError, match="mesh"):
        rasterize(mesh.to(dtype=torch.float64), cam)
    with pytest.raises(ValueError, match="normals"):
        rasterize(mesh, cam, normals="smooth")
    with pytest.raises(ValueError, match="normals"):
        rasterize(mesh, cam, normals="vertex")  # the mesh has no vertex normals
    with pytest.raises(ValueError, match="chunk_size"):
        rasterize(mesh, cam, chunk_size=10)
    with pytest.raises(TypeError, match="chunk_size"):
        rasterize(mesh, cam, chunk_size=1e6)
    with pytest.raises(ValueError, match="normals"):
        Rasterizer(normals="flat")
    with pytest.raises(ValueError, match="vertices|faces"):  # an empty mesh cannot even be built
        Mesh(torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.int64))
    frag = rasterize_fragments(mesh, cam)
    V = mesh.num_vertices
    with pytest.raises(TypeError, match="fragments"):
        interpolate(mesh.vertices, mesh.faces, "frag")
    with pytest.raises(TypeError, match="attr"):
        interpolate(mesh.vertices.cpu().numpy(), mesh.faces, frag)
    with pytest.raises(ValueError, match="attr"):
        interpolate(mesh.vertices[None, None], mesh.faces, frag)
    with pytest.raises(TypeError, match="attr"):
        interpolate(torch.zeros(V, 3, dtype=torch.int64, device=device), mesh.faces, frag)
    with pytest.raises(ValueError, match="attr"):
        interpolate(mesh.vertices.expand(2, V, 3), mesh.faces, frag)  # batch 2 vs 1
    with pytest.raises(ValueError, match="faces"):
        interpolate(mesh.vertices[:5], mesh.faces, frag)  # indices beyond V
    with pytest.raises(ValueError, match="faces"):
        interpolate(mesh.vertices, mesh.faces[:, :2], frag)
    with pytest.raises(TypeError, match="faces"):
        interpolate(mesh.vertices, mesh.faces.double(), frag)


def test_fragments_is_frozen(device):
    sc = load_scene("cornell_box", device=device)
    frag = rasterize_fragments(sc.mesh, sc.camera(8, 6, views=[0], device=device))
    assert isinstance(frag, Fragments) and frag.face_id.dtype == torch.int64 and frag.mask.dtype == torch.bool
    with pytest.raises(Exception):
        frag.face_id = None


def test_size_guard_refuses_huge_images_fast_and_env_var_overrides(monkeypatch, device):
    """Reliability #9: rasterize estimates its peak memory (about 330 B/pixel) before allocating."""
    import time

    from ssao_torch._checks import MEMORY_LIMIT_ENV, memory_limit
    from ssao_torch.raster import _raster_bytes

    mesh = Mesh(torch.tensor([[-1.0, -1, 0], [1, -1, 0], [0, 1, 0]], device=device),
                torch.tensor([[0, 1, 2]], device=device))
    monkeypatch.delenv(MEMORY_LIMIT_ENV, raising=False)
    huge = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 20000, 20000, device=device)
    if memory_limit(huge.device) > 2 ** 40:
        pytest.skip("more than 1 TiB allowed by default on this machine")
    t0 = time.perf_counter()
    for fn in (rasterize, rasterize_fragments):
        with pytest.raises(ValueError, match=r"^camera/mesh \(1 view\(s\) of 20000 x 20000 pixels, 1 faces\): would "
                                             r"need about .* GiB, more than the limit .* SSAO_TORCH_MAX_BYTES"):
            fn(mesh, huge)
    assert time.perf_counter() - t0 < 1.0
    assert _raster_bytes(mesh, huge, 1 << 22, gbuffer=True) > 4e8 * 300  # ~330 bytes per pixel
    # the limit is the environment's: just above the estimate passes, just below refuses
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 64, 48, device=device)
    need = _raster_bytes(mesh, cam, 1 << 22, gbuffer=True)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, str(need - 1))
    with pytest.raises(ValueError, match="camera/mesh"):
        rasterize(mesh, cam)
    monkeypatch.setenv(MEMORY_LIMIT_ENV, str(need))
    assert rasterize(mesh, cam).mask.any()
    # a graph (vertices that require grad) costs more and is estimated so
    mv = Mesh(mesh.vertices.clone().requires_grad_(), mesh.faces)
    assert _raster_bytes(mv, cam, 1 << 22, gbuffer=True) > need


def test_hostile_fragments_and_chunk_sizes_raise_typed_errors(device):
    """Reliability #9 (fuzz): Fragments check their fields; an absurd chunk_size is refused."""
    sc = load_scene("cornell_box", device=device)
    cam = sc.camera(8, 6, views=[0], device=device)
    frag = rasterize_fragments(sc.mesh, cam)
    with pytest.raises(TypeError, match=r"^fragments\.face_id: expected an integer or bool tensor"):
        Fragments(face_id=frag.face_id.double(), bary=frag.bary, mask=frag.mask)
    with pytest.raises(TypeError, match=r"^fragments\.mask: expected a bool tensor"):
        Fragments(face_id=frag.face_id, bary=frag.bary, mask=frag.mask.float())
    with pytest.raises(ValueError, match=r"^fragments\.bary: expected shape"):
        Fragments(face_id=frag.face_id, bary=frag.bary[:, :2], mask=frag.mask)
    with pytest.raises(ValueError, match=r"^chunk_size: expected an int >= 1024 and < 281474976710656"):
        rasterize(sc.mesh, cam, chunk_size=2 ** 70)


# ----------------------------------------------------------------------------------------------
# the loop oracle itself


def test_loop_oracle_has_the_fast_paths_signature_and_result_type(device):
    """rasterize_loop: rasterize's signature, a GBuffer whose every field agrees on clear pixels."""
    import inspect

    from ssao_torch.gbuffer import GBuffer
    from ssao_torch.raster import __all__ as public

    assert inspect.signature(rasterize_loop).parameters.keys() == inspect.signature(rasterize).parameters.keys()
    assert "rasterize_loop" not in public
    mesh = load_mesh(SCENE_DIR / "bunny_stanford_res2.ply", vertex_normals=True, device=device)
    F = mesh.num_faces
    fc = torch.rand(F, 3, generator=torch.Generator().manual_seed(0)).to(device)
    mesh = Mesh(mesh.vertices, mesh.faces, vertex_normals=mesh.vertex_normals, face_colors=fc)
    cam = load_scene("bunny", device=device).camera(20, 16, views=[0], device=device)
    gap = _depth_gaps_loop(mesh, cam)
    for normals in ("geometric", "vertex"):
        g, ref = rasterize(mesh, cam, normals=normals), rasterize_loop(mesh, cam, normals=normals)
        assert isinstance(ref, GBuffer) and ref.camera is cam and ref.mesh_fingerprint == g.mesh_fingerprint
        for name in ("position", "normal", "depth", "bary", "albedo"):
            a, b = getattr(g, name), getattr(ref, name)
            assert b.dtype == a.dtype and b.device == a.device and b.shape == a.shape, name
        clear = _np(ref.mask[:, 0]) & (_np(ref.bary).min(1) > 1e-7) & (gap > 1e-6)
        assert clear.sum() > 50 and (_np(g.face_id[:, 0])[clear] == _np(ref.face_id[:, 0])[clear]).all()
        for name, tol in (("position", 1e-5), ("normal", 1e-4), ("depth", 1e-5), ("albedo", 0.0)):
            a, b = (_np(getattr(x, name)).transpose(0, 2, 3, 1)[clear] for x in (g, ref))
            np.testing.assert_allclose(a, b, atol=tol, err_msg=name)
        assert torch.equal(ref.mask, ref.face_id >= 0)
        assert bool((ref.normal[~ref.mask.expand(-1, 3, -1, -1)] == 0).all())
    with pytest.raises(ValueError, match="normals"):
        rasterize_loop(mesh, cam, normals="smooth")
    with pytest.raises(ValueError, match="chunk_size"):
        rasterize_loop(mesh, cam, chunk_size=10)


@pytest.mark.parametrize("scale", [1e30, 1e-20])
def test_normals_of_huge_and_tiny_float32_scenes_are_unit_and_match_float64(scale, device):
    """Fuzz (issue #9): a float32 box scaled by 1e30 gave NaN normals on covered pixels (the edge
    cross product overflowed to inf; a 1e-20 scene underflowed to a zero normal). The edges are
    scaled by their largest component before the cross product."""
    import trimesh

    b = trimesh.creation.box()
    faces = torch.tensor(b.faces, device=device)
    out = {}
    for dt in (torch.float32, torch.float64):
        cam = Camera.look_at(tuple(scale * x for x in (0.01, 0.02, 0.03)), (0.0, 0.0, -scale), (0.0, 1.0, 0.0), 60.0,
                             16, 5, 0.05 * scale, 100.0 * scale, dtype=dt, device=device)
        v = (torch.tensor(b.vertices, dtype=torch.float64, device=device) * scale).to(dt).requires_grad_(True)
        g = rasterize(Mesh(v, faces), cam)
        cov = g.mask.expand_as(g.normal)
        assert bool(g.mask.all()) and bool(torch.isfinite(g.normal).all())
        assert float((g.normal.detach().norm(dim=1) - 1).abs().max()) < 1e-5
        (gv,) = torch.autograd.grad(g.normal[cov].sum(), v)
        assert bool(torch.isfinite(gv).all())
        out[dt] = g.normal.detach().double()
    assert float((out[torch.float32] - out[torch.float64]).detach().abs().max()) < 1e-5


def test_interpolate_of_zero_channels_is_an_empty_image(device):
    """Fuzz (issue #9): ``interpolate(torch.rand(V, 0), ...)`` raised RuntimeError (``stack expects a
    non-empty TensorList``); zero attribute channels give an empty ``(B, 0, H, W)`` tensor."""
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, 8, 6, device=device)
    tri = Mesh(torch.tensor([[-1.0, -1, 0], [1, -1, 0], [0, 1, 0]], device=device), torch.tensor([[0, 1, 2]], device=device))
    frag = rasterize_fragments(tri, cam)
    assert bool(frag.mask.any())
    for attr in (torch.rand(3, 0, device=device), torch.rand(1, 3, 0, device=device, dtype=torch.float64)):
        out = interpolate(attr, tri.faces, frag)
        assert out.shape == (1, 0, 6, 8) and out.dtype == attr.dtype


# ----------------------------------------------------------------------------------------------
# the fast path's internals: row spans and hierarchical-z culling (issue 14)


def _screen_setup(mesh, cam):
    from ssao_torch import raster

    clip = raster._clip_coords(mesh, cam)
    tri, face = raster._near_clip(clip[0], mesh.faces)
    return raster._setup(tri, face, cam.height, cam.width)


def test_row_spans_cover_exactly_the_pixels_the_edge_functions_accept(device):
    """The span search (one searchsorted per window row and edge) must accept exactly the pixel
    centres of the documented per-pixel rule ``E = A·(py − ya) − B·(px − xa) > thr`` (thr the
    largest negative double on top-left edges, else 0), evaluated here pixel by pixel in numpy,
    on triangles whose vertices lie on pixel centres and corners (many exact ties), small ones
    (one window) and large ones (tiles), with small chunks."""
    from ssao_torch import raster

    W, H = 80, 64
    cam = _ident_camera(W, H, device=device)
    g = np.random.default_rng(3)
    pts = []
    for _ in range(120):  # small triangles, vertices on the half-pixel grid
        c = g.integers(0, 2 * W, 2) / 2.0
        pts.append([c + g.integers(-12, 13, 2) / 2.0 for _ in range(3)])
    for _ in range(12):  # large ones (bbox > 32: tiles), some off screen in part
        pts.append([g.integers(-20, 2 * W + 40, 2) / 2.0 * np.array([1.0, H / W]) * 2 for _ in range(3)])
    verts = [_pix_to_view(float(p[0]), float(p[1]), W, H) for tri in pts for p in tri]
    mesh = Mesh(torch.tensor(verts, dtype=torch.float64, device=device),
                torch.arange(3 * len(pts), device=device).reshape(-1, 3))
    S = _screen_setup(mesh, cam)
    got = torch.cat([(t * H + row) * W + col for t, col, row in raster._fragments(S, H, W, 1024)])
    got = set(torch.unique(got).cpu().tolist())
    ct = S["ctab"].cpu().numpy().T.reshape(-1, 3, 4)  # (T, edge, (A, B, xa, ya))
    A, B, xa, ya = (ct[:, :, k][:, :, None, None] for k in range(4))
    thr = np.where((B < 0) | ((B == 0) & (A > 0)), -np.nextafter(0.0, 1.0), 0.0)
    py, px = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    inside = ((A * (py - ya) - B * (px - xa)) > thr).all(1)  # (T, H, W)
    want = set(np.flatnonzero(inside.reshape(-1)).tolist())
    assert got == want
    on_edge = (np.abs(A * (py - ya) - B * (px - xa)) == 0).any(1) & inside
    assert int(on_edge.sum()) > 50  # the ties are really exercised
    assert int((S["j1"] - S["j0"]).max()) > 32  # and the tiles


def test_hierarchical_z_culling_leaves_the_z_buffer_unchanged(monkeypatch, device):
    """Windows skipped by the hierarchical z test must not change the resolved buffer: a
    screen-filling quad slanted in depth (near on the left: drawn first, it hides what lies behind
    it but not the triangles in front of its far side, which come later in the nearest-first
    order), a flat back quad, a soup of small, nearly flat triangles at depths 2..5, and exact
    duplicates (z-fighting: the lower face id must still win), resolved with and without culling."""
    from ssao_torch import raster

    W, H = 96, 72
    cam = _ident_camera(W, H, device=device)
    soup = _random_soup(300, seed=5, device=device)
    v = soup.vertices.clone()
    r = torch.rand(300, 4, generator=torch.Generator().manual_seed(1), dtype=v.dtype).to(device)
    v[:, 2] = (-2.0 - 3.0 * r[:, :1] - 0.05 * r[:, 1:]).reshape(-1)  # each triangle near one depth
    corners = [(-3, -3), (W + 3, -3), (W + 3, H + 3), (-3, H + 3)]
    slanted = [_pix_to_view(c, rr, W, H, -2.0 - 3.0 * (c > 0)) for c, rr in corners]  # depth 2 → 5
    back = [_pix_to_view(c, rr, W, H, -5.5) for c, rr in corners]
    quads = torch.tensor(slanted + back, dtype=v.dtype, device=device)
    q = torch.tensor([[0, 1, 2], [0, 2, 3]], device=device)
    faces = torch.cat([q, q + 4, soup.faces + 8, soup.faces[:40] + 8])  # 0..3 quads, 4..303 soup, 304.. dups
    mesh = Mesh(torch.cat([quads, v]), faces)
    S = _screen_setup(mesh, cam)
    culled = []
    occluded = raster._occluded
    monkeypatch.setattr(raster, "_occluded", lambda *a: culled.append(int(occluded(*a).sum())) or occluded(*a))
    with_hiz = raster._zbuffer(S, H, W, 1024, device)
    monkeypatch.setattr(raster, "_FBLOCK", 100)  # the per-fragment passes in many small row blocks (CPU)
    assert torch.equal(raster._zbuffer(S, H, W, 1024, device), with_hiz)
    monkeypatch.setattr(raster, "_HIZ_ROUNDS", (1.0,))
    without = raster._zbuffer(S, H, W, 1024, device)
    assert torch.equal(with_hiz, without)
    assert sum(culled) > 100  # the culling really skipped windows
    ids = with_hiz[with_hiz >= 0]
    assert int((ids < 2).sum()) > 0 and int((ids >= 4).sum()) > 0  # the slanted quad and soup in front of it
    assert int((ids >= 304).sum()) == 0  # duplicates never beat their lower-id originals
