"""Distributed fitting and reference generation (torchrun, gloo on CPU, 2 processes) and
bounded-memory streaming of views.

Two launches of ``torch.distributed.run`` (free ports): one worker script that runs, in one
process group, the float64 Adam and LBFGS fits, a float32 fit, the reference-cache fill and the
three refused inputs (more ranks than views, mismatched configs, an unshared cache); and one
where rank 1 is SIGKILLed half-way through writing a cache entry. Everything is compared with
the same work done here in one process.
"""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from ssao_torch.cache import load_entry
from ssao_torch.fit import config_from_dict, run_fit
from ssao_torch.fit.distributed import SINGLE, DistContext, DistributedSetupError, config_hash, fill_reference_cache, \
    preflight, shard

LAUNCH_TIMEOUT_S = 240


def _cfg_dict(cache, *, views=(0, 1, 2), opt="adam", steps=4, **data):
    return {
        "name": "dist",
        "data": {"width": 20, "height": 15, "scenes": [{"scene": "cornell_box", "train_views": list(views),
                                                         "test_views": [3]}], **data},
        "reference": {"distance": 0.1, "spp": 4, "cache_dir": str(cache)},
        "ssao": {"samples": 8, "blur": "box4x4"},
        "fit": {"optimizer": opt, "steps": steps, "tau_stages": 2, "checkpoint_every": 2,
                **({"lr": 0.5} if opt == "lbfgs" else {})},
    }


def _toml(d: dict) -> str:
    """A tiny TOML writer for these configs (tables, arrays of tables, scalars, lists)."""
    lines = []

    def val(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    for k, v in d.items():
        if not isinstance(v, dict):
            lines.append(f"{k} = {val(v)}")
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            for kk, vv in v.items():
                if not (isinstance(vv, list) and vv and isinstance(vv[0], dict)):
                    lines.append(f"{kk} = {val(vv)}")
            for kk, vv in v.items():
                if isinstance(vv, list) and vv and isinstance(vv[0], dict):
                    for item in vv:
                        lines.append(f"[[{k}.{kk}]]")
                        lines += [f"{a} = {val(b)}" for a, b in item.items()]
    return "\n".join(lines) + "\n"


def _cfg_file(path: Path, d: dict) -> str:
    path.write_text(_toml(d))
    return str(path)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


WORKER = textwrap.dedent('''
    import json, os, sys
    from ssao_torch.fit.distributed import init_distributed
    from ssao_torch import cli
    ctx = init_distributed()
    plan = json.loads(open(sys.argv[1]).read())
    codes = [cli.main(argvs[ctx.rank]) for argvs in plan["commands"]]
    with open(os.path.join(plan["out"], f"codes_{ctx.rank}.json"), "w") as f:
        json.dump(codes, f)
    ctx.close()
''')

KILLER = textwrap.dedent('''
    import os, signal, sys
    import ssao_torch.cache as c
    from ssao_torch import cli
    rank = int(os.environ["RANK"])
    real, n = c._atomic_write, [0]
    def write(path, data):  # rank 1 dies after its entry's npz, before the json that vouches for it
        n[0] += 1
        if rank == 1 and n[0] == 2:
            os.kill(os.getpid(), signal.SIGKILL)
        real(path, data)
    c._atomic_write = write
    sys.exit(cli.main(sys.argv[1:]))
''')


def _launch(tmp: Path, target: list[str], nproc: int = 2):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SSAO_TORCH_PREFLIGHT_S": "60", "SSAO_TORCH_DIST_TIMEOUT_S": "120"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", str(nproc),
           "--master_addr", "127.0.0.1", "--master_port", str(_free_port()), *target]
    return subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True, timeout=LAUNCH_TIMEOUT_S)


