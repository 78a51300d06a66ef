import pytest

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
