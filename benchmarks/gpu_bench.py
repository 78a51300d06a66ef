"""The benchmark stages of ``benchmarks/gpu.sh`` (one stage per process) and its report.

    python benchmarks/gpu_bench.py STAGE --out DIR [--dry-run] [--device cuda]
    python benchmarks/gpu_bench.py report --out DIR

Stages (each writes ``DIR/stage_<name>.json``, rewritten after every row, so a stage killed by
its timeout keeps the rows it finished):

* ``env``: the device (name, capability, memory), torch/CUDA versions, ``nvidia-smi``'s line.
* ``ssao``: :func:`ssao_torch.ssao` at 1920×1080 (synthetic wavy wall + box, radius 0.3 world
  units at depth ~3), S = 16/32/64, forward (no graph) and forward+backward (gradients to
  position, normal and radius, tau = 0.05), eager.
* ``ssao_compiled``: the same rows through ``torch.compile`` (``fullgraph=True`` with
  ``validate=False``; if that fails to compile, ``fullgraph=False``, recorded), compile time apart.
* ``raster``: :func:`ssao_torch.raster.rasterize` of the bundled Sponza (66k triangles, view 0) at
  1920×1080, visibility (``rasterize_fragments``) and the full G-buffer.
* ``shading``: :func:`ssao_torch.shading.shade`, 128 point lights, 1920×1080, forward and
  forward+backward (gradients to the light intensities and the AO).
* ``gtao``: ``ssao_torch.gtao.gtao`` with ``GTAOSettings(quality="high")`` (XeGTAO High: 3 slices
  × 3 steps) at 1920×1080, forward and forward+backward, when the module exists (else the stage
  records ``skipped``).

Every row: the median (and min) of ``repeats`` timed calls after a warm-up, in milliseconds (CUDA:
CUDA events around each call, the device synchronised; CPU: ``perf_counter``), and the peak
memory above the inputs (CUDA: ``torch.cuda.max_memory_allocated`` after
``reset_peak_memory_stats``; CPU: not measured, ``null``).

``--dry-run``: the same code paths at 64×36 on the CPU, 1 repeat, ``torch.compile`` with the
``eager`` backend (no code generation) and for S = 16 only: it validates the flow and the output
files in seconds.
The environment variable ``SSAO_GPU_FAULT=<stage>:fail|hang[,...]`` makes stages raise or hang (the
tests use it to check that gpu.sh records the failure or the timeout and goes on).

``report`` merges the stage files and ``DIR/stages.jsonl`` (one line per stage from gpu.sh: exit
code, seconds, timed out) into ``DIR/gpu_results.json`` and ``DIR/gpu_results.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import traceback
from pathlib import Path

ROOT = Path(os.path.abspath(__file__)).parents[1]
sys.path.insert(0, str(ROOT))

STAGES = ("env", "ssao", "ssao_compiled", "raster", "shading", "gtao")
SAMPLES = (16, 32, 64)


def sizes(dry: bool) -> dict:
    """Image size, timed repeats and the S of the compiled rows (the dry run compiles one S only:
    the other two take the same code path and dynamo's tracing is the slow part there)."""
    if dry:
        return {"H": 36, "W": 64, "repeats": 1, "compiled_samples": (16,)}
    return {"H": 1080, "W": 1920, "repeats": 20, "compiled_samples": SAMPLES}


class Stage:
    """Rows of one stage, written to ``DIR/stage_<name>.json`` after each row (atomically)."""

    def __init__(self, name: str, out: Path, device: str, dry: bool):
        self.name, self.out, self.device, self.dry = name, out, device, dry
        self.path = out / f"stage_{name}.json"
        self.data = {"stage": name, "device": device, "dry_run": dry, "rows": [], "info": {}}
        self.flush()

    def flush(self) -> None:
        tmp = self.path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(self.data, indent=2))
        os.replace(tmp, self.path)

    def info(self, **kw) -> None:
        self.data["info"].update(kw)
        self.flush()

    def row(self, case: str, fn, *, repeats: int, **meta) -> dict:
        """Time ``fn`` (warm-up, then ``repeats`` calls) and record its peak memory; a failing row
        is recorded with its error and the stage goes on."""
        import torch

        r = {"case": case, **meta}
        try:
            cuda = torch.device(self.device).type == "cuda"
            fn()  # warm-up (and compilation)
            if cuda:
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
                base = torch.cuda.memory_allocated()
            ts = []
            for _ in range(repeats):
                if cuda:
                    e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                    e0.record()
                    fn()
                    e1.record()
                    torch.cuda.synchronize()
                    ts.append(e0.elapsed_time(e1))
                else:
                    t0 = time.perf_counter()
                    fn()
                    ts.append((time.perf_counter() - t0) * 1000.0)
            r.update(median_ms=statistics.median(ts), min_ms=min(ts), runs_ms=ts, status="ok",
                     peak_mib=(torch.cuda.max_memory_allocated() - base) / 2**20 if cuda else None)
        except Exception as e:  # a row that fails does not end the stage
            r.update(status="failed", error=f"{type(e).__name__}: {' '.join(str(e).split())[:400]}")
            traceback.print_exc()
        self.data["rows"].append(r)
        self.flush()
        print(f"[{self.name}] {case}: " + (f"{r['median_ms']:.3f} ms" if r["status"] == "ok" else r["error"]),
              flush=True)
        return r


