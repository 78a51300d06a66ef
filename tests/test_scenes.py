import json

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


# ------------------------------------------------------------------------------ reliability (#9)
CAM = "[[cameras]]\neye = [0.0, 1.0, 3.9]\ntarget = [0.0, 1.0, 0.0]\nup = [0.0, 1.0, 0.0]\nfov_y = 39.3\n"


def _scene(tmp_path, head: str, cams: str = CAM, fname: str = "s.toml"):
    p = tmp_path / fname
    p.write_text(f'mesh = "{st.scenes.SCENE_DIR}/cornell_box_original.ply"\nscale = 1.99\n{head}\n{cams}')
    return p


@pytest.mark.parametrize("name", ["../../evil", "/abs/evil", "a/b", "..", "", ".x", "C:evil", "a\\b"])
def test_scene_name_must_be_a_file_name_stem(tmp_path, name):
    p = _scene(tmp_path, f"name = {json.dumps(name)}")
    with pytest.raises(ValueError, match="name: expected a file-name stem") as e:
        st.load_scene(p)
    assert str(p) in str(e.value)
    with pytest.raises(ValueError, match="name: expected a string"):
        st.load_scene(_scene(tmp_path, "name = 3", fname="n.toml"))
    assert st.load_scene(_scene(tmp_path, 'name = "box 2"', fname="ok.toml")).name == "box 2"
    assert st.load_scene(_scene(tmp_path, "", fname="default_stem.toml")).name == "default_stem"


@pytest.mark.parametrize("name", ["../scenes/bunny", "../../ssao_torch/data/scenes/bunny", "/abs/evil", ""])
def test_bundled_scene_names_cannot_leave_the_scene_folder(name):
    with pytest.raises(FileNotFoundError, match="neither a scene file nor a bundled scene"):
        st.load_scene(name)


@pytest.mark.parametrize("head,cams,needle", [
    ("scale = inf", CAM, "scale: expected a finite number"),
    ("near = 1.0\nfar = 0.5", CAM, "near/far: expected near < far"),
    ("far = nan", CAM, "far: expected a finite number"),
    ("", CAM.replace("fov_y = 39.3", "fov_y = 180.0"), r"cameras\[0\].fov_y: expected < 180"),
    ("", CAM.replace("eye = [0.0, 1.0, 3.9]", "eye = [0.0, inf, 3.9]"), r"cameras\[0\].eye"),
    ("", "cameras = [1]", r"cameras\[0\]: expected a \[\[cameras\]\] table"),
    ("ground = 3", CAM, r"ground: expected a \[ground\] table"),
])
def test_scene_numbers_and_tables_are_validated(tmp_path, head, cams, needle):
    src = (tmp_path / "s.toml")
    src.write_text(f'mesh = "{st.scenes.SCENE_DIR}/cornell_box_original.ply"\n'
                   + ("" if "scale" in head else "scale = 1.99\n") + f"{head}\n{cams}")
    with pytest.raises(ValueError, match=needle) as e:
        st.load_scene(src)
    assert str(src) in str(e.value)


def test_missing_mesh_names_the_scene_file(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text(f'mesh = "nowhere.ply"\nscale = 1.0\n{CAM}')
    with pytest.raises(FileNotFoundError, match="mesh") as e:
        st.load_scene(p)
    assert str(p.resolve()) in str(e.value)


def test_edited_scene_file_is_read_again(tmp_path):
    import os

    p = _scene(tmp_path, 'name = "first"')
    assert st.load_scene(p).name == "first"
    p.write_text(p.read_text().replace('"first"', '"second"'))
    os.utime(p, ns=(p.stat().st_atime_ns, p.stat().st_mtime_ns + 10 ** 9))
    assert st.load_scene(p).name == "second"
