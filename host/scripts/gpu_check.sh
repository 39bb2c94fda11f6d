#!/usr/bin/env bash
# The GPU check (issue 15): policy speed and a short training run on CUDA, the same on CPU for
# comparison, all figures into one file.
#
# Runs on a machine with an NVIDIA GPU, PyTorch 2.11.0 (CUDA) for python3 and no Rust toolchain:
# build `cargo build --release -p avp-host -p avp-hil --bins` on the build machine, copy the
# working tree and target/release/{avp,avp-hil} over, and run
#
#   host/scripts/gpu_check.sh [FIGURES_FILE]    # default: $OUT/gpu_check.txt, else target/gpu_check.txt
#
# Environment: PYTHON (default python3), AVP_BIN (default target/release). Every step has its own
# timeout (under 7 minutes in all); a failed step is recorded and the rest still run; the exit
# status is 1 if any step failed.
set -uo pipefail
root=$(cd "$(dirname "$0")/../.." && pwd)
figures=$(realpath -m "${1:-${OUT:-$root/target}/gpu_check.txt}")
cd "$root"
bin=${AVP_BIN:-target/release}
python=${PYTHON:-python3}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
mkdir -p "$(dirname "$figures")"
: >"$figures"
failed=0

# The rpath baked into the binaries names the build machine's torch folder: use this one's.
torch_dir=$("$python" -c 'import torch, os; print(os.path.dirname(torch.__file__))') || {
    echo "gpu_check: $python cannot import torch" >&2
    exit 1
}
export LD_LIBRARY_PATH="$torch_dir/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

# step SECONDS TITLE COMMAND...: runs COMMAND under a timeout, appends its title, stdout,
# wall time and status to the figures file (stderr: its last lines, which carry `avp train`'s
# summary and any error).
step() {
    local limit=$1 title=$2
    shift 2
    echo "gpu_check: $title" >&2
    local start=$SECONDS rc=0
    timeout "$limit" "$@" >"$work/stdout" 2>"$work/stderr" || rc=$?
    {
        echo "## $title"
        echo "\$ $*"
        cat "$work/stdout"
        tail -n 3 "$work/stderr"
        echo "(rc $rc, $((SECONDS - start)) s, limit $limit s)"
        echo
    } >>"$figures"
    [ "$rc" -eq 0 ] || failed=1
}

{
    echo "## environment"
    date -u
    echo "$(hostname), $(nproc) CPUs"
    timeout 20 nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader ||
        echo "nvidia-smi failed"
    timeout 30 "$python" -c 'import torch; print("torch", torch.__version__, "CUDA", torch.version.cuda,
        "devices", torch.cuda.device_count())'
    ldd "$bin/avp" | grep -E 'libtorch|libc10'
    echo
} >>"$figures" 2>&1

for config in cpu dp3; do
    step 60 "bench policy --config $config on cuda" \
        "$bin/avp" bench policy --config "$config" --fusion hierarchical --device cuda --json
done
# On the CPU, fewer chunks; dp3's training figure would take minutes there.
step 45 "bench policy --config cpu on cpu" \
    "$bin/avp" bench policy --config cpu --fusion hierarchical --device cpu --iters 10 --no-reference --json
step 60 "bench policy --config dp3 on cpu" \
    "$bin/avp" bench policy --config dp3 --fusion hierarchical --device cpu --iters 3 --train-batch 0 \
    --no-reference --json

# A tiny dataset for the `cpu` configuration (1024 points per cloud).
step 30 "collect 2 pouring episodes" \
    "$bin/avp-hil" collect --task pour --episodes 2 --points 1024 --seed 0 --out "$work/pour.zarr"
train=("$bin/avp" train --data "$work/pour.zarr" --config cpu --fusion hierarchical
    --batch-size 16 --warmup-steps 5 --checkpoint-every 1000 --quiet)
step 60 "train --config cpu on cuda (50 steps, batch 16)" \
    "${train[@]}" --device cuda --steps 50 --out "$work/train-cuda"
step 45 "train --config cpu on cpu (5 steps, batch 16)" \
    "${train[@]}" --device cpu --steps 5 --out "$work/train-cpu"

echo "gpu_check: figures in $figures" >&2
exit "$failed"
