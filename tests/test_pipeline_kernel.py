"""End to end through the CLI with a learned-kernel config (``fit.params`` with ``"kernel"`` and
``"weights"``, Adam, a few steps): params.json holds the kernel/weights → ``evaluate --params``
gives params.json's metrics → ``export`` bakes them → ``verify`` passes on the real OpenGL driver
(no mock, as in tests/test_export.py). Tiny images (32×24), 16 spp, S = 8."""
from __future__ import annotations

import json

import pytest
import torch

from ssao_torch.cli import main
from ssao_torch.settings import SSAOSettings


def _config(folder, *, name="kernel_tiny", steps=4, pattern="fibonacci", optimizer="adam", guard=None) -> str:
    guard_line = "" if guard is None else f"guard_band = {guard}\n"
    p = folder / f"{name}.toml"
    p.write_text(f'name = "{name}"\nseed = 0\n[data]\nwidth = 32\nheight = 24\n{guard_line}[[data.scenes]]\n'
                 f'scene = "cornell_box"\ntrain_views = [0, 1]\ntest_views = [3]\n'
                 f'[reference]\ndistance = 0.1\nspp = 16\nseed = 0\ncache_dir = "{folder / "cache"}"\n'
                 f'[ssao]\nsamples = 8\nkernel_pattern = "{pattern}"\nblur = "box4x4"\n'
                 f'[fit]\noptimizer = "{optimizer}"\nsteps = {steps}\nlr = 0.05\nloss = "l1"\nlookup = "nearest"\n'
                 f'params = ["radius", "bias", "power", "kernel", "weights"]\ncheckpoint_every = 100\n'
                 )
    return str(p)


@pytest.fixture(scope="module")
def kernel_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("kernel")
    run = root / "run"
    assert main(["fit", "--config", _config(root), "--out", str(run)]) == 0
    return root, run, json.loads((run / "params.json").read_text())


def test_learned_kernel_params_json(kernel_run):
    _, run, p = kernel_run
    f = p["fitted"]
    assert p["estimator"] == "ssao" and p["ssao"]["kernel_pattern"] == "fibonacci"
    assert f["fitted_parameters"] == ["radius", "bias", "power", "kernel", "weights"]
    k, w = torch.tensor(f["kernel"], dtype=torch.float64), torch.tensor(f["weights"], dtype=torch.float64)
    assert k.shape == (8, 3) and w.shape == (8,)
    assert bool((k.norm(dim=1) < 1).all()) and bool((k[:, 2] > 0).all()) and bool((w > 0).all())
    start = SSAOSettings(samples=8, kernel_pattern="fibonacci").kernel_tensor(dtype=torch.float64)
    assert float((k - start).abs().max()) > 1e-4  # the kernel moved from its start pattern
    assert "kernel" not in p["baseline"]
    assert (run / "kernel.png").is_file() and "kernel.png" in (run / "report.md").read_text()


def test_learned_kernel_evaluate_params_reproduces_the_run_metrics(kernel_run):
    root, run, p = kernel_run
    out = root / "eval"
    assert main(["evaluate", "--params", str(run), "--views", "3", "--out", str(out)]) == 0
    doc = json.loads(next(out.glob("*_evaluate.json")).read_text())
    assert doc["views"][0]["mae"] == pytest.approx(p["metrics"]["fitted"]["test"]["mae"], rel=1e-5, abs=1e-7)
    assert len(doc["values"]["kernel"]) == 8
    # the kernel matters: the same scalars with the start pattern give another error
    q = dict(p)
    q["fitted"] = {k: v for k, v in p["fitted"].items() if k not in ("kernel", "weights")}
    alt = root / "alt"
    alt.mkdir()
    (alt / "params.json").write_text(json.dumps(q))
    assert main(["evaluate", "--params", str(alt), "--views", "3", "--out", str(root / "eval_alt")]) == 0
    doc2 = json.loads(next((root / "eval_alt").glob("*_evaluate.json")).read_text())
    assert doc2["views"][0]["mae"] != pytest.approx(doc["views"][0]["mae"], rel=1e-6, abs=1e-9)


def test_learned_kernel_bad_params_file_is_one_line_error(kernel_run, tmp_path, capsys):
    _, run, p = kernel_run
    q = json.loads(json.dumps(p))
    q["fitted"]["kernel"][2] = [0.0, 0.0, -0.5]  # below the hemisphere
    (tmp_path / "params.json").write_text(json.dumps(q))
    capsys.readouterr()
    assert main(["evaluate", "--params", str(tmp_path), "--views", "3"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ssao-torch: error:") and "--params: fitted.kernel" in err and "hemisphere" in err


def test_learned_kernel_export_and_verify_on_the_real_driver(kernel_run, capsys):
    root, run, p = kernel_run
    exp = root / "export"
    assert main(["export", str(run), "--out", str(exp)]) == 0
    doc = json.loads((exp / "settings.json").read_text())
    assert doc["settings"]["kernel_pattern"] == "learned"
    frag = (exp / "ssao.frag").read_text()
    assert "weights" in frag
    capsys.readouterr()
    rc = main(["verify", str(exp), "--scene", "cornell_box", "--views", "0", "3", "--width", "32", "--height", "24"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "PASSED" in out
