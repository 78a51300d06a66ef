import json

import numpy as np
from PIL import Image

from ssao_torch.cli import main

SMALL = ["--scene", "cornell_box", "--width", "32", "--height", "24", "--views", "2"]


def test_gbuffer_ssao_reference_shade_write_their_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the config's reference cache is relative to the working directory
    assert main(["gbuffer", *SMALL, "--out", "gb"]) == 0
    depth = np.asarray(Image.open(tmp_path / "gb" / "cornell_box_view2_depth.png"))
    assert depth.shape == (24, 32, 3) and depth.max() > depth.min()
    assert main(["ssao", *SMALL, "--preset", "long", "--out", "ao"]) == 0
    ao = np.asarray(Image.open(tmp_path / "ao" / "cornell_box_view2_ssao_long.png"))
    assert ao.shape == (24, 32) and ao.min() < 255  # the box's corners are occluded
    assert main(["reference", *SMALL, "--spp", "16", "--out", "ref"]) == 0
    assert (tmp_path / "ref" / "cornell_box_reference_view2.png").is_file()  # named by camera index
    npz = np.load(tmp_path / "ref" / "cornell_box_reference.npz")
    assert {"ao", "stderr"} <= set(npz.files)
    meta = json.loads((tmp_path / "ref" / "cornell_box_reference.json").read_text())
    assert meta["spp"] == 16
    assert main(["shade", *SMALL, "--lights", "8", "--out", "sh"]) == 0
    assert (tmp_path / "sh" / "cornell_box_view2_shaded.png").is_file()


def test_bad_input_is_an_error_exit_not_a_traceback(tmp_path, capsys):
    assert main(["gbuffer", "--scene", "no_such_scene", "--out", str(tmp_path)]) == 2
    assert main(["gbuffer", "--config", "no_such_config", "--out", str(tmp_path)]) == 2


def test_figures_subcommand_renders_every_figure(tmp_path):
    assert main(["figures", "--out", str(tmp_path), "--width", "64", "--height", "48"]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    for stem in ("fig1_short_range", "fig2_medium_range", "fig3_long_range", "fig4_range_check_v1",
                 "fig5_range_check_v2", "fig6_shaded_128_lights", "kernel_hemisphere_vs_sphere", "blurs", "temporal"):
        assert f"{stem}.png" in names
    stats = json.loads((tmp_path / "figures.json").read_text())
    # the report's remark: sphere sampling leaves flat walls far more occluded than the hemisphere
    assert stats["mean_ao_flat_sphere_bias0"] < stats["mean_ao_flat_hemisphere_bias0"]