@pytest.fixture(scope="module")
def launched(tmp_path_factory):
    """One torchrun launch (2 ranks) running every distributed command of these tests."""
    tmp = tmp_path_factory.mktemp("dist")
    cache, fill = tmp / "cache", tmp / "fill_cache"
    cfgs = {
        "adam": _cfg_file(tmp / "adam.toml", _cfg_dict(cache)),
        "lbfgs": _cfg_file(tmp / "lbfgs.toml", _cfg_dict(cache, opt="lbfgs", steps=3)),
        "fill": _cfg_file(tmp / "fill.toml", _cfg_dict(fill)),
        "one": _cfg_file(tmp / "one.toml", _cfg_dict(cache, views=(2,))),
        "other": _cfg_file(tmp / "other.toml", {**_cfg_dict(cache), "seed": 7}),
        "local": _cfg_file(tmp / "local.toml", _cfg_dict(tmp / "rank1_local_cache")),
        "gn": _cfg_file(tmp / "gn.toml", _cfg_dict(cache, opt="gauss_newton", steps=2)),
    }
    both = lambda *a: [list(a), list(a)]
    commands = [
        both("fit", "--config", cfgs["adam"], "--out", str(tmp / "run_adam"), "--dtype", "float64"),
        both("fit", "--config", cfgs["lbfgs"], "--out", str(tmp / "run_lbfgs"), "--dtype", "float64"),
        both("fit", "--config", cfgs["adam"], "--out", str(tmp / "run_adam32")),
        both("reference", "--config", cfgs["fill"]),
        both("fit", "--config", cfgs["one"], "--out", str(tmp / "run_one")),
        [["fit", "--config", cfgs["adam"], "--out", str(tmp / "run_mis")],
         ["fit", "--config", cfgs["other"], "--out", str(tmp / "run_mis")]],
        [["fit", "--config", cfgs["adam"], "--out", str(tmp / "run_local")],
         ["fit", "--config", cfgs["local"], "--out", str(tmp / "run_local")]],
        both("fit", "--config", cfgs["gn"], "--out", str(tmp / "run_gn")),
    ]
    (tmp / "plan.json").write_text(json.dumps({"commands": commands, "out": str(tmp)}))
    (tmp / "worker.py").write_text(WORKER)
    proc = _launch(tmp, [str(tmp / "worker.py"), str(tmp / "plan.json")])
    codes = [json.loads((tmp / f"codes_{r}.json").read_text()) if (tmp / f"codes_{r}.json").is_file() else None
             for r in range(2)]
    return {"tmp": tmp, "proc": proc, "codes": codes, "cfgs": cfgs, "cache": cache, "fill": fill}


_SINGLE_RUNS: dict = {}


def _single(launched, name, dtype):
    """The same fit in this process (once per module)."""
    key = (name, dtype)
    if key not in _SINGLE_RUNS:
        cfg = config_from_dict(_cfg_dict(launched["cache"], **({"opt": "lbfgs", "steps": 3} if name == "lbfgs" else {})))
        _SINGLE_RUNS[key] = run_fit(cfg, launched["tmp"] / f"single_{name}_{dtype}".replace("torch.", ""),
                                    progress=False, panels=False, dtype=dtype)
    return _SINGLE_RUNS[key]


def _ok(launched, i):
    proc, codes = launched["proc"], launched["codes"]
    assert codes[0] is not None and codes[1] is not None, f"workers did not finish:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert codes[0][i] == 0 and codes[1][i] == 0, f"command {i}: exit codes {codes[0][i]}, {codes[1][i]}\n{proc.stderr[-3000:]}"


