#!/usr/bin/env bash
# The prepared GPU check: the `cuda` tests and `splatkit bench detect` with both GPU backends, in ~8 minutes.
#
# Run from the repository root on a machine with an NVIDIA GPU and its own CUDA build of PyTorch:
#
#     bash scripts/gpu_check.sh [--python PY] [--instance Scene/Instance_k] [--torch-iters "R C A" | paper]
#                               [--ref-iters N] [--skip-tests] [--out DIR] [--budget SECONDS]
#
# 1. checks that torch sees CUDA (the machine's torch is kept: splatkit is installed beside it with
#    --no-deps, its other dependencies under a constraint that pins the installed torch);
# 2. installs gsplat and times its first use (the CUDA extension compiles then; TORCH_EXTENSIONS_DIR
#    keeps the build, so the second use and every later process of this run only load it);
# 3. generates one instance of the synthetic suite with `splatkit synth`;
# 4. runs `pytest -m cuda` (tests/test_cuda.py);
# 5. runs `splatkit bench detect` on the instance with --device cuda: --backend gsplat at the paper's
#    length (7000 / 3000 / 3000; --ref-iters overrides the first), then --backend torch at --torch-iters
#    (default 1500 750 500, the suite benchmark's counts: the torch reference composites through padded
#    per-tile tensors and does not fit the paper's length into the budget; `--torch-iters paper` runs it).
#
# Results go to OUT (default benchmarks/results/gpu): detect_cuda_gsplat.{json,md}, detect_cuda_torch.{json,md},
# gsplat_build.json, cuda_tests.xml, gpu_check.json (phase times and exit codes) and gpu_check.log.
# Offline machines: SPLATKIT_WHEELS=DIR installs from a folder of wheels (pip download them beforehand).
set -uo pipefail

PY=python3
INSTANCE=Cantina/Instance_1
OUT=benchmarks/results/gpu
TORCH_ITERS="1500 750 500"
REF_ITERS=7000
SKIP_TESTS=0
BUDGET=480
while [ $# -gt 0 ]; do
    case "$1" in
        --python) PY="$2"; shift 2 ;;
        --instance) INSTANCE="$2"; shift 2 ;;
        --out) OUT="$2"; shift 2 ;;
        --torch-iters) TORCH_ITERS="$2"; shift 2 ;;
        --ref-iters) REF_ITERS="$2"; shift 2 ;;
        --skip-tests) SKIP_TESTS=1; shift ;;
        --budget) BUDGET="$2"; shift 2 ;;
        -h|--help) sed -n '2,24p' "$0"; exit 0 ;;
        *) echo "gpu_check: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done
[ "$TORCH_ITERS" = paper ] && TORCH_ITERS="7000 3000 3000"
read -r T_REF T_CHANGE T_AUG <<< "$TORCH_ITERS"

mkdir -p "$OUT"
exec > >(tee "$OUT/gpu_check.log") 2>&1
T0=$(date +%s)
elapsed() { echo $(( $(date +%s) - T0 )); }
log() { echo "[gpu_check +$(elapsed)s] $*"; }
left() { local l=$(( BUDGET - $(elapsed) )); [ "$l" -lt 60 ] && l=60; echo "$l"; }
declare -A PHASE RC
phase() {  # phase NAME COMMAND...: run, record seconds and exit code
    local name="$1" start; shift
    start=$(date +%s)
    log "$name: $*"
    "$@"; RC[$name]=$?
    PHASE[$name]=$(( $(date +%s) - start ))
    log "$name: exit ${RC[$name]} after ${PHASE[$name]} s"
}

# ---------------------------------------------------------------------------------------------- 1. GPU
if ! "$PY" -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)'; then
    echo "gpu_check: $PY's torch sees no CUDA device; this check needs an NVIDIA GPU and a CUDA build of PyTorch" >&2
    exit 2
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
"$PY" -c 'import torch; print("torch", torch.__version__, "CUDA", torch.version.cuda, torch.cuda.get_device_name())'

# ---------------------------------------------------------------------------------------------- 2. install
install() {
    local torch_version pip deps
    torch_version=$("$PY" -c 'import torch; print(torch.__version__)')
    echo "torch==$torch_version" > "$OUT/.constraints.txt"  # never replace the machine's CUDA torch
    pip=("$PY" -m pip install -q --disable-pip-version-check -c "$OUT/.constraints.txt")
    [ -n "${SPLATKIT_WHEELS:-}" ] && pip+=(--no-index --find-links "$SPLATKIT_WHEELS")
    # splatkit's dependencies from pyproject.toml, torch left out
    mapfile -t deps < <("$PY" - <<'EOF'
import re
text = open("pyproject.toml").read()
block = re.search(r"^dependencies = \[(.*?)^\]", text, re.S | re.M).group(1)
for dep in re.findall(r'"([^"]+)"', block):
    if not re.match(r"torch\b", dep):
        print(dep)
EOF
)
    "${pip[@]}" -e . --no-deps && "${pip[@]}" "${deps[@]}" "gsplat>=1.4" ninja pytest
}
if "$PY" -c 'import splatkit, gsplat, pytest' 2>/dev/null; then
    log "install: splatkit and gsplat already importable (a rerun): skipped"
    PHASE[install]=0; RC[install]=0
