"""The G-buffer's record of its mesh (:func:`ssao_torch.gbuffer.mesh_fingerprint`) and the
reference's refusal of another mesh (reliability issue #9, item 1)."""
from __future__ import annotations

import time

import pytest
import torch

from ssao_torch import Camera, GBuffer, Mesh
from ssao_torch.gbuffer import mesh_fingerprint
from ssao_torch.raster import rasterize


def _quad_mesh(z: float = 0.0, dtype=torch.float32) -> Mesh:
    v = torch.tensor([[-1.0, -1.0, z], [1.0, -1.0, z], [1.0, 1.0, z], [-1.0, 1.0, z]], dtype=dtype)
    return Mesh(v, torch.tensor([[0, 1, 2], [0, 2, 3]]))


def _cam(B: int = 1, W: int = 8, H: int = 6, dtype=torch.float32) -> Camera:
    eye = torch.tensor([[0.0, 0.0, 3.0]], dtype=dtype).expand(B, 3)
    return Camera.look_at(eye, (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), 60.0, W, H, dtype=dtype)


def _grid(k: int) -> Mesh:
    t = torch.linspace(-1, 1, k + 1)
    X, Y = torch.meshgrid(t, t, indexing="xy")
    v = torch.stack([X.reshape(-1), Y.reshape(-1), torch.zeros((k + 1) ** 2)], 1)
    i = torch.arange(k)
    a = (i[None, :] + i[:, None] * (k + 1)).reshape(-1)
    f = torch.cat([torch.stack([a, a + 1, a + k + 2], 1), torch.stack([a, a + k + 2, a + k + 1], 1)])
    return Mesh(v, f)


def test_rasterize_records_the_mesh_fingerprint():
    mesh = _quad_mesh()
    gb = rasterize(mesh, _cam())
    assert gb.mesh_fingerprint == mesh_fingerprint(mesh)
    assert gb.mesh_fingerprint.startswith("V=4,F=2,")


def test_fingerprint_tells_meshes_apart_and_ignores_float64_copies():
    mesh = _grid(20)
    fp = mesh_fingerprint(mesh)
    assert mesh_fingerprint(mesh.to(dtype=torch.float64)) == fp  # float32 bits of the same values
    assert mesh_fingerprint(Mesh(mesh.vertices.clone(), mesh.faces.clone())) == fp  # another object
    v = mesh.vertices.clone()
    v[123, 1] = torch.nextafter(v[123, 1], torch.tensor(2.0))  # one ulp of one coordinate
    assert mesh_fingerprint(Mesh(v, mesh.faces)) != fp
    f = mesh.faces.clone()
    f[[5, 6]] = f[[6, 5]]  # the same faces, two of them swapped
    assert mesh_fingerprint(Mesh(mesh.vertices, f)) != fp
    f = mesh.faces.clone()
    f[7, 0], f[7, 1] = mesh.faces[7, 1], mesh.faces[7, 0]  # one face's winding
    assert mesh_fingerprint(Mesh(mesh.vertices, f)) != fp
    assert mesh_fingerprint(Mesh(mesh.vertices, mesh.faces[:-1])) != fp


def test_fingerprint_is_cached_and_follows_in_place_edits():
    mesh = _grid(10)
    fp = mesh_fingerprint(mesh)
    assert mesh_fingerprint(mesh) is fp  # cached on the object
    with torch.no_grad():
        mesh.vertices[0, 0] += 0.5  # an in-place edit bumps the version counter: recomputed
    assert mesh_fingerprint(mesh) != fp


def test_fingerprint_is_cheap_for_a_million_faces():
    v = torch.rand(500_000, 3)
    f = torch.randint(0, 500_000, (1_000_000, 3))
    mesh = Mesh(v, f)
    t0 = time.perf_counter()
    mesh_fingerprint(mesh)
    assert time.perf_counter() - t0 < 2.0  # ~0.06 s on one core; generous for a loaded CI machine


def test_fingerprint_survives_indexing_to_and_cat():
    mesh = _quad_mesh()
    gb = rasterize(mesh, _cam(B=3))
    fp = gb.mesh_fingerprint
    assert gb[1].mesh_fingerprint == fp and gb[0:2].mesh_fingerprint == fp and gb[-1].mesh_fingerprint == fp
    assert gb[1].position.shape[0] == 1
    assert gb.to(dtype=torch.float64).mesh_fingerprint == fp
    assert gb.to(dtype=torch.float64).position.dtype == torch.float64
    assert GBuffer.cat([gb[0], gb[1:]]).mesh_fingerprint == fp
    other = rasterize(_quad_mesh(z=0.5), _cam())
    assert GBuffer.cat([gb[0], other]).mesh_fingerprint is None  # mixed meshes: unknown
    with pytest.raises(TypeError, match="mesh_fingerprint"):
        GBuffer(**{**{k: getattr(gb, k) for k in ("position", "normal", "depth", "mask", "face_id", "bary")},
                   "mesh_fingerprint": 1234})


def test_reference_refuses_another_mesh_and_accepts_hand_built_buffers():
    from ssao_torch.reference import embree_gbuffer, reference_ao

    mesh = _quad_mesh()
    cam = _cam()
    gb = rasterize(mesh, cam)
    ref = reference_ao(mesh, gb, 1.0, spp=8)  # its own mesh: fine
    assert ref.shape == (1, 1, 6, 8)
    moved = _quad_mesh(z=0.25)  # same counts, other vertices
    with pytest.raises(ValueError, match=r"^mesh: expected the mesh the G-buffer was rasterized from"):
        reference_ao(moved, gb, 1.0, spp=8)
    bigger = Mesh(torch.cat([mesh.vertices, torch.tensor([[0.0, 0.0, 5.0]])]),
                  torch.cat([mesh.faces, torch.tensor([[0, 1, 4]])]))
    with pytest.raises(ValueError, match=r"^mesh: .*V=5,F=3"):
        reference_ao(bigger, gb, 1.0, spp=8)
    # a buffer built by hand (no fingerprint) is not checked
    hand = GBuffer(**{k: getattr(gb, k) for k in ("position", "normal", "depth", "mask", "face_id", "bary", "camera")})
    assert hand.mesh_fingerprint is None
    reference_ao(moved, hand, 1.0, spp=8)
    # the ray-cast G-buffer records its mesh too
    eg = embree_gbuffer(mesh, cam)
    assert eg.mesh_fingerprint == gb.mesh_fingerprint
    with pytest.raises(ValueError, match="mesh"):
        reference_ao(moved, eg, 1.0, spp=8)
