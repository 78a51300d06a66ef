"""Fitting SSAO to a target: parametrisation, objective/residuals, Jacobians through the bridge,
parameter recovery per optimiser, a real-scene fit that beats the baseline, run outputs,
checkpoint/resume, run folders and Ctrl-C.

All cases are CI-sized: tiny images (32×24 to 48×36), S = 8, spp ≤ 32. The ``numerics`` tests
(optimiser results, comparisons of optimiser paths) are re-run by CI under each
``ATEN_CPU_CAPABILITY`` (default, avx2, avx512).
"""
import json
import logging
import math
import pickle
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from ssao_torch import fit as F
from ssao_torch.fit import checkpoint as C
from ssao_torch.fit import optimizers as O
from ssao_torch.fit.config import config_from_dict
from ssao_torch.fit.dataset import Dataset, ViewSet, build_dataset

TAU = 0.05


def _cfg(tmp_cache, **fit):
    return config_from_dict({
        "name": "t",
        "data": {"width": 32, "height": 24, "scenes": [{"scene": "cornell_box", "train_views": [0, 1], "test_views": [3]}]},
        "reference": {"distance": 0.1, "spp": 16, "cache_dir": str(tmp_cache)},
        "ssao": {"samples": 8, "blur": "box4x4", "range_check": "hard"},
        "fit": {"tau_schedule": "constant", "tau_start": TAU, "tau_end": TAU, "tau_stages": 1, **fit},
    })


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def data(cache):
    return build_dataset(_cfg(cache))


TRUE = {"radius": 1.6, "bias": 0.12, "power": 2.0, "strength": 1.0}


@pytest.fixture(scope="module")
def synthetic(cache, data):
    """Targets rendered by SSAO itself (same settings as the fit, tau = TAU) at TRUE."""
    cfg = _cfg(cache)
    tr = data.train
    vals = {k: torch.tensor(v) for k, v in TRUE.items()}
    tgt = F.render(vals, tr, cfg, tau=TAU, lookup="bilinear").detach()
    return ViewSet(tr.gbuffer, tgt, tr.stderr, tr.distance, tr.scenes, tr.views).select("cornell_box")


# ------------------------------------------------------------------------------ parametrisation
def test_encode_decode_roundtrip():
    vals = {"radius": 1.85, "bias": 0.06, "power": 4.0, "strength": 0.7}
    enc = F.encode_params(vals)
    dec = F.decode_params({k: torch.tensor(v, dtype=torch.float64) for k, v in enc.items()})
    for k in vals:
        assert float(dec[k]) == pytest.approx(vals[k], rel=1e-12)
    # bias may be 0 (softplus: encoded to −THETA_START, inside the clamp, decoded to softplus(−10) ≈ 4.5e-5)
    assert float(F.decode_params({"bias": torch.tensor(F.encode_params({"bias": 0.0})["bias"])})["bias"]) < 1e-4
    with pytest.raises(ValueError, match="values\\['radius'\\]"):
        F.encode_params({"radius": 0.0})
    with pytest.raises(ValueError, match="values\\['power'\\]"):
        F.encode_params({"power": float("nan")})
    with pytest.raises(ValueError, match="unknown parameter 'gamma'"):
        F.encode_params({"gamma": 1.0})


def test_baseline_and_param_space(cache):
    b = F.baseline_params()
    assert b == {"radius": 1.0, "bias": 0.05, "power": 1.0, "strength": 1.0}
    cfg = _cfg(cache, params=["radius", "power"], init={"bias": 0.2})
    sp = F.ParamSpace.from_config(cfg)
    assert sp.fitted == ("radius", "power")
    th = sp.theta0()
    v = sp.values_float(th)
    assert v["radius"] == pytest.approx(1.0) and v["power"] == pytest.approx(1.0)
    assert v["bias"] == pytest.approx(0.2) and v["strength"] == 1.0  # fixed ones keep their start
    with pytest.raises(ValueError, match="theta: expected shape \\(2,\\)"):
        sp.values(torch.zeros(3))
    # huge steps are clamped, never overflow
    big = sp.values(torch.tensor([1e4, -1e4]))
    assert all(torch.isfinite(x) and x > 0 for x in big.values())


def test_tau_schedule(cache):
    cfg = _cfg(cache, tau_schedule="geometric", tau_start=0.2, tau_end=0.02, tau_stages=3)
    assert F.tau_at(0, 10, cfg) == pytest.approx(0.2) and F.tau_at(9, 10, cfg) == pytest.approx(0.02)
    seq = [F.tau_at(i, 10, cfg) for i in range(10)]
    assert all(a > b for a, b in zip(seq, seq[1:]))
    assert F.tau_stages(cfg) == pytest.approx([0.2, 0.2 * 0.1 ** 0.5, 0.02])
    lin = _cfg(cache, tau_schedule="linear", tau_start=0.2, tau_end=0.0)
    assert F.tau_at(5, 11, lin) == pytest.approx(0.1)
    assert F.tau_stages(_cfg(cache)) == [TAU]


# ------------------------------------------------------------------------------ objective / residuals
def test_render_matches_ssao_and_blur(cache, data):
    """render() = ssao (world-unit radius/bias = multiples of each view's d) → box blur → strength."""
    from ssao_torch.blur import box_blur_4x4
    from ssao_torch.ssao import ssao

    cfg = _cfg(cache)
    tr = data.train
    vals = {"radius": torch.tensor(1.3), "bias": torch.tensor(0.07), "power": torch.tensor(1.5),
            "strength": torch.tensor(0.8)}
    got = F.render(vals, tr, cfg, tau=0.0, lookup="nearest")
    g = tr.gbuffer
    d = tr.distance
    ao = ssao(g.position, g.normal, g.camera.proj, 1.3 * d, 0.07 * d, 1.5, samples=8, seed=0,
              kernel_shape="hemisphere", range_check="hard", lookup="nearest", tau=0.0, mask=g.mask)
    want = 1 - 0.8 * (1 - box_blur_4x4(ao))
    assert torch.allclose(got, want, atol=1e-6)


