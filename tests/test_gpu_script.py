"""benchmarks/gpu.sh in its --dry-run mode (CPU, tiny sizes): the whole flow of the GPU run — python
selection, device tests, every benchmark stage in its own process under a timeout, the JSON and
markdown report — so that the script that only runs on scarce GPU machines cannot rot.

The per-stage limits are raised here (``SSAO_GPU_LIMIT_<stage>``): CI machines are shared and the
point is the flow, not the speed. The fault injection (``SSAO_GPU_FAULT``) checks that a failing or
hanging stage is recorded and the next stage still runs.
"""
import importlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu.sh"
STAGES = ("tests", "env", "ssao", "ssao_compiled", "raster", "shading", "gtao")

pytestmark = pytest.mark.skipif(shutil.which("bash") is None or shutil.which("timeout") is None,
                                reason="needs bash and coreutils' timeout")


def _run(out: Path, *args, env=None, limit=900):
    e = dict(os.environ, PYTHON=sys.executable)
    e.pop("PYTEST_XDIST_WORKER", None)  # the inner pytest is a session of its own
    for s in STAGES:
        e.setdefault(f"SSAO_GPU_LIMIT_{s}", "400")
    e.update(env or {})
    return subprocess.run(["bash", str(SCRIPT), "--dry-run", "--out", str(out), "--budget", "3000", *args],
                          capture_output=True, text=True, env=e, timeout=limit, cwd=ROOT)


def test_dry_run_runs_every_stage_and_writes_json_and_markdown(tmp_path):
    out = tmp_path / "gpu"
    r = _run(out)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    res = json.loads((out / "gpu_results.json").read_text())
    assert res["dry_run"] is True
    st = res["stages"]
    assert set(STAGES) <= set(st), st.keys()
    for name in STAGES:
        assert st[name]["status"] == "ok" and st[name]["rc"] == 0 and not st[name]["timed_out"], st[name]
        assert (out / "logs" / f"{name}.log").is_file()
    # the device tests really ran (two of them in the dry run) and were counted from the JUnit XML
    assert res["tests"]["passed"] == 2 and res["tests"]["failed"] == 0 and res["tests"]["device"] == "cpu"
    assert res["env"]["torch"] and res["env"]["device_name"].startswith("CPU")
    cases = {r["case"]: r for r in st["ssao"]["rows"]}
    for S in (16, 32, 64):
        for kind in ("forward", "fwd+bwd"):
            row = cases[f"ssao S={S} {kind} eager"]
            assert row["status"] == "ok" and row["median_ms"] > 0 and row["samples"] == S
    comp = {r["case"]: r for r in st["ssao_compiled"]["rows"]}
    assert comp["ssao S=16 forward compiled"]["status"] == "ok" and comp["ssao S=16 fwd+bwd compiled"]["compile_s"] > 0
    assert [r["status"] for r in st["raster"]["rows"]] == ["ok", "ok"] and st["raster"]["info"]["faces"] > 60000
    assert len(st["shading"]["rows"]) == 2 and st["shading"]["info"]["lights"] == 128
    try:
        importlib.import_module("ssao_torch.gtao")  # optional module
        assert [r["status"] for r in st["gtao"]["rows"]] == ["ok", "ok"]
    except ImportError:
        assert "skipped" in st["gtao"]["info"]
    md = (out / "gpu_results.md").read_text()
    assert md.startswith("# GPU benchmark (dry run") and "| stage | case | median ms | min ms | peak MiB | notes |" in md
    for case in list(cases) + list(comp) + ["shade 128 lights forward", "raster full G-buffer (rasterize)"]:
        assert f"| {case} |" in md, case
    assert "2 passed" in md


def test_a_failing_or_hanging_stage_is_recorded_and_the_next_one_runs(tmp_path):
    out = tmp_path / "gpu"
    r = _run(out, "--stages", "shading,gtao,env",
             env={"SSAO_GPU_FAULT": "shading:hang,gtao:fail", "SSAO_GPU_LIMIT_shading": "3"}, limit=300)
    assert r.returncode == 1, r.stdout[-3000:]
    st = json.loads((out / "gpu_results.json").read_text())["stages"]
    assert st["shading"]["status"] == "timed_out" and st["shading"]["timed_out"] and st["shading"]["limit_s"] == 3
    assert st["gtao"]["status"] == "failed" and st["gtao"]["rc"] == 1
    assert "injected failure" in st["gtao"]["info"]["error"]
    assert st["env"]["status"] == "ok"  # ran after the two bad stages
    md = (out / "gpu_results.md").read_text()
    assert "timed out after 3 s" in md and "| gtao | failed | 1 |" in md


@pytest.mark.parametrize("args, msg", [(["--budget", "soon"], "--budget"), (["--stages", "ssao,warp"], "unknown stage"),
                                        (["--frobnicate"], "unknown argument")])
def test_usage_errors_exit_2_with_one_line(tmp_path, args, msg):
    r = subprocess.run(["bash", str(SCRIPT), "--dry-run", "--out", str(tmp_path), *args], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and msg in r.stderr.splitlines()[0], r.stderr
