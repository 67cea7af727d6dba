#!/usr/bin/env bash
# The policy's latency on a GPU host that cannot reach a package index (a lab's inference
# machine behind a firewall, a cluster node): build a wheelhouse here, carry it there with the
# tree, install it there into a private directory, run the tiny then the paper preset of
# `benchmarks/policy.py`, and collect the logs.
#
#   scripts/device_policy_bench.sh wheelhouse [--all] [DIR]
#       here, where pip reaches the index and scripts/setup.sh has made .venv: the wheels of the
#       policy's Python dependencies at .venv's versions, for CPython $PYVER (default 3.12) on
#       manylinux x86_64, into DIR (default .whl/, git-ignored). Without --all, the wheels a GPU
#       image with CUDA torch already has are left out (torch, numpy, safetensors,
#       huggingface-hub, accelerate and the scientific stack): lerobot with its dataset side and
#       the transformers/tokenizers this tree's pi_gemma was built against (~62 MiB). --all
#       takes everything `import services.policy.compvla` loads, torch included (several GiB).
#   scripts/device_policy_bench.sh run [DIR]
#       there, in a copy of this tree with DIR beside it: pip-installs DIR with --no-index into
#       a private target (the host's own packages stay as they are), then runs
#       `benchmarks/policy.py --preset tiny --quick` (seconds: a broken install shows before the
#       paper preset's minutes-long build) and `benchmarks/policy.py --preset paper`. The GPU's
#       name, both logs and their JSON lines go to $OUT (default bench-out/HOST-DATE/); the
#       last line of each log is the figure.
#
# `download` is the old name of `wheelhouse`.
set -euo pipefail
cd "$(dirname "$0")/.."

PYVER="${PYVER:-3.12}"
# What a CUDA torch image lacks, or holds at another version than lerobot 0.6.1 needs.
MISSING=(lerobot draccus mergedeep datasets dill multiprocess fsspec av gymnasium Farama-Notifications
         lz4 zstandard opentelemetry-api pytz transformers tokenizers)

usage() {
    sed -n '7,21p' "$0" | sed 's/^# \{0,1\}//' >&2
    exit 2
}

wheelhouse() {
    local all=0 dir=.whl
    while [ $# -gt 0 ]; do
        case "$1" in
        --all) all=1 ;;
        -h|--help) usage ;;
        -*) echo "unknown option $1" >&2; usage ;;
        *) dir="$1" ;;
        esac
        shift
    done
    local py=.venv/bin/python
    [ -x "$py" ] || { echo "no .venv here: run scripts/setup.sh first (its versions are the ones pinned)" >&2; exit 2; }
    local pins
    if [ "$all" = 1 ]; then
        # Every distribution the policy's import loads, as .venv resolves them.
        mapfile -t pins < <("$py" - <<'EOF'
import importlib.metadata as md, json, sys
import services.policy.compvla  # noqa: F401  (loads torch, lerobot, transformers, ...)
seen = set()
for dist in md.distributions():
    name = dist.metadata["Name"]
    url = dist.read_text("direct_url.json")
    if name in seen or (url and "dir_info" in json.loads(url)):  # this tree's own, installed from disk
        continue
    mods = {str(f).split("/")[0].removesuffix(".py") for f in dist.files or [] if str(f).endswith(".py")}
    if mods & set(sys.modules):
        seen.add(name)
        print(f"{name}=={dist.version}")
EOF
)
    else
        mapfile -t pins < <("$py" - "${MISSING[@]}" <<'EOF'
import importlib.metadata as md, sys
for name in sys.argv[1:]:
    print(f"{name}=={md.version(name)}")
EOF
)
    fi
    # --all lets pip resolve what the pins need on the target platform (torch's CUDA libraries).
    local deps=(--no-deps)
    [ "$all" = 1 ] && deps=()
    rm -rf "$dir" && mkdir -p "$dir"
    echo "wheelhouse: ${#pins[@]} distributions for CPython $PYVER into $dir" >&2
    "$py" -m pip download -q "${deps[@]}" --only-binary=:all: --python-version "$PYVER" --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
        --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d "$dir" "${pins[@]}"
    du -sh "$dir"
}

run() {
    local dir="${1:-.whl}"
    ls "$dir"/*.whl >/dev/null 2>&1 || { echo "no wheels in $dir: run '$0 wheelhouse' where pip reaches the index, and copy $dir here" >&2; exit 2; }
    local out="${OUT:-bench-out/$(hostname)-$(date +%Y%m%d-%H%M%S)}"
    mkdir -p "$out"
    local site="${TMPDIR:-/tmp}/compvla-bench-site"
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$site" "$dir"/*.whl
    export PYTHONPATH="$site:$PWD" PYTHONUNBUFFERED=1
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$out/gpu.txt" \
        || echo "nvidia-smi failed: no GPU driver visible (the benchmark then runs on the CPU)" | tee "$out/gpu.txt"
    python3 benchmarks/policy.py --preset tiny --quick 2>&1 | tee "$out/tiny.log"
    python3 benchmarks/policy.py --preset paper 2>&1 | tee "$out/paper.log"
    tail -n 1 "$out/tiny.log" > "$out/tiny.json"
    tail -n 1 "$out/paper.log" > "$out/paper.json"
    echo "logs: $out" >&2
}

case "${1:-}" in
wheelhouse|download) shift; wheelhouse "$@" ;;
run) shift; run "$@" ;;
*) usage ;;
esac