def test_residual_matches_objective(cache, data):
    cfg = _cfg(cache)
    tr64 = data.train.to(dtype=torch.float64)
    sp = F.ParamSpace.from_config(cfg)
    th = sp.theta0(dtype=torch.float64) + torch.tensor([0.2, 0.3, -0.1], dtype=torch.float64)
    r = F.residual(th, sp, tr64, cfg, tau=TAU)
    assert r.shape == (tr64.n_covered,) and r.dtype == torch.float64
    assert float((r * r).sum()) == pytest.approx(float(F.objective(th, sp, tr64, cfg, tau=TAU)), rel=1e-10)
    # l1: r² is the pseudo-Huber loss, within delta of |e| per pixel
    c1 = _cfg(cache, loss="l1")
    r1 = F.residual(th, sp, tr64, c1, tau=TAU)
    mae = float(F.objective(th, sp, tr64, c1, tau=TAU))
    assert abs(float((r1 * r1).sum()) - mae) <= F.L1_DELTA
    with pytest.raises(ValueError, match="loss"):
        F.residual(th, sp, tr64, _cfg(cache, loss="ssim"), tau=TAU)


def test_objective_gradients_finite_and_match_fd(cache, data):
    cfg = _cfg(cache, params=["radius", "bias", "power", "strength"])
    tr64 = data.train.to(dtype=torch.float64)
    sp = F.ParamSpace.from_config(cfg)
    th = (sp.theta0(dtype=torch.float64) + 0.1).requires_grad_()
    L = F.objective(th, sp, tr64, cfg, tau=TAU)
    (g,) = torch.autograd.grad(L, th)
    assert torch.isfinite(g).all() and (g != 0).all()
    h = 1e-6
    for i in range(4):
        e = torch.zeros(4, dtype=torch.float64)
        e[i] = h
        fd = (F.objective(th.detach() + e, sp, tr64, cfg, tau=TAU) - F.objective(th.detach() - e, sp, tr64, cfg, tau=TAU)) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=1e-4, abs=1e-9)


@pytest.mark.numerics
def test_bridge_jacobian_equals_torch(cache, data):
    """Jacobians through the bridge (jax.jacfwd and jax.jacrev of bridge.fn) equal torch's
    (finite differences of the float64 torch residual) on a real G-buffer."""
    jax = pytest.importorskip("jax")
    pytest.importorskip("optimistix")
    cfg = _cfg(cache, optimizer="levenberg_marquardt")
    tr64 = data.train.to(dtype=torch.float64)
    sp = F.ParamSpace.from_config(cfg)
    fixed = F.fixed_settings(cfg, dtype=torch.float64, device="cpu")
    f = lambda x, a: F.residual(x, sp, tr64, cfg, tau=float(a[0]), fixed=fixed)
    from ssao_torch.fit.bridge import TorchResidualBridge

    rec = O._Recorder([])
    br = TorchResidualBridge(f, n_params=3, n_residuals=tr64.n_covered, n_args=1, jac_mode=O.jac_mode(cfg),
                             on_eval=lambda x_, a, r, kind: rec.add(x_, float((r ** 2).sum()), float(a[0]), kind))
    x = np.array([0.2, -2.5, 0.3])
    args = np.array([TAU])
    Jf = np.asarray(jax.jacfwd(br.fn)(x, args))
    Jr = np.asarray(jax.jacrev(br.fn)(x, args))
    xt = torch.tensor(x)
    h = 1e-6
    Jfd = torch.stack([(f(xt + h * e, torch.tensor(args)) - f(xt - h * e, torch.tensor(args))) / (2 * h)
                       for e in torch.eye(3, dtype=torch.float64)], 1).numpy()
    scale = np.abs(Jfd).max()
    assert np.abs(Jf - Jfd).max() <= 1e-5 * scale
    assert np.abs(Jr - Jf).max() <= 1e-12 * scale
    assert br.n_jac_calls >= 2 and len(rec.history) >= 2  # evaluations are recorded


# ------------------------------------------------------------------------------ recovery
# (optimiser, steps, relative tolerance on radius/power, absolute tolerance on bias/d).
# Adam, first-order, crawls along the ill-conditioned radius–bias valley: it gets radius and power
# with the bias fixed at its true value (the second-order methods get all three from the baseline).
# BFGS starts from the Gauss–Newton inverse Hessian (see ssao_torch.fit.bridge._BFGS; from the
# identity it stalled, CPU-dependently, at radius 2.9 on AVX2/AVX-512): it converges in ~25 steps
# to ~1e-5, so its tolerances were tightened from (0.1, 0.03). LBFGS runs on float64 data: in
# float32 it stalled CPU-dependently in the same valley (an AMD EPYC under ATEN_CPU_CAPABILITY=default:
# radius 1.650 at loss 1.2e-6 — by all appearances the float32 AO's rounding, ~1e-10 in the loss
# by an estimate, against the valley's slope; restarts did not move it; its avx2 level and every
# level of the AVX-512 machine went through); in float64 it reached radius 1.59997 there under both.
RECOVERY = [
    ("levenberg_marquardt", 40, 1e-3, 1e-3),
    ("levenberg_marquardt@scaled", 40, 1e-3, 1e-3),
    ("levenberg_marquardt@unit", 40, 1e-3, 1e-3),
    ("gauss_newton", 40, 1e-3, 1e-3),
    ("lbfgs", 40, 1e-2, 2e-3),
    ("bfgs", 30, 1e-2, 2e-3),
    ("adam", 60, 0.1, None),
]


