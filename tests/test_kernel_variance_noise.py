"""experiments/noise_fit.py and ``kernel_variance.py --learn-noise`` (issue 12's noise-tile
measurement): the angle parametrisation, the start equals the configured tile, the patches are
restored, and a tiny run fits and records the tile."""
import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def kv():
    return _load("kernel_variance")


@pytest.fixture(scope="module")
def nf(kv):
    return sys.modules["noise_fit"]


def test_angles_round_trip_to_the_normalised_tile(nf):
    from ssao_torch.kernel import noise_tile

    n0 = noise_tile(3, dtype=torch.float64)
    t = nf.decode_noise(nf.encode_noise(n0))
    unit = n0 / n0.norm(dim=-1, keepdim=True)
    assert t.shape == (4, 4, 3) and torch.allclose(t, unit, atol=1e-12)
    with pytest.raises(ValueError, match="noise"):
        nf.encode_noise(torch.zeros(4, 4))


def test_start_renders_the_configured_tile_and_patches_are_restored(nf):
    from ssao_torch.fit import model, optimizers
    from ssao_torch.fit.config import CONFIG_DIR, load_config
    from ssao_torch.fit.dataset import build_dataset
    from ssao_torch.fit.model import render
    from ssao_torch.fit.params import ParamSpace

    cfg = load_config(CONFIG_DIR / "cornell_box_long.toml").replace(
        data={"width": 16, "height": 12}, reference={"spp": 2, "cache_dir": ""},
        ssao={"samples": 8}, fit={"params": ["radius", "kernel"], "init_grid": False})
    data = build_dataset(cfg)
    base = ParamSpace.from_config(cfg)
    sp = nf.NoiseParamSpace.from_config(cfg)
    assert sp.size == base.size + 16 and sp.fitted[-1] == "noise"
    th = sp.theta0(dtype=torch.float64)
    old = (optimizers.space_from_config, model.ParamSpace)
    with nf.fitting_noise():
        assert optimizers.space_from_config(cfg).size == sp.size
        v = sp.values(th)
        a = render(v, data.train.to(dtype=torch.float64), cfg, tau=0.0, lookup="nearest")
    assert (optimizers.space_from_config, model.ParamSpace) == old
    b = render(base.values(th[:base.size]), data.train.to(dtype=torch.float64), cfg, tau=0.0, lookup="nearest")
    assert torch.allclose(a, b, atol=1e-9)


def test_learn_noise_run_records_a_fitted_tile(kv, tmp_path):
    out = tmp_path / "kv.jsonl"
    args = ["--out", str(out), "--validate", "--scenes", "cornell_box", "--distances", "long", "--samples", "4",
            "--learn-samples", "4", "--seeds", "1", "--patterns", "fibonacci_cosine", "--learn-steps", "3",
            "--learn-polish", "1", "--steps", "1", "--width", "24", "--height", "16", "--spp", "4",
            "--cache-dir", str(tmp_path / "cache"), "--threads", "1", "--learn-noise"]
    assert kv.main(args) == 0
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    ln = [r for r in rows if r["kind"] == "learned"]
    assert len(ln) == 1 and ln[0]["recipe"].endswith("+polish1+noise") and ln[0]["split"] == "validate"
    n = torch.tensor(ln[0]["noise"])
    assert n.shape == (4, 4, 3) and torch.allclose(n.norm(dim=-1), torch.ones(4, 4), atol=1e-6)
    assert bool((n[..., 2] == 0).all())
    assert "+noise" in kv.select(out)
    # the same recipe without the tile: the paired table of experiments/noise_fit.py
    assert kv.main([x for x in args if x != "--learn-noise"]) == 0
    nf = sys.modules["noise_fit"]
    t = nf.paired(out)
    assert "| 0 | " in t and "paired difference" in t and "+polish1`" in t