def _rel(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


@pytest.mark.numerics
@pytest.mark.parametrize("name,i", [("adam", 0), ("lbfgs", 1)])
def test_distributed_fit_equals_single_process_float64(launched, name, i):
    _ok(launched, i)
    single = _single(launched, name, torch.float64)
    run = launched["tmp"] / f"run_{name}"
    info = json.loads((run / "params.json").read_text())
    assert info["status"] == "completed"
    d = info["distributed"]
    assert d["world_size"] == 2
    owned = sum(d["views_per_rank"], [])
    assert sorted(owned) == sorted(info["views"]["train"]) and len(set(owned)) == len(owned)  # a partition
    assert all(d["views_per_rank"]), "every rank owned views"
    hist_d = [h["loss"] for h in torch.load(run / "checkpoint.pt", weights_only=True)["history"]]
    hist_s = [h["loss"] for h in single.outcome.history]
    assert len(hist_d) == len(hist_s) > 0
    assert _rel(hist_d, hist_s) < 1e-5  # the loss trajectory
    hard_d = [t["hard_loss"] for t in info["hard_loss_trace"]]
    assert _rel(hard_d, [t["hard_loss"] for t in single.info["hard_loss_trace"]]) < 1e-5
    assert info["optimizer"]["n_evals"] == single.outcome.n_evals
    assert _rel(info["optimizer"]["theta"], single.outcome.theta) < 1e-5
    for k in ("mae", "rmse"):
        assert _rel(info["metrics"]["fitted"]["test"][k], single.metrics["fitted"]["test"][k]) < 1e-5


@pytest.mark.numerics
def test_distributed_fit_float32_close_to_single_process(launched):
    _ok(launched, 2)
    single = _single(launched, "adam", None)
    info = json.loads((launched["tmp"] / "run_adam32" / "params.json").read_text())
    # float32: per-rank partial sums round differently from one pooled mean (a few ulps per step)
    assert _rel(info["optimizer"]["theta"], single.outcome.theta) < 1e-4


def test_distributed_reference_fill_is_bitwise_the_single_process_one(launched, tmp_path):
    _ok(launched, 3)
    assert "views per rank [2, 2]" in launched["proc"].stdout
    local = tmp_path / "single_fill"
    res = fill_reference_cache(config_from_dict(_cfg_dict(local)), SINGLE, progress=False)
    assert res["views"] == 4
    a = sorted(p.name for p in launched["fill"].glob("*.json"))
    b = sorted(p.name for p in local.glob("*.json"))
    assert a == b and len(a) == 4  # the same keys: one entry per view
    for name in a:
        za, zb = np.load(launched["fill"] / name.replace(".json", ".npz")), np.load(local / name.replace(".json", ".npz"))
        for k in ("ao", "stderr"):
            assert za[k].tobytes() == zb[k].tobytes()
    assert sorted(p.name for p in (launched["fill"] / "gbuffers").glob("*.pt")) == \
        sorted(p.name for p in (local / "gbuffers").glob("*.pt"))
    assert not list(launched["fill"].glob(".ssao_torch_shared_*"))  # the token file is removed


@pytest.mark.parametrize("i,words", [(4, ["2 ranks", "only 1 training views"]),
                                     (5, ["different configs"]),
                                     (6, ["not shared", "ranks [1]"]),
                                     (7, ["optimistix solvers run in one process only"])])
def test_bad_distributed_input_is_one_error_on_rank_0_and_a_clean_exit(launched, i, words):
    codes, err = launched["codes"], launched["proc"].stderr
    assert codes[0] is not None and codes[1] is not None, "a rank hung or crashed"
    assert codes[0][i] == 2 and codes[1][i] == 2
    lines = [ln for ln in err.splitlines() if "ssao-torch: error:" in ln and all(w in ln for w in words)]
    assert len(lines) == 1, f"expected one error line with {words}:\n{err[-3000:]}"


def test_killed_rank_leaves_a_valid_cache_and_a_resumable_run(launched, tmp_path):
    cache = tmp_path / "cache"
    cfg_d = _cfg_dict(cache)
    cfg_path = _cfg_file(tmp_path / "c.toml", cfg_d)
    (tmp_path / "killer.py").write_text(KILLER)
    out = tmp_path / "run"
    proc = _launch(tmp_path, [str(tmp_path / "killer.py"), "fit", "--config", cfg_path, "--out", str(out)])
    assert proc.returncode != 0  # torchrun reports the dead worker (and stopped the other: no hang)
    entries = sorted(cache.glob("*.json"))
    halves = [p for p in cache.glob("*.npz") if not p.with_suffix(".json").exists()]
    # rank 1 died between the npz and its json; torchrun's stop of rank 0 may also land between one of
    # its own npz and json (seen once on a loaded machine): every such half is refused and rebuilt below
    assert len(halves) >= 1
    assert not [p for p in cache.iterdir() if ".tmp" in p.name]  # no temporaries left visible as entries
    for p in entries:  # every vouched-for entry verifies
        meta = json.loads(p.read_text())
        assert load_entry(cache, meta["key"], meta["fields"], tuple(meta["shapes"]["ao"])) is not None
    # resume (here in one process: any world size resumes any run): completes, rebuilds the half entry
    with pytest.warns(UserWarning, match="missing"):
        res = run_fit(config_from_dict(cfg_d), out, resume=True, progress=False, panels=False)
    assert res.status == "completed"
    assert not [p for p in cache.glob("*.npz") if not p.with_suffix(".json").exists()]
    ref = _single(launched, "adam", None)  # the same config with another cache folder
    assert res.outcome.theta == pytest.approx(ref.outcome.theta, rel=1e-6)


def test_streamed_batches_give_the_full_batch_step(tmp_path):
    """batch_views = 2 of 3 views (read back from the cache per batch, gradient accumulated) = all at once."""
    d = _cfg_dict(tmp_path / "cache", steps=3)
    full = run_fit(config_from_dict(d), tmp_path / "full", progress=False, panels=False, dtype=torch.float64)
    d["data"]["batch_views"] = 2
    st = run_fit(config_from_dict(d), tmp_path / "streamed", progress=False, panels=False, dtype=torch.float64)
    lf = [h["loss"] for h in full.outcome.history]
    ls = [h["loss"] for h in st.outcome.history]
    assert len(lf) == len(ls) and _rel(ls, lf) < 1e-12
    assert _rel(st.outcome.theta, full.outcome.theta) < 1e-12
    assert st.info["distributed"] == {"world_size": 1, "views_per_rank": [full.info["views"]["train"]],
                                      "test_views_per_rank": [full.info["views"]["test"]], "batch_views": 2}
    assert st.metrics["fitted"]["train"]["mae"] == pytest.approx(full.metrics["fitted"]["train"]["mae"], rel=1e-12)
    # streaming needs the cache; the optimistix solvers need every residual at once
    with pytest.raises(ValueError, match="reference cache"):
        run_fit(config_from_dict({**d, "reference": {**d["reference"], "cache_dir": ""}}), tmp_path / "x",
                progress=False)
    with pytest.raises(ValueError, match="batch_views"):
        run_fit(config_from_dict({**d, "fit": {**d["fit"], "optimizer": "gauss_newton"}}), tmp_path / "y",
                progress=False)


def test_shard_partitions_in_order():
    for n in (1, 2, 5, 16, 17):
        for w in range(1, n + 1):
            parts = [list(shard(n, w, r)) for r in range(w)]
            assert sum(parts, []) == list(range(n))
            assert max(map(len, parts)) - min(map(len, parts)) <= 1
    with pytest.raises(ValueError, match="rank"):
        shard(4, 2, 2)


def test_config_hash_ignores_only_the_cache_path(tmp_path):
    a = config_from_dict(_cfg_dict(tmp_path / "a"))
    assert config_hash(a) == config_hash(config_from_dict(_cfg_dict(tmp_path / "b")))
    assert config_hash(a) != config_hash(config_from_dict({**_cfg_dict(tmp_path / "a"), "seed": 1}))
    assert config_hash(a, {"dtype": "float32"}) != config_hash(a, {"dtype": "float64"})
    preflight(SINGLE, a, n_views=0)  # one process: no checks, no collectives
    with pytest.raises(DistributedSetupError, match="rank 1: boom"):
        class Two(DistContext):
            def gather_objects(self, obj):
                return [None, "boom"]
        Two(0, 2).agree(None)


def test_cli_fill_cache_in_one_process(tmp_path):
    from ssao_torch import cli

    d = _cfg_dict(tmp_path / "cache", views=(0, 1))
    cfg = _cfg_file(tmp_path / "c.toml", d)
    assert cli.main(["reference", "--config", cfg, "--fill-cache"]) == 0
    assert len(list((tmp_path / "cache").glob("*.json"))) == 3
    assert cli.main(["reference", "--config", cfg, "--fill-cache", "--spp", "8"]) == 2