@pytest.mark.numerics
@pytest.mark.parametrize("opt,steps,rtol,btol", RECOVERY, ids=[r[0] for r in RECOVERY])
def test_parameter_recovery(cache, synthetic, opt, steps, rtol, btol):
    opt, _, damping = opt.partition("@")  # levenberg_marquardt@<fit.lm_damping>
    if opt in ("levenberg_marquardt", "gauss_newton", "bfgs"):
        pytest.importorskip("optimistix")
    extra = {"lr": 0.1, "params": ["radius", "power"], "init": {"bias": TRUE["bias"]}} if opt == "adam" else {}
    if damping:
        extra["lm_damping"] = damping
    cfg = _cfg(cache, optimizer=opt, steps=steps, rtol=1e-8, atol=1e-10, **extra)
    views = synthetic.to(dtype=torch.float64) if opt == "lbfgs" else synthetic
    out = F.fit(cfg, views, progress=False)
    v = out.values
    assert out.status == "completed"
    assert v["radius"] == pytest.approx(TRUE["radius"], rel=rtol)
    assert v["power"] == pytest.approx(TRUE["power"], rel=rtol)
    if btol is not None:
        assert v["bias"] == pytest.approx(TRUE["bias"], abs=btol)
    if opt in ("levenberg_marquardt", "gauss_newton"):  # converged, by optimistix's own criterion
        assert [m["result"] for m in out.messages] == ["successful"]
    assert out.n_evals == len(out.history) > 0
    t = [h["time_s"] for h in out.history]
    assert t == sorted(t)


# ------------------------------------------------------------------------------ real scene
@pytest.mark.numerics
def test_real_scene_fit_beats_baseline_on_test_views(tmp_path, cache):
    """Cornell box at 40×30 against its 32-spp reference: the bundled configs' recipe (Adam, L1,
    nearest lookup, tau annealed 0.005 → 0.0005) gives a lower hard-algorithm test-view MAE than
    the baseline."""
    cfg = config_from_dict({
        "name": "real",
        "data": {"width": 40, "height": 30, "scenes": [{"scene": "cornell_box", "train_views": [0, 1], "test_views": [3]}]},
        "reference": {"distance": 0.1, "spp": 32, "cache_dir": str(cache)},
        "ssao": {"samples": 8},
        "fit": {"optimizer": "adam", "steps": 40, "lookup": "nearest", "loss": "l1"},
    })
    res = F.run_fit(cfg, tmp_path / "run", progress=False, panels=False, hard_trace_points=3)
    m = res.metrics
    assert m["fitted"]["test"]["mae"] < m["baseline"]["test"]["mae"]
    assert m["fitted"]["train"]["mae"] < m["baseline"]["train"]["mae"]


def test_run_outputs_and_resume(tmp_path, cache):
    cfg = _cfg(cache, optimizer="adam", steps=6, checkpoint_every=2)
    run = tmp_path / "run"
    res = F.run_fit(cfg, run, progress=False)
    for f in ("params.json", "report.md", "loss_curve.png", "checkpoint.pt", "fit.log"):
        assert (run / f).is_file(), f
    pngs = sorted((run / "views").glob("*.png"))
    assert len(pngs) == 3  # 2 train + 1 test view
    info = json.loads((run / "params.json").read_text())
    assert info["status"] == "completed"
    for k in ("radius_over_d", "bias_over_d", "power", "strength"):
        assert math.isfinite(info["fitted"][k])
    d = info["fitted_absolute"]["cornell_box"]["d"]
    assert d == pytest.approx(0.1 * 1.99)
    assert info["fitted_absolute"]["cornell_box"]["radius"] == pytest.approx(info["fitted"]["radius_over_d"] * d)
    assert info["baseline"]["bias_over_d"] == pytest.approx(0.05)
    for who in ("baseline", "fitted"):
        for split in ("train", "test"):
            assert {"mae", "rmse"} <= set(info["metrics"][who][split])
    assert info["ssao"]["eval_lookup"] == "nearest" and info["ssao"]["eval_tau"] == 0.0
    assert info["ssao"]["samples"] == 8 and info["ssao"]["blur"] == "box4x4"
    assert info["versions"]["torch"] and info["config"]["fit"]["optimizer"] == "adam"
    assert "MAE" in (run / "report.md").read_text()
    # resume: a longer run continues from the checkpoint instead of starting again
    cfg2 = cfg.replace(fit={"steps": 6})
    res2 = F.run_fit(cfg2, run, resume=True, progress=False, panels=False)
    assert res2.outcome.n_evals == 6  # nothing left to do: the history was restored, not re-run
    # a different config is refused
    with pytest.raises(ValueError, match="different config"):
        F.run_fit(cfg.replace(fit={"lr": 0.5}), run, resume=True, progress=False)


@pytest.mark.numerics
def test_resume_continues_adam(tmp_path, cache, data):
    cfg = _cfg(cache, optimizer="adam", steps=8, checkpoint_every=1)
    ck = tmp_path / "checkpoint.pt"
    stop = {"n": 0}

    def cb(step, theta):
        if step == 4:
            raise KeyboardInterrupt

    part = F.fit(cfg, data.train, checkpoint=ck, progress=False, callback=cb)
    assert part.status == "interrupted" and part.n_evals == 4
    full_resumed = F.fit(cfg, data.train, checkpoint=ck, resume=True, progress=False)
    straight = F.fit(cfg, data.train, progress=False)
    assert full_resumed.status == "completed" and full_resumed.n_evals == 8
    # same iterates as an uninterrupted run (Adam state restored)
    for a, b in zip(full_resumed.history, straight.history):
        assert a["theta"] == pytest.approx(b["theta"], abs=1e-6)


def test_ctrl_c_leaves_valid_partial_result(tmp_path, cache):
    cfg = _cfg(cache, optimizer="adam", steps=50)

    def cb(step, theta):
        if step == 3:
            raise KeyboardInterrupt

    run = tmp_path / "run"
    res = F.run_fit(cfg, run, progress=False, callback=cb, panels=False)
    info = json.loads((run / "params.json").read_text())
    assert info["status"] == "interrupted" == res.status
    assert info["optimizer"]["n_evals"] == 3
    assert (run / "report.md").is_file() and (run / "checkpoint.pt").is_file()
    # the best-so-far parameters are never worse on the training views than the start
    assert info["metrics"]["fitted"]["train"]["loss"] <= info["metrics"]["baseline"]["train"]["loss"] + 1e-12


