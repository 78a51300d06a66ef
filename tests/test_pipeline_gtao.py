"""End to end through the CLI with a GTAO config (``[ssao] method = "gtao"``): fit → params.json
(estimator gtao) → ``evaluate --params`` / ``ssao --params`` → ``export`` → ``verify`` on the real
OpenGL driver (no mock: without a GL context the verify test fails naming what to install, as in
tests/test_export.py); and a guard-band fit (``[data] guard_band``) whose test MAE differs from the
same fit without it. Tiny images (32×24), 16 spp, a few Adam steps."""
from __future__ import annotations

import json

import pytest

from ssao_torch.cli import main

GTAO_EXTRA = """[ssao]
method = "gtao"
blur = "none"
[gtao]
quality = "medium"
[fit]
optimizer = "adam"
steps = {steps}
lr = 0.1
loss = "l1"
params = ["radius", "falloff_range", "final_value_power"]
lookup = "nearest"
tau_start = 0.01
tau_end = 0.001
checkpoint_every = 100
"""


def _config(folder, *, name="gtao_tiny", steps=4, guard=None, method="gtao", scene="cornell_box",
            train="[0, 1]", test="[3]") -> str:
    data_extra = "" if guard is None else f"guard_band = {guard}\n"
    body = (f'name = "{name}"\nseed = 0\n[data]\nwidth = 32\nheight = 24\n{data_extra}[[data.scenes]]\n'
            f'scene = "{scene}"\ntrain_views = {train}\ntest_views = {test}\n'
            f'[reference]\ndistance = 0.1\nspp = 16\nseed = 0\ncache_dir = "{folder / "cache"}"\n')
    if method == "gtao":
        body += GTAO_EXTRA.format(steps=steps)
    else:
        body += ('[ssao]\nsamples = 8\nblur = "none"\n[fit]\noptimizer = "adam"\n'
                 f'steps = {steps}\nloss = "l1"\nlookup = "nearest"\ncheckpoint_every = 100\n')
    p = folder / f"{name}.toml"
    p.write_text(body)
    return str(p)


@pytest.fixture(scope="module")
def gtao_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("gtao")
    cfg = _config(root)
    run = root / "run"
    assert main(["fit", "--config", cfg, "--out", str(run)]) == 0
    return root, run, json.loads((run / "params.json").read_text())


def test_gtao_fit_writes_a_gtao_params_json(gtao_run):
    _, run, p = gtao_run
    assert p["estimator"] == "gtao" and p["ssao"]["method"] == "gtao"
    f = p["fitted"]
    assert f["fitted_parameters"] == ["radius", "falloff_range", "final_value_power"]
    assert {"radius_over_d", "radius_multiplier", "falloff_range", "sample_distribution_power",
            "thin_occluder_compensation", "final_value_power"} <= set(f)
    # the unfitted settings stay at XeGTAO's defaults; the fitted ones moved
    assert f["radius_multiplier"] == pytest.approx(1.457) and f["sample_distribution_power"] == pytest.approx(2.0)
    assert f != p["baseline"]
    (sc, ab), = p["fitted_absolute"].items()
    assert ab["radius"] == pytest.approx(f["radius_over_d"] * ab["d"]) and ab["falloff_range"] == f["falloff_range"]
    assert "bias" not in ab
    assert p["gtao"]["quality"] == "medium" and p["gtao"]["radius"] == pytest.approx(ab["radius"])
    # the fit never reports worse than its start on the training views (selection by hard train loss)
    assert p["metrics"]["fitted"]["train"]["loss"] <= p["metrics"]["baseline"]["train"]["loss"] + 1e-9


