import numpy as np
import pytest
import torch
from PIL import Image

from ssao_torch.images import depth_to_rgb, heatmap, hstack, normal_to_rgb, save_png, to_uint8


def test_save_png_roundtrip_float_and_uint8(tmp_path):
    g = torch.Generator().manual_seed(0)
    img = torch.rand(3, 5, 7, generator=g)
    p = save_png(img, tmp_path / "a.png")
    arr = np.asarray(Image.open(p))
    assert arr.shape == (5, 7, 3)
    assert np.array_equal(arr, (img.clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(1, 2, 0).numpy())
    u8 = torch.from_numpy(arr.copy()).permute(2, 0, 1)
    assert np.array_equal(np.asarray(Image.open(save_png(u8, tmp_path / "b.png"))), arr)
    assert to_uint8(torch.zeros(4, 6)).shape == (4, 6)


def test_save_png_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="img"):
        save_png(torch.rand(2, 5, 7), tmp_path / "bad.png")
    nan = torch.rand(3, 2, 2)
    nan[0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        save_png(nan, tmp_path / "nan.png")
    with pytest.raises(TypeError, match="img"):
        save_png(np.zeros((3, 3)), tmp_path / "np.png")


def test_visualisations_keep_background_black():
    mask = torch.zeros(1, 4, 4, dtype=torch.bool)
    mask[0, 1:3, 1:3] = True
    depth = torch.where(mask, torch.rand(1, 4, 4) + 1.0, torch.zeros(()))
    rgb = depth_to_rgb(depth, mask)
    assert rgb.shape == (3, 4, 4) and float(rgb[:, ~mask[0]].abs().max()) == 0.0 and float(rgb[:, mask[0]].min()) > 0
    n = torch.zeros(3, 4, 4)
    n[2] = 1.0
    assert torch.allclose(normal_to_rgb(n, mask)[:, 1, 1], torch.tensor([0.5, 0.5, 1.0]))
    assert heatmap(torch.rand(4, 4)).shape == (3, 4, 4)
    assert hstack([torch.rand(4, 4), torch.rand(3, 4, 5)], gap=1).shape == (3, 4, 10)
    with pytest.raises(ValueError, match="height"):
        hstack([torch.rand(4, 4), torch.rand(3, 5, 5)])


def test_visualisation_bad_input():
    mask = torch.ones(1, 4, 4, dtype=torch.bool)
    nan = torch.full((1, 4, 4), float("nan"))
    with pytest.raises(ValueError, match="depth"):
        depth_to_rgb(nan, mask)
    with pytest.raises(ValueError, match="depth/mask"):
        depth_to_rgb(torch.ones(1, 4, 4), torch.ones(1, 4, 5, dtype=torch.bool))
    with pytest.raises(ValueError, match="images"):
        hstack([])


# ------------------------------------------------------------------------------ reliability (#9)
def test_save_png_is_atomic(tmp_path, monkeypatch):
    """A failed or interrupted write leaves the previous file and no temporary file behind; the
    format does not depend on the suffix."""
    img = torch.rand(3, 4, 5, generator=torch.Generator().manual_seed(1))
    p = save_png(img, tmp_path / "sub" / "a.png")
    good = p.read_bytes()
    assert sorted(x.name for x in p.parent.iterdir()) == ["a.png"]

    def boom(self, fp, *a, **k):
        with open(fp, "wb") as fh:
            fh.write(b"half a png")
        raise KeyboardInterrupt

    monkeypatch.setattr(Image.Image, "save", boom)
    with pytest.raises(KeyboardInterrupt):
        save_png(torch.zeros(3, 4, 5), p)
    assert p.read_bytes() == good and sorted(x.name for x in p.parent.iterdir()) == ["a.png"]
    monkeypatch.undo()
    q = save_png(img, tmp_path / "no_suffix")
    assert Image.open(q).format == "PNG"


def test_save_png_validates_before_creating_anything(tmp_path):
    nan = torch.full((3, 2, 2), float("nan"))
    with pytest.raises(ValueError, match="non-finite"):
        save_png(nan, tmp_path / "new" / "x.png")
    assert not (tmp_path / "new").exists()