def test_ctrl_c_in_bridge_solver(tmp_path, cache, synthetic):
    pytest.importorskip("optimistix")
    cfg = _cfg(cache, optimizer="levenberg_marquardt", steps=30, tau_stages=2)

    def cb(step, theta):
        raise KeyboardInterrupt

    out = F.fit(cfg, synthetic, checkpoint=tmp_path / "c.pt", progress=False, callback=cb)
    assert out.status == "interrupted" and len(out.messages) == 1
    resumed = F.fit(cfg, synthetic, checkpoint=tmp_path / "c.pt", resume=True, progress=False)
    assert resumed.status == "completed" and len(resumed.messages) == 2


# ------------------------------------------------------------------------------ data set
def test_gbuffer_cache_roundtrip_and_corrupt_entry(tmp_path):
    from ssao_torch.fit.dataset import gbuffer_cached
    from ssao_torch.raster import rasterize
    from ssao_torch.scenes import load_scene

    sc = load_scene("cornell_box")
    cam = sc.camera(16, 12, views=[0, 1])
    direct = rasterize(sc.mesh, cam)
    g1 = gbuffer_cached(sc.mesh, cam, tmp_path)
    files = list(tmp_path.glob("*.pt"))
    assert len(files) == 1
    g2 = gbuffer_cached(sc.mesh, cam, tmp_path)  # hit
    for g in (g1, g2):
        assert torch.equal(g.position, direct.position) and torch.equal(g.mask, direct.mask)
        assert g.camera is not None
    files[0].write_bytes(b"not a torch file")
    g3 = gbuffer_cached(sc.mesh, cam, tmp_path)  # corrupt: recomputed, never used
    assert torch.equal(g3.face_id, direct.face_id)
    # another camera is another entry
    gbuffer_cached(sc.mesh, sc.camera(16, 12, views=[2]), tmp_path)
    assert len(list(tmp_path.glob("*.pt"))) == 2


def test_resolve_views_and_dataset_split(cache, data):
    from ssao_torch.fit.dataset import resolve_views

    assert resolve_views(5, None, None, "s") == ((0, 1, 2, 3), (4,))
    assert resolve_views(5, None, (1,), "s") == ((0, 2, 3, 4), (1,))
    with pytest.raises(ValueError, match="s.test_views: view 7 out of range"):
        resolve_views(5, (0,), (7,), "s")
    assert data.train.views == (0, 1) and data.test.views == (3,)
    assert data.train.scenes == ("cornell_box",) * 2
    assert torch.allclose(data.train.distance, torch.full((2,), 0.1 * 1.99))
    assert data.train.reference.shape == (2, 1, 24, 32)
    assert ((data.train.reference >= 0) & (data.train.reference <= 1)).all()


def test_second_fit_reuses_compiled_solver(cache, synthetic):
    """The bridge is built once per shape: a second fit (another start) does not retrace."""
    pytest.importorskip("optimistix")
    cfg = _cfg(cache, optimizer="levenberg_marquardt", steps=3)
    bridges = F.BridgeCache()
    F.fit(cfg, synthetic, progress=False, bridges=bridges)
    (br,) = bridges.bridges
    traces = br.n_traces
    F.fit(cfg.replace(fit={"init": {"radius": 1.2}}), synthetic, progress=False, bridges=bridges)
    (br2,) = bridges.bridges
    assert br2 is br and br.n_traces == traces


def test_residual_dtype_choice():
    """fit.residual_dtype: "auto" follows the data's dtype, except float64 for a tolerance float32
    cannot resolve; explicit dtypes are kept."""
    cfg = lambda **f: config_from_dict({"fit": {"optimizer": "levenberg_marquardt", **f}})
    assert O.residual_dtype(cfg(), torch.float32) is torch.float32
    assert O.residual_dtype(cfg(), torch.float64) is torch.float64
    assert O.residual_dtype(cfg(rtol=1e-8), torch.float32) is torch.float64
    assert O.residual_dtype(cfg(residual_dtype="float64"), torch.float32) is torch.float64
    assert O.residual_dtype(cfg(residual_dtype="float32"), torch.float64) is torch.float32


@pytest.mark.numerics
def test_float32_residual_lm_matches_float64(cache, synthetic, monkeypatch):
    """Levenberg–Marquardt with the residual and Jacobian computed in float32 (the default for
    float32 data) evaluates float32 views, hands float64 to the solver, converges and lands on the
    float64 fit's parameters (and TRUE) to 1e-3."""
    pytest.importorskip("optimistix")
    seen = []
    real = O.residual

    def spy(theta, space, views, *a, **kw):
        seen.append((theta.dtype, views.gbuffer.position.dtype))
        return real(theta, space, views, *a, **kw)

    monkeypatch.setattr(O, "residual", spy)
    out = {}
    for rd in ("auto", "float32", "float64"):
        seen.clear()
        cfg = _cfg(cache, optimizer="levenberg_marquardt", steps=40, residual_dtype=rd)
        out[rd] = F.fit(cfg, synthetic.to(dtype=torch.float32), progress=False)
        want = torch.float32 if rd == "auto" else getattr(torch, rd)  # auto: the data's float32
        assert seen and all(t == want and v == want for t, v in seen), (rd, set(seen))
        assert [m["result"] for m in out[rd].messages] == ["successful"]
    assert out["auto"].values == out["float32"].values
    for k in ("radius", "bias", "power"):
        assert out["float32"].values[k] == pytest.approx(out["float64"].values[k], rel=1e-3, abs=1e-4)
        tol = {"bias": dict(abs=1e-3)}.get(k, dict(rel=1e-3))
        assert out["float32"].values[k] == pytest.approx(TRUE[k], **tol)