else
    phase install install
fi

# ---------------------------------------------------------------------------------------------- 3. gsplat build
export TORCH_EXTENSIONS_DIR="${TORCH_EXTENSIONS_DIR:-$PWD/.cache/torch_extensions}"
export MAX_JOBS="${MAX_JOBS:-$(nproc)}"
first_use() {  # one tiny gsplat render in a fresh process: import + (compile on first use) + run
    "$PY" - "$1" <<'EOF'
import json, sys, time
t0 = time.perf_counter()
import torch, gsplat
n = 16
means = torch.randn(n, 3, device="cuda") * 0.1 + torch.tensor([0, 0, 3.0], device="cuda")
quats = torch.nn.functional.normalize(torch.randn(n, 4, device="cuda"), dim=-1)
image, alpha, _ = gsplat.rasterization(means, quats, torch.full((n, 3), 0.05, device="cuda"),
                                       torch.full((n,), 0.5, device="cuda"), torch.rand(n, 3, device="cuda"),
                                       torch.eye(4, device="cuda")[None],
                                       torch.tensor([[[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]], device="cuda"),
                                       64, 48)
torch.cuda.synchronize()
print(json.dumps({"label": sys.argv[1], "seconds": round(time.perf_counter() - t0, 2),
                  "gsplat": getattr(gsplat, "__version__", "?"), "alpha_max": float(alpha.max())}))
EOF
}
build() {
    { first_use first; first_use cached; } | tee "$OUT/.gsplat_build.jsonl"
    "$PY" -c 'import json, sys; rows = [json.loads(l) for l in open(sys.argv[1])]
json.dump({r["label"] + "_use_s": r["seconds"] for r in rows} | {"gsplat": rows[0]["gsplat"],
          "torch_extensions_dir": sys.argv[2], "max_jobs": sys.argv[3]}, open(sys.argv[4], "w"), indent=2)' \
        "$OUT/.gsplat_build.jsonl" "$TORCH_EXTENSIONS_DIR" "$MAX_JOBS" "$OUT/gsplat_build.json"
}
phase gsplat_build build

# ---------------------------------------------------------------------------------------------- 4. instance
SCENE=${INSTANCE%%/*}
if [ ! -d "datasets/synth-paslcd/$INSTANCE" ]; then
    phase synth "$PY" -m splatkit.cli synth --suite paslcd-like --out datasets/synth-paslcd --scenes "$SCENE" --no-progress
fi

# ---------------------------------------------------------------------------------------------- 5. tests
if [ "$SKIP_TESTS" = 0 ]; then
    phase cuda_tests "$PY" -m pytest -q -rs -m cuda tests/test_cuda.py -p no:cacheprovider --junitxml "$OUT/cuda_tests.xml"
fi

# ---------------------------------------------------------------------------------------------- 6. benchmark
bench() {  # bench BACKEND REF CHANGE AUG
    timeout "$(left)" "$PY" -m splatkit.cli bench detect --instances "datasets/synth-paslcd/$INSTANCE" \
        --out "runs/gpu_check_$1" --json "$OUT/detect_cuda_$1.json" --device cuda --backend "$1" \
        --ref-iters "$2" --change-iters "$3" --aug-iters "$4" --quiet
}
phase bench_gsplat bench gsplat "$REF_ITERS" 3000 3000
phase bench_torch bench torch "$T_REF" "$T_CHANGE" "$T_AUG"

# ---------------------------------------------------------------------------------------------- summary
{
    echo "{"
    echo "  \"instance\": \"$INSTANCE\", \"total_s\": $(elapsed), \"budget_s\": $BUDGET,"
    echo "  \"torch_iters\": \"$TORCH_ITERS\", \"gsplat_ref_iters\": $REF_ITERS,"
    echo -n "  \"phase_s\": {"; sep=""; for k in "${!PHASE[@]}"; do echo -n "$sep\"$k\": ${PHASE[$k]}"; sep=", "; done; echo "},"
    echo -n "  \"exit_codes\": {"; sep=""; for k in "${!RC[@]}"; do echo -n "$sep\"$k\": ${RC[$k]}"; sep=", "; done; echo "}"
    echo "}"
} > "$OUT/gpu_check.json"
cat "$OUT/gpu_check.json"
for f in "$OUT"/detect_cuda_*.md; do [ -f "$f" ] && cat "$f"; done
failed=0
for k in "${!RC[@]}"; do [ "${RC[$k]}" = 0 ] || failed=1; done
log "done in $(elapsed) s (budget $BUDGET s)$([ $failed = 1 ] && echo '; some phase failed, see above')"
exit $failed
