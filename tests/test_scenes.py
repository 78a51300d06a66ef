import pytest
import torch

import ssao_torch as st


def test_bundled_scenes_load_with_at_least_four_views():
    names = st.bundled_scenes()
    assert {"sponza", "bunny", "cornell_box", "living_room"} <= set(names)
    for n in ("bunny", "cornell_box"):
        s = st.load_scene(n)
        assert len(s.cameras) >= 4 and s.scale > 0
        cam = s.camera(16, 12)
        assert cam.batch_size == len(s.cameras) and (cam.width, cam.height) == (16, 12)


def test_scene_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nosuch"):
        st.load_scene("nosuch")
    p = tmp_path / "s.toml"
    p.write_text('mesh = "x.ply"\nscale = 1.0\ncolour = 3\n[[cameras]]\neye=[0,0,1]\ntarget=[0,0,0]\nup=[0,1,0]\nfov_y=40\n')
    with pytest.raises(ValueError, match="colour"):
        st.load_scene(p)
    src = (st.scenes.SCENE_DIR / "cornell_box.toml").read_text().replace('mesh = "cornell_box_original.ply"',
                                                                        f'mesh = "{st.scenes.SCENE_DIR}/cornell_box_original.ply"')
    p.write_text(src.replace("fov_y = 39.3", "fov_y = 'wide'", 1))
    with pytest.raises(ValueError, match=r"cameras\[0\].fov_y"):
        st.load_scene(p)
    with pytest.raises(ValueError, match="views"):
        st.load_scene("cornell_box").camera(8, 8, views=[7])


def test_material_gives_face_colours_and_ground_albedo(tmp_path):
    s = st.load_scene("bunny")
    fc = s.mesh.face_colors
    assert fc is not None and fc.shape == (s.mesh.num_faces, 3)
    assert torch.allclose(fc[-2:], torch.full((2, 3), 0.5))          # the ground plane
    assert torch.allclose(fc[0], torch.tensor([0.80, 0.74, 0.66]))
    src = (st.scenes.SCENE_DIR / "cornell_box.toml").read_text().replace(
        'mesh = "cornell_box_original.ply"', f'mesh = "{st.scenes.SCENE_DIR}/cornell_box_original.ply"')
    p = tmp_path / "c.toml"
    p.write_text(src.replace("[[cameras]]", "[material]\nalbedo = 0.7\n[[material.groups]]\nfaces = [0, 99]\n"
                             "albedo = [1.0, 0.0, 0.0]\n\n[[cameras]]", 1))
    with pytest.raises(ValueError, match="groups"):
        st.load_scene(p)