def test_init_grid_start(cache, data):
    cfg = _cfg(cache, optimizer="adam", steps=2, init_grid=True)
    out = F.fit(cfg, data.train, progress=False)
    grid = [h for h in out.history if h["kind"] == "grid"]
    start = F.baseline_params()
    want = math.prod(len(set(F.INIT_GRID[k]) | {start[k]}) for k in ("radius", "bias", "power"))
    assert len(grid) == want == 3 * 4 * 4  # the grid values plus the start, per parameter
    assert len(out.history) == len(grid) + 2
    sp = F.ParamSpace.from_config(cfg)
    base = float(F.objective(sp.theta0(), sp, data.train, cfg, tau=0.0, lookup="nearest"))
    assert min(h["loss"] for h in grid) <= base + 1e-12
    with torch.no_grad():
        sel = float(F.objective(torch.tensor(out.theta, dtype=torch.float32), sp, data.train, cfg, tau=0.0,
                                lookup="nearest"))
    assert sel <= min(h["loss"] for h in grid) + 1e-6


# ------------------------------------------------------------------------------ checkpoints
def _pwn(marker):
    """What a malicious checkpoint would run on unpickling: writes ``marker``."""
    with open(marker, "w") as f:
        f.write("pwned")
    return {}


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (_pwn, (self.marker,))


def _valid_state(cfg, **over):
    sp = F.ParamSpace.from_config(cfg)
    st = {"theta": [float(x) for x in sp.theta0(dtype=torch.float64)], "step": 1,
          "history": [{"eval": 1, "time_s": 0.1, "loss": 0.01, "tau": TAU, "theta": [0.0] * sp.size, "kind": "value",
                       "step": 0}],
          "fingerprint": C.fit_fingerprint(cfg), "wall_time_s": 0.1, "messages": [], "optimizer": cfg.fit.optimizer,
          "params": list(sp.fitted)}
    st.update(over)
    return st


def _write_bad(kind, path, cfg, marker):
    if kind == "truncated":
        C.save_checkpoint(path, _valid_state(cfg))
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "garbage":
        path.write_bytes(b"\x00\x01not a torch file at all" * 10)
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "list":
        torch.save([1.0, 2.0, 3.0], path)
    elif kind == "pickle_class":  # torch's zip format, a class inside
        torch.save({**_valid_state(cfg), "format": F.CHECKPOINT_FORMAT, "format_version": F.CHECKPOINT_VERSION,
                    "evil": _Payload(marker)}, path)
    elif kind == "raw_pickle":  # a plain pickle file (torch's legacy format), code at the top level
        path.write_bytes(pickle.dumps(_Payload(marker), protocol=2))
    elif kind == "other_config":
        C.save_checkpoint(path, _valid_state(cfg, fingerprint=C.fit_fingerprint(cfg.replace(fit={"lr": 0.5}))))
    elif kind == "old_format":  # version 1: the same dict, no format keys
        torch.save(_valid_state(cfg), path)
    elif kind == "future_version":
        torch.save({**_valid_state(cfg), "format": F.CHECKPOINT_FORMAT, "format_version": 99}, path)
    elif kind == "bad_theta":
        C.save_checkpoint(path, _valid_state(cfg, theta=[0.0]))
    elif kind == "bad_history":
        C.save_checkpoint(path, _valid_state(cfg, history=[{"eval": "one"}]))
    elif kind == "bad_adam_state":
        C.save_checkpoint(path, _valid_state(cfg, adam_state={"state": {}, "param_groups": "nope"}))
    else:  # pragma: no cover
        raise AssertionError(kind)


BAD_CHECKPOINTS = {
    "truncated": "not a readable fit checkpoint", "garbage": "not a readable fit checkpoint",
    "empty": "not a readable fit checkpoint", "list": "expected a dict, got list",
    "pickle_class": "Python object other than tensors", "raw_pickle": "Python object other than tensors",
    "other_config": "different config", "old_format": "old format", "future_version": "format version 99",
    "bad_theta": "field 'theta'", "bad_history": "field 'history\\[0\\]'", "bad_adam_state": "field 'adam_state'",
}


def test_checkpoint_roundtrip_is_plain_data(tmp_path, cache):
    cfg = _cfg(cache, optimizer="adam")
    path = tmp_path / "checkpoint.pt"
    C.save_checkpoint(path, _valid_state(cfg))
    raw = torch.load(path, weights_only=True)  # plain data and tensors only
    assert raw["format"] == F.CHECKPOINT_FORMAT and raw["format_version"] == F.CHECKPOINT_VERSION
    st = C.load_checkpoint(path, cfg)
    assert st["step"] == 1 and st["theta"] == _valid_state(cfg)["theta"]
    assert C.load_checkpoint(tmp_path / "missing.pt", cfg) is None
    assert list(tmp_path.iterdir()) == [path]  # no temporary left behind


@pytest.mark.parametrize("kind", list(BAD_CHECKPOINTS))
def test_bad_checkpoint_raises_checkpoint_error(tmp_path, cache, kind):
    cfg = _cfg(cache, optimizer="adam")
    path = tmp_path / "checkpoint.pt"
    marker = tmp_path / "pwned.txt"
    _write_bad(kind, path, cfg, marker)
    with pytest.raises(F.CheckpointError, match=BAD_CHECKPOINTS[kind]) as info:
        C.load_checkpoint(path, cfg)
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    assert str(path) in msg and "\n" not in msg and len(msg) < 400
    assert not marker.exists()  # nothing in the file ran


def test_malicious_checkpoint_does_not_run_code(tmp_path, cache, data):
    """A checkpoint whose unpickling would run code: fit(resume=True) refuses it without running it."""
    cfg = _cfg(cache, optimizer="adam", steps=2)
    for kind in ("pickle_class", "raw_pickle"):
        ck = tmp_path / f"{kind}.pt"
        marker = tmp_path / f"{kind}.marker"
        _write_bad(kind, ck, cfg, marker)
        with pytest.raises(F.CheckpointError, match="refused without unpickling"):
            F.fit(cfg, data.train, checkpoint=ck, resume=True, progress=False)
        assert not marker.exists()
    # the payload is live: a plain unpickling (what weights_only=False does) runs it
    pickle.loads((tmp_path / "raw_pickle.pt").read_bytes())
    assert (tmp_path / "raw_pickle.marker").read_text() == "pwned"