def _fault(stage: str) -> None:
    """``SSAO_GPU_FAULT=stage:fail|hang[,stage:...]``: make this stage raise or hang (tests)."""
    for spec in filter(None, os.environ.get("SSAO_GPU_FAULT", "").split(",")):
        name, _, kind = spec.partition(":")
        if name == stage:
            if kind == "hang":
                time.sleep(3600)
            raise RuntimeError(f"SSAO_GPU_FAULT={spec}: injected failure")


def _gbuffer(H: int, W: int, device: str):
    from benchmarks._common import synthetic_gbuffer

    return synthetic_gbuffer(H, W, device=device)


def stage_env(st: Stage, dry: bool) -> None:
    import torch

    info = {"torch": torch.__version__, "python": platform.python_version(), "machine": platform.machine(),
            "cpu_count": os.cpu_count(), "cuda_available": torch.cuda.is_available(),
            "cuda_version": torch.version.cuda}
    if torch.device(st.device).type == "cuda":
        p = torch.cuda.get_device_properties(0)
        info.update(device_name=torch.cuda.get_device_name(0), capability=list(torch.cuda.get_device_capability(0)),
                    total_memory_gib=p.total_memory / 2**30)
        try:
            smi = subprocess.run(["nvidia-smi", "--query-gpu=name,driver_version,memory.total,clocks.max.sm",
                                  "--format=csv,noheader"], capture_output=True, text=True, timeout=20)
            info["nvidia_smi"] = smi.stdout.strip()
        except (OSError, subprocess.SubprocessError) as e:
            info["nvidia_smi"] = f"unavailable ({type(e).__name__})"
    else:
        info["device_name"] = f"CPU ({platform.processor() or platform.machine()})"
    st.info(**info)


def _ssao_rows(st: Stage, dry: bool, compiled: bool) -> None:
    import torch

    from ssao_torch.ssao import ssao

    z = sizes(dry)
    g = _gbuffer(z["H"], z["W"], st.device)
    pos, nrm, P = g.position, g.normal, g.camera.proj
    backend = "eager" if dry else "inductor"
    st.info(size=[z["W"], z["H"]], radius=0.3, tau_backward=0.05, compile_backend=backend if compiled else None)
    for S in (z["compiled_samples"] if compiled else SAMPLES):
        def fwd(p=pos, n=nrm, S=S):
            return ssao(p, n, P, radius=0.3, samples=S, validate=False)

        def fwd_bwd_fn(p, n, r, S=S):
            return ssao(p, n, P, radius=r, samples=S, tau=0.05, validate=False)

        pg, ng = pos.clone().requires_grad_(True), nrm.clone().requires_grad_(True)
        rg = torch.tensor(0.3, device=st.device, requires_grad=True)
        if not compiled:
            def run_f():
                with torch.no_grad():
                    return fwd()
            st.row(f"ssao S={S} forward eager", run_f, repeats=z["repeats"], samples=S, mode="eager", kind="forward")

            def run_fb():
                fwd_bwd_fn(pg, ng, rg).mean().backward()
            st.row(f"ssao S={S} fwd+bwd eager", run_fb, repeats=z["repeats"], samples=S, mode="eager", kind="fwd+bwd")
            continue
        for kind, fn in (("forward", fwd), ("fwd+bwd", fwd_bwd_fn)):
            t0 = time.perf_counter()
            full = True
            try:
                cfn = torch.compile(fn, fullgraph=True, backend=backend)
                (cfn() if kind == "forward" else cfn(pg, ng, rg))  # compile now (errors surface here)
            except Exception:
                traceback.print_exc()
                full = False
                torch._dynamo.reset()
                cfn = torch.compile(fn, backend=backend)
            if kind == "forward":
                def run(cfn=cfn):
                    with torch.no_grad():
                        return cfn()
            else:
                def run(cfn=cfn):
                    cfn(pg, ng, rg).mean().backward()
            run()
            t_compile = time.perf_counter() - t0
            st.row(f"ssao S={S} {kind} compiled", run, repeats=z["repeats"], samples=S, mode="compiled", kind=kind,
                   fullgraph=full, compile_s=t_compile)


