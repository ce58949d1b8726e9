#!/bin/sh
# The quantization report on briefly trained models (tools/reference/train_synthetic.py).
#
#   tools/reference/quant_report.sh [DIR]     (default DIR: ${TMPDIR:-/tmp}/stairnet-synthetic)
#
# 1. trains mobilenetv2_100 (224x224) and mobilenetv1_025 (96x96) on the procedural 4-class
#    terrain task into DIR, unless DIR already holds all six files (then they are reused);
#    about 10 minutes per model on 2 cores;
# 2. cargo build --release --bin stairnet;
# 3. target/release/stairnet quant-report --dataset DIR --output DIR/report.md
#    (f16 / dynamic-int8 / int16x8 / int8 vs float32: top-1 agreement, logit SQNR, latency).
#
# The Python interpreter is $STAIRNET_REF_PY (default ~/stairnet-ref/bin/python, see README.md);
# extra arguments for train_synthetic.py can be given in $TRAIN_SYNTHETIC_ARGS.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
dir=${1:-${TMPDIR:-/tmp}/stairnet-synthetic}
py=${STAIRNET_REF_PY:-$HOME/stairnet-ref/bin/python}

missing=0
for arch in mobilenetv2_100 mobilenetv1_025; do
    for f in "$arch.safetensors" "$arch.calibration.safetensors" "$arch.heldout.safetensors"; do
        [ -s "$dir/$f" ] || missing=1
    done
done
if [ "$missing" = 1 ]; then
    echo "== training the synthetic-task models into $dir" >&2
    # shellcheck disable=SC2086
    "$py" "$here/train_synthetic.py" --out "$dir" --arch all ${TRAIN_SYNTHETIC_ARGS:-}
else
    echo "== reusing the trained models in $dir (delete the directory to retrain)" >&2
fi

cd "$repo"
cargo build --release --bin stairnet
target/release/stairnet quant-report --dataset "$dir" --output "$dir/report.md"
echo "== wrote $dir/report.md" >&2