def test_interrupted_checkpoint_write_keeps_the_old_file(tmp_path, cache, monkeypatch):
    cfg = _cfg(cache, optimizer="adam")
    path = tmp_path / "checkpoint.pt"
    C.save_checkpoint(path, _valid_state(cfg, step=3))
    real_save = torch.save

    def dying_save(obj, f, *a, **k):
        Path(f).write_bytes(b"half a checkpoint")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        C.save_checkpoint(path, _valid_state(cfg, step=4))
    monkeypatch.setattr(torch, "save", real_save)
    assert C.load_checkpoint(path, cfg)["step"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]


# ------------------------------------------------------------------------------ run folders
def test_run_folder_rules(tmp_path, cache):
    cfg = _cfg(cache, optimizer="adam", steps=1)
    f = tmp_path / "a_file"
    f.write_text("x")
    with pytest.raises(F.RunFolderError, match="exists and is not a folder") as info:
        F.run_fit(cfg, f, progress=False)
    assert "\n" not in str(info.value) and isinstance(info.value, ValueError)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(F.RunFolderError, match="not empty .* resume=True .* overwrite=True"):
        F.run_fit(cfg, other, progress=False)
    with pytest.raises(F.RunFolderError, match="holds no run"):  # never deletes in a folder that is not a run
        F.run_fit(cfg, other, overwrite=True, progress=False)
    with pytest.raises(F.RunFolderError, match="pass one of them"):
        F.run_fit(cfg, other, resume=True, overwrite=True, progress=False)
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]


def test_overwrite_replaces_previous_run(tmp_path, cache, data, caplog):
    cfg = _cfg(cache, optimizer="adam", steps=2)
    run = tmp_path / "run"
    F.run_fit(cfg, run, progress=False, dataset=data, hard_trace_points=2)
    (run / "views" / "train_stale_0.png").write_bytes(b"old panel")
    (run / "notes.txt").write_text("mine")
    with pytest.raises(F.RunFolderError, match="not empty"):
        F.run_fit(cfg, run, progress=False, dataset=data)
    before = json.loads((run / "params.json").read_text())
    with caplog.at_level(logging.INFO, logger="ssao_torch.fit"):
        res = F.run_fit(cfg.replace(fit={"steps": 1}), run, overwrite=True, progress=False, dataset=data,
                        hard_trace_points=2)
    assert "overwriting existing run folder" in caplog.text
    assert res.status == "completed" and res.outcome.n_evals == 1  # started again, not resumed
    assert json.loads((run / "params.json").read_text())["optimizer"]["n_evals"] == 1 != before["optimizer"]["n_evals"]
    assert not (run / "views" / "train_stale_0.png").exists()  # the previous run's files are gone
    assert (run / "notes.txt").read_text() == "mine"  # other files are kept
    assert "resuming" not in (run / "fit.log").read_text()
    names = sorted(p.name for p in run.rglob("*"))
    assert not [n for n in names if ".tmp" in n]  # every write was atomic: no temporaries left


@pytest.mark.parametrize("bad", ["../../evil", "/tmp/x", "a/b", "c:\\x"])
def test_scene_names_cannot_write_outside_the_run_folder(tmp_path, cache, data, bad):
    from ssao_torch.fit.report import save_panels

    cfg = _cfg(cache, optimizer="adam", steps=1)
    tr = data.train
    vs = ViewSet(tr.gbuffer, tr.reference, tr.stderr, tr.distance, (bad,) * tr.batch_size, tr.views)
    ds = Dataset(vs, None, {bad: 1.99}, {bad: float(tr.distance[0])})
    box = tmp_path / "box"
    run = box / "sub" / "run"
    with pytest.raises(ValueError, match="view panel name"):
        F.run_fit(cfg, run, progress=False, dataset=ds)
    written = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*") if p.is_file())
    assert written == ["box/sub/run/fit.log"]  # refused before any work
    assert not Path("/tmp/x_0.png").exists() and not Path("/tmp/x.png").exists()
    with pytest.raises(ValueError, match="names\\[0\\]"):
        save_panels(tr.reference, tr.reference, tr.reference, tr.mask, names=[f"train_{bad}_0", "ok"],
                    out_dir=run / "views")
    assert not (run / "views").exists() or not any((run / "views").iterdir())


# ------------------------------------------------------------------------------ Ctrl-C on every path
def _no_traceback(capsys, caplog):
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    assert "Traceback" not in caplog.text and "pure_callback failed" not in caplog.text, caplog.text
    assert not [r for r in caplog.records if r.exc_info], [r.getMessage() for r in caplog.records if r.exc_info]


CTRL_C = ["adam", "lbfgs", "levenberg_marquardt", "gauss_newton", "bfgs"]
MAIN_THREAD = pytest.mark.skipif(threading.current_thread() is not threading.main_thread(),
                                 reason="signals need the main thread")


def _interrupt(how):
    """A Ctrl-C: the KeyboardInterrupt itself, or a real SIGINT (handled by fit's deferral)."""
    if how == "raise":
        raise KeyboardInterrupt
    signal.raise_signal(signal.SIGINT)


@MAIN_THREAD
@pytest.mark.parametrize("how", ["raise", "sigint"])
@pytest.mark.parametrize("opt", CTRL_C)
def test_ctrl_c_on_every_optimiser_path(tmp_path, cache, synthetic, opt, how, capsys, caplog):
    if opt in F.BRIDGE_OPTIMIZERS:
        pytest.importorskip("optimistix")
    cfg = _cfg(cache, optimizer=opt, steps=3, tau_stages=2)
    ds = Dataset(synthetic, None, {"cornell_box": 1.99}, {"cornell_box": float(synthetic.distance[0])})
    handler = signal.getsignal(signal.SIGINT)

    def cb(step, theta):
        _interrupt(how)

    run = tmp_path / "run"
    res = F.run_fit(cfg, run, progress=False, callback=cb, dataset=ds, panels=False, hard_trace_points=2)
    info = json.loads((run / "params.json").read_text())
    assert res.status == info["status"] == "interrupted"
    assert (run / "checkpoint.pt").is_file() and (run / "report.md").is_file()
    assert C.load_checkpoint(run / "checkpoint.pt", cfg)["status"] == "interrupted"
    assert all(math.isfinite(v) for v in res.values.values())
    assert info["metrics"]["fitted"]["train"]["loss"] <= info["metrics"]["baseline"]["train"]["loss"] + 1e-12
    assert signal.getsignal(signal.SIGINT) is handler  # restored
    _no_traceback(capsys, caplog)


