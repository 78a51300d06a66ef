#!/usr/bin/env bash
# The whole GPU check in one go: CUDA tests + GPU benchmarks, JSON + markdown table, < 8 minutes.
#
#   bash benchmarks/gpu.sh [--dry-run] [--out DIR] [--budget SECONDS] [--stages a,b,...] [--no-tests]
#
# On a CUDA machine: picks a Python whose torch sees CUDA ($PYTHON, .venv/bin/python, python3,
# python), installs from the package registry only what is missing there (torch pinned by
# constraints.txt, the project's dependencies), runs `pytest --device cuda` on the
# device-parametrised tests, then the benchmark stages of benchmarks/gpu_bench.py, each in its own
# process under its own timeout (and the overall --budget, default 450 s); a stage that fails or
# times out is recorded and the next one runs. Results: DIR/gpu_results.json, DIR/gpu_results.md,
# DIR/logs/<stage>.log (DIR default: benchmarks/results/gpu).
#
# --dry-run: the same flow on the CPU at tiny sizes (no install, two device tests, torch.compile
# with the eager backend), in seconds: tests/test_gpu_script.py runs it in CI so the script cannot rot.
# Exit status: 0 if every stage was ok (or skipped, e.g. no ssao_torch.gtao), 1 otherwise, 2 for
# a usage error.
set -u -o pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(dirname "$HERE")"
DRY=0
OUT=""
BUDGET=450
STAGES="tests,env,ssao,ssao_compiled,raster,shading,gtao"

usage() { echo "usage: benchmarks/gpu.sh [--dry-run] [--out DIR] [--budget SECONDS] [--stages a,b,...] [--no-tests]" >&2; exit 2; }
while [ $# -gt 0 ]; do
  case "$1" in
    --dry-run) DRY=1 ;;
    --out) [ $# -ge 2 ] || usage; OUT="$2"; shift ;;
    --budget) [ $# -ge 2 ] || usage; BUDGET="$2"; shift ;;
    --stages) [ $# -ge 2 ] || usage; STAGES="$2"; shift ;;
    --no-tests) STAGES="$(echo ",$STAGES," | sed 's/,tests,/,/; s/^,//; s/,$//')" ;;
    -h|--help) sed -n '2,19p' "$0"; exit 0 ;;
    *) echo "gpu.sh: unknown argument '$1'" >&2; usage ;;
  esac
  shift
done
case "$BUDGET" in ''|*[!0-9]*) echo "gpu.sh: --budget: expected whole seconds, got '$BUDGET'" >&2; exit 2 ;; esac
for s in ${STAGES//,/ }; do
  case "$s" in tests|env|ssao|ssao_compiled|raster|shading|gtao) ;; *) echo "gpu.sh: --stages: unknown stage '$s'" >&2; exit 2 ;; esac
done
[ -n "$OUT" ] || OUT="$ROOT/benchmarks/results/gpu"
mkdir -p "$OUT/logs" || { echo "gpu.sh: cannot create $OUT" >&2; exit 2; }
OUT="$(cd "$OUT" && pwd)"
rm -f "$OUT"/stage_*.json "$OUT/stages.jsonl" "$OUT/tests_summary.json" "$OUT/gpu_results.json" "$OUT/gpu_results.md"
cd "$ROOT" || exit 2
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONDONTWRITEBYTECODE=1
START=$(date +%s)
DEADLINE=$((START + BUDGET))
DEVICE=cuda
[ "$DRY" = 1 ] && DEVICE=cpu

# per-stage limits in seconds (an environment variable SSAO_GPU_LIMIT_<stage> overrides one)
limit_of() {
  local v="SSAO_GPU_LIMIT_$1" d
  case "$1" in
    install) d=150 ;; tests) d=150 ;; env) d=20 ;; ssao) d=50 ;; ssao_compiled) d=120 ;;
    raster) d=40 ;; shading) d=30 ;; gtao) d=40 ;; *) d=60 ;;
  esac
  echo "${!v:-$d}"
}

record() {  # stage rc seconds limit timed_out status
  printf '{"stage": "%s", "rc": %s, "seconds": %s, "limit_s": %s, "timed_out": %s, "status": "%s", "dry_run": %s}\n' \
    "$1" "$2" "$3" "$4" "$5" "$6" "$([ "$DRY" = 1 ] && echo true || echo false)" >> "$OUT/stages.jsonl"
}