def test_gtao_evaluate_params_reproduces_the_run_metrics(gtao_run, capsys):
    root, run, p = gtao_run
    out = root / "eval"
    assert main(["evaluate", "--params", str(run), "--views", "3", "--out", str(out)]) == 0
    doc = json.loads(next(out.glob("*_evaluate.json")).read_text())
    rows = doc["views"] if isinstance(doc, dict) and "views" in doc else doc
    row = rows[0] if isinstance(rows, list) else rows
    assert row["mae"] == pytest.approx(p["metrics"]["fitted"]["test"]["mae"], rel=1e-5, abs=1e-7)
    assert main(["ssao", "--params", str(run), "--views", "3", "--out", str(root / "img")]) == 0
    assert len(list((root / "img").glob("*_fitted.png"))) == 1


def test_gtao_export_and_verify_on_the_real_driver(gtao_run, capsys):
    root, run, p = gtao_run
    exp = root / "export"
    assert main(["export", str(run), "--out", str(exp)]) == 0
    meta = json.loads((exp / "settings.json").read_text())
    assert meta["estimator"] == "gtao" and (exp / "gtao.frag").is_file()
    assert meta["settings"]["radius"] == pytest.approx(next(iter(p["fitted_absolute"].values()))["radius"], rel=1e-6)
    capsys.readouterr()
    rc = main(["verify", str(exp), "--scene", "cornell_box", "--views", "0", "3", "--width", "32", "--height", "24"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "PASSED" in out


def test_guard_band_changes_the_test_error(tmp_path):
    base, guard = tmp_path / "base", tmp_path / "guard"
    base.mkdir(), guard.mkdir()
    # living_room: its held-out views see walls and furniture just outside the frame (the Cornell
    # box's views 2 and 3 do not: there a guard band changes nothing, as it should)
    common = dict(steps=1, method="ssao", scene="living_room", train="[0]", test="[2, 3]")
    assert main(["fit", "--config", _config(base, name="noguard", **common), "--out", str(base / "run")]) == 0
    assert main(["fit", "--config", _config(guard, name="guard", guard=8, **common), "--out", str(guard / "run")]) == 0
    p0 = json.loads((base / "run" / "params.json").read_text())
    p1 = json.loads((guard / "run" / "params.json").read_text())
    assert p1["ssao"]["guard_band"] == 8 and p0["ssao"]["guard_band"] == 0
    for kind in ("baseline", "fitted"):
        m0, m1 = p0["metrics"][kind]["test"], p1["metrics"][kind]["test"]
        assert m0["pixels"] == m1["pixels"]  # the same inner views and masks
        assert abs(m0["mae"] - m1["mae"]) > 1e-4
    # evaluate --params renders the run's guard band too: the run's own test error, per view pooled
    out = guard / "eval"
    assert main(["evaluate", "--params", str(guard / "run"), "--views", "2", "3", "--out", str(out)]) == 0
    doc = json.loads(next(out.glob("*_evaluate.json")).read_text())
    assert doc["all"]["mae"] == pytest.approx(p1["metrics"]["fitted"]["test"]["mae"], rel=1e-5)


def test_streamed_gtao_guard_fit_equals_in_memory(tmp_path):
    """A GTAO fit with a guard band, streamed one view per batch (``data.batch_views = 1``), writes the
    same metrics as the in-memory fit (the same views, same wide G-buffers, same optimiser steps)."""
    runs = {}
    for b in (0, 1):
        folder = tmp_path / f"b{b}"
        folder.mkdir()
        cfg = _config(folder, name=f"g{b}", steps=2, guard=0.25)
        text = open(cfg).read().replace("[data]\n", f"[data]\nbatch_views = {b}\n")
        open(cfg, "w").write(text)
        assert main(["fit", "--config", cfg, "--out", str(folder / "run")]) == 0
        runs[b] = json.loads((folder / "run" / "params.json").read_text())
    a, s = runs[0], runs[1]
    assert a["estimator"] == s["estimator"] == "gtao" and s["distributed"]["batch_views"] == 1
    for kind in ("baseline", "fitted"):
        for split in ("train", "test"):
            assert s["metrics"][kind][split]["mae"] == pytest.approx(a["metrics"][kind][split]["mae"], rel=1e-4)