@MAIN_THREAD
@pytest.mark.parametrize("how", ["raise", "sigint"])
@pytest.mark.parametrize("opt,at", [("levenberg_marquardt", 3), ("gauss_newton", 2), ("bfgs", 4)])
def test_ctrl_c_inside_the_bridge_residual(tmp_path, cache, synthetic, monkeypatch, opt, at, how, capsys, caplog):
    """A Ctrl-C inside the residual evaluation (a jax pure_callback; here through the bridge's
    on_eval hook) ends the fit as "interrupted", with no traceback printed or logged."""
    pytest.importorskip("optimistix")
    cfg = _cfg(cache, optimizer=opt, steps=20, tau_stages=2)
    real_add = O._Recorder.add
    seen = {"n": 0}

    def add(self, *a, **k):
        seen["n"] += 1
        if seen["n"] == at:
            if how == "sigint":  # deferred by fit: raised by the recorder after this evaluation
                signal.raise_signal(signal.SIGINT)
            else:
                real_add(self, *a, **k)
                raise KeyboardInterrupt
        real_add(self, *a, **k)

    monkeypatch.setattr(O._Recorder, "add", add)
    ck = tmp_path / "c.pt"
    out = F.fit(cfg, synthetic, checkpoint=ck, progress=False)
    assert out.status == "interrupted" and out.n_evals == at and out.messages == []
    assert all(math.isfinite(v) for v in out.values.values())
    _no_traceback(capsys, caplog)
    monkeypatch.setattr(O._Recorder, "add", real_add)
    resumed = F.fit(cfg, synthetic, checkpoint=ck, resume=True, progress=False)  # the bridge is still usable
    assert resumed.status == "completed" and len(resumed.messages) == 2


def test_param_block_keeps_extra_and_tensor_values():
    """params.json's "fitted" block: the four scalars renamed, any other value kept under its own
    name, tensors (e.g. a learned kernel with dims) as nested lists, all JSON-serialisable."""
    from ssao_torch.fit.run import _param_block

    b = _param_block({"radius": 1.5, "bias": 0.05, "power": 2.0, "strength": 1.0,
                      "kernel": torch.arange(6, dtype=torch.float64).reshape(2, 3)})
    assert b["radius_over_d"] == 1.5 and b["power"] == 2.0
    assert b["kernel"] == [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]
    assert json.loads(json.dumps(b)) == b


# ------------------------------------------------------------------------------ wiring: GTAO, guard band
def _gtao_cfg(tmp_cache, **fit):
    return config_from_dict({
        "name": "tg",
        "data": {"width": 32, "height": 24, "scenes": [{"scene": "cornell_box", "train_views": [0, 1], "test_views": [3]}]},
        "reference": {"distance": 0.1, "spp": 16, "cache_dir": str(tmp_cache)},
        "ssao": {"method": "gtao", "blur": "none"},
        "gtao": {"quality": "low"},
        "fit": {"params": ["radius", "falloff_range"], "lookup": "nearest", **fit},
    })


def test_gtao_init_grid_and_param_block(cache, data):
    """fit.init_grid over GTAO_INIT_GRID (plus the start value) for a GTAO config; the run's params
    block, absolute values and evaluate_params take the six GTAO settings."""
    from ssao_torch.fit.gtao_params import GTAO_INIT_GRID, gtao_baseline_params
    from ssao_torch.fit.run import _absolute, _param_block

    cfg = _gtao_cfg(cache, optimizer="adam", steps=1, init_grid=True)
    out = F.fit(cfg, data.train, progress=False)
    grid = [h for h in out.history if h["kind"] == "grid"]
    start = gtao_baseline_params()
    assert len(grid) == math.prod(len(set(GTAO_INIT_GRID[k]) | {start[k]}) for k in ("radius", "falloff_range"))
    assert set(out.values) == set(start) and out.values["radius_multiplier"] == pytest.approx(1.457)
    b = _param_block(out.values)
    assert b["estimator"] == "gtao" and b["radius_over_d"] == pytest.approx(out.values["radius"])
    ab = _absolute(out.values, {"cornell_box": 0.2})["cornell_box"]
    assert ab["radius"] == pytest.approx(0.2 * out.values["radius"]) and ab["falloff_range"] == out.values["falloff_range"]
    m_fit, _ = F.evaluate_params(out.values, data.train, cfg)
    m_base, _ = F.evaluate_params(start, data.train, cfg)
    assert m_fit["loss"] <= m_base["loss"] + 1e-9  # selection by the hard training loss
    with pytest.raises(ValueError, match="GTAO settings"):
        F.evaluate_params(F.baseline_params(), data.train, cfg)


@pytest.mark.numerics
def test_gtao_lm_with_float32_residuals(cache, data):
    """GTAO through Levenberg–Marquardt with the default residual dtype: float32 (double_vjp
    Jacobian from the hand-derived backward), recorded per stage; the fit never ends above its start."""
    pytest.importorskip("optimistix")
    from ssao_torch.fit.gtao_params import gtao_baseline_params

    cfg = _gtao_cfg(cache, optimizer="levenberg_marquardt", steps=4)
    out = F.fit(cfg, data.train, progress=False)
    assert out.messages and all(m["residual_dtype"] == "float32" for m in out.messages)
    assert all(math.isfinite(v) for v in out.values.values())
    m_fit, _ = F.evaluate_params(out.values, data.train, cfg)
    m_base, _ = F.evaluate_params(gtao_baseline_params(), data.train, cfg)
    assert m_fit["loss"] <= m_base["loss"] + 1e-9


