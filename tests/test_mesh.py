import pytest
import torch

import ssao_torch as st
from ssao_torch import Mesh, ground_plane, load_mesh, merge_meshes
from ssao_torch.scenes import SCENE_DIR


def test_load_bundled_meshes_and_attribution():
    m = load_mesh(SCENE_DIR / "cornell_box_original.ply")
    assert m.faces.dtype == torch.int64 and m.vertices.shape == (28, 3) and m.faces.shape == (36, 3)
    attribution = (SCENE_DIR / "ATTRIBUTION.md").read_text()
    for author in ("Dabrović", "Turk", "McGuire", "Wig42"):
        assert author in attribution


def test_load_obj_and_scene_flattening(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    scene = trimesh.Scene()
    scene.add_geometry(a, transform=trimesh.transformations.translation_matrix([5.0, 0, 0]))
    scene.add_geometry(b)
    path = tmp_path / "two.glb"
    scene.export(path)
    m = load_mesh(path)
    assert m.num_faces == 24
    # the translated copy is really translated
    assert m.vertices[:, 0].max() > 5.0 and m.vertices[:, 0].min() < -0.4
    obj = tmp_path / "box.obj"
    a.export(obj)
    assert load_mesh(obj, vertex_normals=True).vertex_normals.shape[1] == 3


def test_load_errors_name_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        load_mesh(tmp_path / "nope.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat garbage\n")
    with pytest.raises(ValueError, match="bad.ply"):
        load_mesh(bad)
    empty = tmp_path / "empty.obj"
    empty.write_text("# nothing\n")
    with pytest.raises(ValueError, match="empty.obj"):
        load_mesh(empty)


def test_mesh_validation():
    v = torch.zeros(3, 3)
    with pytest.raises(ValueError, match="faces"):
        Mesh(v, torch.tensor([[0, 1, 3]]))
    with pytest.raises(TypeError, match="faces"):
        Mesh(v, torch.tensor([[0.0, 1.0, 2.0]]))
    with pytest.raises(ValueError, match="vertices"):
        Mesh(torch.zeros(3, 2), torch.tensor([[0, 1, 2]]))
    with pytest.raises(ValueError, match="non-empty"):
        Mesh(v, torch.zeros(0, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match="finite"):
        Mesh(torch.full((3, 3), float("nan")), torch.tensor([[0, 1, 2]]))


def test_ground_plane_and_merge():
    m = st.load_scene("bunny").mesh  # bunny + ground (16301 + 2 faces)
    assert m.num_faces == 16303
    bunny = load_mesh(SCENE_DIR / "bunny_stanford_res2.ply")
    g = ground_plane(bunny, 0.0334)
    assert torch.allclose(g.vertices[:, 1], torch.full((4,), 0.0334))
    n = g.face_normals()
    assert torch.allclose(n[:, 1].abs(), torch.ones(2))
    merged = merge_meshes([bunny, g])
    assert int(merged.faces.max()) == bunny.num_vertices + 3
    with pytest.raises(ValueError, match="axis"):
        ground_plane(bunny, 0.0, axis="w")


def test_content_hash_changes_with_geometry():
    m = load_mesh(SCENE_DIR / "cornell_box_original.ply")
    v = m.vertices.clone()
    v[0, 0] += 1e-3
    assert m.content_hash() == load_mesh(SCENE_DIR / "cornell_box_original.ply").content_hash()
    assert m.content_hash() != Mesh(v, m.faces).content_hash()


def test_check_mesh_names_its_argument():
    from ssao_torch.mesh import check_mesh

    m = Mesh(torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), torch.tensor([[0, 1, 2]]))
    assert check_mesh(m) is m
    with pytest.raises(TypeError, match=r"^mesh: expected a ssao_torch.Mesh, got str"):
        check_mesh("bunny.ply")
    with pytest.raises(TypeError, match=r"^other: expected a ssao_torch.Mesh, got NoneType"):
        check_mesh(None, "other")
