#!/usr/bin/env bash
# The one command: build stairnet (release) and compare it with ONNX Runtime and LiteRT
# on the same weights; prints a Markdown table and rewrites its section of BENCHMARKS.md.
#
#   tools/peers/run.sh                       # build the work tree, MobileNetV2 fixture, T=1,2
#   tools/peers/run.sh --head                # build exactly HEAD (git archive into /tmp), not the work tree
#   tools/peers/run.sh --stairnet BIN        # use a prebuilt binary, no build
#   tools/peers/run.sh --no-write --rounds 2 --runs 30     # quick look; any compare.py flag passes through
#   tools/peers/run.sh --arch mobilenetv1_025 --input-size 96
#   tools/peers/run.sh --head --precision int8     # quantized peers (LiteRT int8, ORT QDQ) vs `stairnet quantize`
#   tools/peers/run.sh --precision int8 --stairnet-weights Q.safetensors   # a prebuilt stairnet int8 file
#   (--precision: f32 int8 dynamic-int8 f16 int16x8; --calibration CAL: the images for every engine)
#
# Python: $STAIRNET_PEER_PY (default ~/stairnet-peers/bin/python), a venv OUTSIDE the repo made with
#   python3 -m venv ~/stairnet-peers && ~/stairnet-peers/bin/pip install -r tools/peers/requirements.txt
set -euo pipefail

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd "$here/../.." && pwd)
py=${STAIRNET_PEER_PY:-$HOME/stairnet-peers/bin/python}
if [[ ! -x $py ]]; then
    echo "run.sh: no Python at $py; create the venv (see tools/peers/README.md) or set STAIRNET_PEER_PY" >&2
    exit 2
fi

orig=("$@")
mode=tree
bin=
pass=()
while (($#)); do
    case $1 in
        --head) mode=head ;;
        --stairnet) bin=$2; shift ;;
        --stairnet=*) bin=${1#--stairnet=} ;;
        --commit | --commit=*) echo "run.sh: --commit is set by run.sh itself" >&2; exit 2 ;;
        *) pass+=("$1") ;;
    esac
    shift
done

cd "$repo"
sha=$(git rev-parse --short=12 HEAD)
if [[ -n $bin ]]; then
    commit="binary $bin (HEAD of the work tree was $sha)"
elif [[ $mode == head ]]; then
    # Exactly the committed HEAD: no uncommitted edits of others slip into the measurement.
    src=${TMPDIR:-/tmp}/stairnet-peers/src-$sha
    if [[ ! -f $src/Cargo.toml ]]; then
        mkdir -p "$src"
        git archive HEAD | tar -x -C "$src"
    fi
    target=${STAIRNET_PEER_TARGET:-${TMPDIR:-/tmp}/stairnet-peers/target}
    echo "run.sh: building HEAD $sha in $src (target $target)" >&2
    (cd "$src" && CARGO_TARGET_DIR=$target cargo build --release -q --bin stairnet)
    bin=$target/release/stairnet
    commit="$sha (clean HEAD, cargo build --release)"
else
    echo "run.sh: cargo build --release --bin stairnet (work tree)" >&2
    cargo build --release -q --bin stairnet
    bin=$repo/target/release/stairnet
    dirty=$(git status --porcelain --untracked-files=normal -- Cargo.toml Cargo.lock src ops engine models tools/src | wc -l)
    if ((dirty)); then
        commit="$sha + uncommitted changes in $dirty source file(s) (work tree, cargo build --release)"
    else
        commit="$sha (work tree clean, cargo build --release)"
    fi
fi

cmdline="tools/peers/run.sh"
for a in "${orig[@]}"; do
    if [[ $a =~ ^[A-Za-z0-9_./=,:@%+-]+$ ]]; then cmdline+=" $a"; else cmdline+=" $(printf '%q' "$a")"; fi
done
export STAIRNET_PEER_CMDLINE=$cmdline
exec "$py" "$here/compare.py" --stairnet "$bin" --commit "$commit" "${pass[@]}"