def test_a_start_at_a_range_edge_still_moves(cache):
    """XeGTAO's thin_occluder_compensation = 0 (and bias = 0, falloff_range 0 or 1) encode inside
    the θ clamp, so the fit gets a gradient there (softplus⁻¹(1e-6) ≈ −13.8 sat outside ±12)."""
    from ssao_torch.fit.gtao_params import encode_gtao, space_from_config
    from ssao_torch.fit.params import THETA_MAX, THETA_START, encode_params

    for th in (*encode_gtao({"thin_occluder_compensation": 0.0, "falloff_range": 0.0}).values(),
               encode_gtao({"falloff_range": 1.0})["falloff_range"], encode_params({"bias": 0.0})["bias"]):
        assert abs(th) == THETA_START < THETA_MAX
    cfg = _gtao_cfg(cache, params=["thin_occluder_compensation", "radius"], optimizer="adam")
    sp = space_from_config(cfg)
    theta = sp.theta0(dtype=torch.float64).requires_grad_(True)
    v = sp.values(theta)
    assert float(v["thin_occluder_compensation"]) < 1e-4  # still XeGTAO's "off", to 4.5e-5
    v["thin_occluder_compensation"].sum().backward()
    assert theta.grad.abs().max() > 0


def test_fingerprint_leaves_out_the_default_residual_dtype(cache):
    """Checkpoints written before fit.residual_dtype existed (the default, "auto") still resume;
    an explicit choice is part of the fingerprint."""
    from ssao_torch.fit.checkpoint import fit_fingerprint

    assert "residual_dtype" not in fit_fingerprint(_cfg(cache))["fit"]
    assert fit_fingerprint(_cfg(cache, residual_dtype="float64"))["fit"]["residual_dtype"] == "float64"
    # likewise fit.kernel_reg: its default 0 (no penalty) is left out, a strength is kept
    assert "kernel_reg" not in fit_fingerprint(_cfg(cache))["fit"]
    cfg = _cfg(cache).replace(fit={"params": ["radius", "bias", "power", "kernel"], "kernel_reg": 0.3})
    assert fit_fingerprint(cfg)["fit"]["kernel_reg"] == 0.3
    # fit.lm_damping only where it acts (LM), and not for "unit" (LM before the key: those resume)
    assert "lm_damping" not in fit_fingerprint(_cfg(cache))["fit"]
    assert fit_fingerprint(_cfg(cache, optimizer="levenberg_marquardt"))["fit"]["lm_damping"] == "trust_region"
    assert "lm_damping" not in fit_fingerprint(_cfg(cache, optimizer="levenberg_marquardt", lm_damping="unit"))["fit"]


def test_jac_mode_forward_for_ssao_reverse_where_forward_ad_is_missing(cache):
    for lookup in ("nearest", "bilinear"):
        for blur in ("none", "box4x4", "bilateral"):
            cfg = _cfg(cache, lookup=lookup).replace(ssao={"blur": blur})
            assert O.jac_mode(cfg) == ("double_vjp" if blur == "bilateral" else "jacfwd")
    gcfg = _cfg(cache).replace(ssao={"method": "gtao", "blur": "none"}, fit={"params": ["radius", "falloff_range"]})
    assert O.jac_mode(gcfg) == "double_vjp"


def test_guard_band_views_carried_and_streamed_equal_in_memory(tmp_path, cache):
    """[data] guard_band: every view carries its wide G-buffer (H + 2m) × (W + 2m) and the band,
    through select / cat / to / slices; the streamed batches equal the in-memory views; the
    estimate differs from the no-guard one on the same inner pixels."""
    from ssao_torch.fit.dataset import InMemoryViews, StreamedViews, build_views, plan_views

    cfg = _cfg(cache).replace(data={"guard_band": 4})
    ds = build_dataset(cfg)
    tr = ds.train
    assert tr.guard_gbuffer.position.shape == (2, 3, 32, 40) and tr.guard_band.top == 4 and tr.guard_band.left == 4
    for vs in (tr.select("cornell_box"), ViewSet.cat([tr, ds.test]), tr.to(dtype=torch.float64),
               next(iter(InMemoryViews(tr, 1).batches()))):
        assert vs.guard_gbuffer is not None and vs.guard_gbuffer.batch_size == vs.batch_size
        assert vs.guard_band == tr.guard_band
    assert ViewSet.cat([tr, ds.test]).guard_gbuffer.position.dtype == torch.float32
    # the inner pixels of the wide G-buffer are the view's own (same pixel grid)
    from ssao_torch.guard import crop

    torch.testing.assert_close(crop(tr.guard_gbuffer.depth, tr.guard_band), tr.gbuffer.depth, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="guard_gbuffer, guard_band"):
        ViewSet(tr.gbuffer, tr.reference, tr.stderr, tr.distance, tr.scenes, tr.views, tr.guard_gbuffer, None)
    plain = build_dataset(_cfg(cache)).train
    with pytest.raises(ValueError, match="same guard band"):
        ViewSet.cat([tr, plain])
    m_guard, _ = F.evaluate_params(F.baseline_params(), tr, cfg)
    m_plain, _ = F.evaluate_params(F.baseline_params(), plain, _cfg(cache))
    assert m_guard["pixels"] == m_plain["pixels"] and m_guard["mae"] != m_plain["mae"]
    plan = plan_views(cfg)
    _, recs = build_views(plan.train, cfg, scenes=plan.scenes, keep=False, record=True)
    for batch in (1, 2):
        got = list(StreamedViews(recs, batch, cfg, scenes=plan.scenes).batches(torch.float32))
        assert all(b.guard_gbuffer is not None and b.guard_band == tr.guard_band for b in got)
        ms = [F.evaluate_params(F.baseline_params(), b, cfg)[0] for b in got]
        mae = sum(m["mae"] * m["pixels"] for m in ms) / sum(m["pixels"] for m in ms)
        assert mae == pytest.approx(m_guard["mae"], rel=1e-6)