# run_stage NAME CMD...: under min(its limit, the budget left); log in logs/NAME.log
run_stage() {
  local name="$1"; shift
  local now left lim t0 t1 rc secs to status
  now=$(date +%s); left=$((DEADLINE - now)); lim=$(limit_of "$name")
  if [ "$left" -lt 5 ]; then
    echo "== $name: skipped (budget of ${BUDGET} s spent)"
    record "$name" null 0 0 false "skipped_budget"; return 1
  fi
  [ "$lim" -gt "$left" ] && lim=$left
  echo "== $name (limit ${lim} s)"
  t0=$(date +%s.%N)
  timeout -k 10 "$lim" "$@" > "$OUT/logs/$name.log" 2>&1
  rc=$?
  t1=$(date +%s.%N)
  secs=$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.2f", b - a }')
  to=false; status=ok
  if [ "$rc" = 124 ] || [ "$rc" = 137 ]; then to=true; status=timed_out
  elif [ "$rc" != 0 ]; then status=failed; fi
  record "$name" "$rc" "$secs" "$lim" "$to" "$status"
  echo "   $name: $status (exit $rc, ${secs} s)"; tail -n 3 "$OUT/logs/$name.log" | sed 's/^/   | /'
  return "$rc"
}

# ---- the Python: the first whose torch sees CUDA (dry run: the first with torch at all)
py_ok() {
  if [ "$DRY" = 1 ]; then "$1" -c "import torch" > /dev/null 2>&1
  else "$1" -c "import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)" > /dev/null 2>&1; fi
}
PY=""
for cand in "${PYTHON:-}" "$ROOT/.venv/bin/python" python3 python; do
  [ -n "$cand" ] || continue
  command -v "$cand" > /dev/null 2>&1 || [ -x "$cand" ] || continue
  if py_ok "$cand"; then PY="$cand"; break; fi
done
need_install=0
if [ -z "$PY" ]; then need_install=1; PY="${PYTHON:-python3}"; fi
deps_ok() { "$PY" -c "import torch, numpy, kornia, trimesh, tqdm, PIL, pytest, ssao_torch" > /dev/null 2>&1; }
deps_ok || need_install=1
if [ "$DRY" = 1 ]; then
  echo "== install: dry run, nothing installed (python: $PY; missing dependencies: $need_install)"
  record install 0 0 0 false "$([ $need_install = 1 ] && echo dry_run_would_install || echo ok)"
elif [ "$need_install" = 1 ]; then
  # only from the package registry, pinned by constraints.txt; a machine without network fails here, recorded
  run_stage install bash -c "'$PY' -m pip install -q torch==2.13.0 -c constraints.txt && \
    '$PY' -m pip install -q -e '.[test]' -c constraints.txt"
  py_ok "$PY" || echo "   install: $PY still has no CUDA-enabled torch; the stages will record that"
else
  record install 0 0 0 false ok
fi
echo "python: $PY"

# ---- the stages
failed=0
for s in ${STAGES//,/ }; do
  if [ "$s" = tests ]; then
    if [ "$DRY" = 1 ]; then sel=(--gpu-select-max 2 -n 0 tests/test_blur.py)
    elif "$PY" -c "import xdist" > /dev/null 2>&1; then sel=(-n 4 tests)
    else sel=(-n 0 tests); fi
    t0=$(date +%s.%N)
    run_stage tests "$PY" -m pytest -q -p no:cacheprovider -p benchmarks.gpu_select --device "$DEVICE" \
      --junitxml "$OUT/tests.xml" -o junit_family=xunit1 "${sel[@]}" || failed=1
    t1=$(date +%s.%N)
    "$PY" benchmarks/gpu_bench.py tests_summary --out "$OUT" --junit "$OUT/tests.xml" --device "$DEVICE" \
      --seconds "$(awk -v a="$t0" -v b="$t1" 'BEGIN { printf "%.2f", b - a }')" > /dev/null 2>&1
    continue
  fi
  dr=(); [ "$DRY" = 1 ] && dr=(--dry-run)
  run_stage "$s" "$PY" benchmarks/gpu_bench.py "$s" --out "$OUT" --device "$DEVICE" "${dr[@]}" || failed=1
done

"$PY" benchmarks/gpu_bench.py report --out "$OUT" || failed=1
echo "total $(( $(date +%s) - START )) s; results in $OUT/gpu_results.md"
[ -f "$OUT/gpu_results.md" ] && cat "$OUT/gpu_results.md"
exit "$failed"