def stage_ssao(st: Stage, dry: bool) -> None:
    _ssao_rows(st, dry, compiled=False)


def stage_ssao_compiled(st: Stage, dry: bool) -> None:
    _ssao_rows(st, dry, compiled=True)


def stage_raster(st: Stage, dry: bool) -> None:
    from ssao_torch.raster import rasterize, rasterize_fragments
    from ssao_torch.scenes import load_scene

    z = sizes(dry)
    sc = load_scene("sponza")
    mesh = sc.mesh.to(device=st.device)
    cam = sc.camera(z["W"], z["H"], views=[0], device=st.device)
    st.info(scene="sponza", faces=mesh.num_faces, size=[z["W"], z["H"]])
    reps = max(1, z["repeats"] // 4)
    st.row("raster visibility (rasterize_fragments)", lambda: rasterize_fragments(mesh, cam), repeats=reps)
    st.row("raster full G-buffer (rasterize)", lambda: rasterize(mesh, cam), repeats=reps)


def stage_shading(st: Stage, dry: bool) -> None:
    import torch

    from benchmarks.bench_shading import view_lights
    from ssao_torch.shading import PointLights, shade

    z = sizes(dry)
    g = _gbuffer(z["H"], z["W"], st.device)
    lights = view_lights(128, st.device, torch.float32)
    ao = torch.rand(1, 1, z["H"], z["W"], device=st.device)
    st.info(lights=128, size=[z["W"], z["H"]])

    def fwd():
        with torch.no_grad():
            return shade(g.position, g.normal, ao, lights, albedo=g.albedo, mask=g.mask)
    st.row("shade 128 lights forward", fwd, repeats=z["repeats"])
    inten = lights.intensity.clone().requires_grad_(True)
    lg = PointLights(lights.position, lights.color, inten, lights.radius)
    aog = ao.clone().requires_grad_(True)

    def fwd_bwd():
        shade(g.position, g.normal, aog, lg, albedo=g.albedo, mask=g.mask).mean().backward()
    st.row("shade 128 lights fwd+bwd", fwd_bwd, repeats=z["repeats"])


def stage_gtao(st: Stage, dry: bool) -> None:
    import importlib

    import torch

    try:
        mod = importlib.import_module("ssao_torch.gtao")
        gtao, GTAOSettings = mod.gtao, mod.GTAOSettings
    except (ImportError, AttributeError) as e:
        st.info(skipped=f"no ssao_torch.gtao ({type(e).__name__}: {e})")
        return
    z = sizes(dry)
    g = _gbuffer(z["H"], z["W"], st.device)
    s = GTAOSettings(quality="high", radius=0.3)
    st.info(quality="high", radius=0.3, size=[z["W"], z["H"]])

    def fwd():
        with torch.no_grad():
            return gtao(g, s)
    st.row("gtao High forward", fwd, repeats=z["repeats"])
    ng = g.normal.clone().requires_grad_(True)
    r = torch.tensor(0.3, device=st.device, requires_grad=True)

    def fwd_bwd():
        gtao(g.position, s.replace(radius=r), ng, g.camera.proj, mask=g.mask).mean().backward()
    st.row("gtao High fwd+bwd", fwd_bwd, repeats=z["repeats"])


# ----------------------------------------------------------------------------------------------
# report


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def report(out: Path) -> int:
    """Merge the stage files into ``gpu_results.json`` and ``gpu_results.md``; exit 1 if a stage or
    a row failed (or timed out), else 0."""
    statuses = []
    p = out / "stages.jsonl"
    if p.is_file():
        for line in p.read_text().splitlines():
            try:
                statuses.append(json.loads(line))
            except ValueError:
                pass
    stages = {}
    for s in statuses:
        d = _read_json(out / f"stage_{s['stage']}.json") or {}
        s = dict(s)
        if s.get("status") == "ok" and any(r.get("status") != "ok" for r in d.get("rows", [])):
            s["status"] = "partial"
        stages[s["stage"]] = {**s, "info": d.get("info", {}), "rows": d.get("rows", [])}
    tests = _read_json(out / "tests_summary.json")
    env = stages.get("env", {}).get("info", {})
    res = {"benchmark": "gpu", "dry_run": any(s.get("dry_run") for s in statuses), "env": env,
           "tests": tests, "stages": stages, "total_s": sum(s.get("seconds", 0.0) for s in statuses)}
    (out / "gpu_results.json").write_text(json.dumps(res, indent=2))
    dev = env.get("device_name", "?")
    lines = [f"# GPU benchmark ({'dry run, ' if res['dry_run'] else ''}{dev})", "",
             f"torch {env.get('torch', '?')}, CUDA {env.get('cuda_version')}, "
             f"{env.get('nvidia_smi', '')}".rstrip(", "), ""]
    if tests:
        lines += [f"Tests (`pytest --device {tests.get('device')}`, device-parametrised tests): "
                  f"{tests.get('passed', 0)} passed, {tests.get('failed', 0)} failed, {tests.get('errors', 0)} errors, "
                  f"{tests.get('skipped', 0)} skipped ({tests.get('seconds', 0):.0f} s)", ""]
    lines += ["| stage | case | median ms | min ms | peak MiB | notes |", "|---|---|---:|---:|---:|---|"]
    fmt = lambda v, f: "-" if v is None else format(v, f)
    for name, s in stages.items():
        if name in ("env", "tests", "install"):
            continue
        if not s["rows"]:
            why = s["info"].get("skipped") or (f"timed out after {s.get('limit_s')} s" if s.get("timed_out")
                                               else f"{s.get('status')} (exit {s.get('rc')})")
            lines.append(f"| {name} | - | - | - | - | {why} |")
            continue
        for r in s["rows"]:
            notes = []
            if r.get("status") != "ok":
                notes.append(r.get("error", r.get("status")))
            if "compile_s" in r:
                notes.append(f"compile {r['compile_s']:.1f} s" + ("" if r.get("fullgraph") else ", not fullgraph"))
            lines.append(f"| {name} | {r['case']} | {fmt(r.get('median_ms'), '.3f')} | {fmt(r.get('min_ms'), '.3f')} | "
                         f"{fmt(r.get('peak_mib'), '.0f')} | {'; '.join(notes)} |")
        if s.get("timed_out"):
            lines.append(f"| {name} | (rest) | - | - | - | timed out after {s.get('limit_s')} s |")
    lines += ["", "| stage | status | exit | seconds | limit s |", "|---|---|---:|---:|---:|"]
    for s in statuses:
        st_ = stages.get(s["stage"], s).get("status", s.get("status"))
        lines.append(f"| {s['stage']} | {st_} | {s.get('rc')} | {s.get('seconds', 0):.1f} | {s.get('limit_s')} |")
    (out / "gpu_results.md").write_text("\n".join(lines) + "\n")
    bad = [n for n, s in stages.items() if s.get("status") not in ("ok", "skipped")]
    print(f"wrote {out / 'gpu_results.json'} and {out / 'gpu_results.md'}" + (f"; not ok: {bad}" if bad else ""))
    return 1 if bad else 0


def tests_summary(junit: Path, out: Path, device: str, seconds: float) -> None:
    """Counts from pytest's JUnit XML into ``tests_summary.json`` (parsed with the standard library;
    nothing in it is executed)."""
    import xml.etree.ElementTree as ET

    d = {"device": device, "seconds": seconds, "passed": 0, "failed": 0, "errors": 0, "skipped": 0, "failures": []}
    try:
        root = ET.parse(junit).getroot()
        for case in root.iter("testcase"):
            kinds = {c.tag for c in case}
            name = f"{case.get('classname')}::{case.get('name')}"
            if "failure" in kinds:
                d["failed"] += 1
                d["failures"].append(name)
            elif "error" in kinds:
                d["errors"] += 1
                d["failures"].append(name)
            elif "skipped" in kinds:
                d["skipped"] += 1
            else:
                d["passed"] += 1
    except (OSError, ET.ParseError) as e:
        d["error"] = f"no JUnit XML ({type(e).__name__})"
    (out / "tests_summary.json").write_text(json.dumps(d, indent=2))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stage", choices=STAGES + ("report", "tests_summary"))
    ap.add_argument("--out", required=True)
    ap.add_argument("--dry-run", action="store_true")
    ap.add_argument("--device", default=None, help="default: cuda, or cpu with --dry-run")
    ap.add_argument("--junit", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=0.0, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    device = a.device or ("cpu" if a.dry_run else "cuda")
    if a.stage == "report":
        return report(out)
    if a.stage == "tests_summary":
        tests_summary(Path(a.junit), out, device, a.seconds)
        return 0
    st = Stage(a.stage, out, device, a.dry_run)
    try:
        import torch

        if torch.device(device).type == "cuda" and not torch.cuda.is_available():
            raise RuntimeError(f"device {device}: torch {torch.__version__} sees no CUDA device")
        _fault(a.stage)
        globals()[f"stage_{a.stage}"](st, a.dry_run)
    except Exception as e:
        traceback.print_exc()
        st.info(error=f"{type(e).__name__}: {' '.join(str(e).split())[:400]}")
        return 1
    return 1 if any(r["status"] != "ok" for r in st.data["rows"]) else 0


if __name__ == "__main__":
    sys.exit(main())
