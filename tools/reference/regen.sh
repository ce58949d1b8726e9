#!/usr/bin/env bash
# Regenerate every reference fixture in tests/fixtures/ from the PyTorch scripts.
#
#   tools/reference/regen.sh           rewrite tests/fixtures/ in place
#   tools/reference/regen.sh --check   regenerate into a temp dir and compare byte for byte
#                                      with the committed files (exit 1 on any difference)
#
# Interpreter: $STAIRNET_REF_PY (default ~/stairnet-ref/bin/python), a venv made from
# tools/reference/requirements.txt outside the repository. CPU only, one thread.
set -euo pipefail

PY="${STAIRNET_REF_PY:-$HOME/stairnet-ref/bin/python}"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
FIXTURES="$(cd "$HERE/../.." && pwd)/tests/fixtures"

# One generator script per architecture family; each takes --out DIR and only
# touches its own case directories and its own entries of DIR/cases.json.
SCRIPTS=(
  make_mobilenetv2.py
  make_mobilenetv1.py
  make_mobilevit.py
  make_temporal.py    # reads the mnv2_timm_w035_64x48_b2_f32 weights
  make_quantized.py   # after the float scripts: reads their weight files
)

if [[ ! -x "$PY" ]]; then
  echo "regen.sh: no python at $PY; create the venv (see tools/reference/README.md) or set STAIRNET_REF_PY" >&2
  exit 2
fi

export PYTHONDONTWRITEBYTECODE=1 CUDA_VISIBLE_DEVICES="" OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 PYTHONHASHSEED=0

mode="${1:-}"
case "$mode" in
  "")
    out="$FIXTURES" ;;
  --check)
    out="$(mktemp -d "${TMPDIR:-/tmp}/stairnet-regen-check.XXXXXX")"
    trap 'rm -rf "$out"' EXIT
    [[ -f "$FIXTURES/cases.json" ]] && cp "$FIXTURES/cases.json" "$out/cases.json" ;;
  *)
    echo "usage: $0 [--check]" >&2; exit 2 ;;
esac

for s in "${SCRIPTS[@]}"; do
  echo "== $s" >&2
  "$PY" "$HERE/$s" --out "$out"
done

# Independent numpy-only re-implementation re-checks every file just written.
echo "== check_fixtures.py" >&2
"$PY" "$HERE/check_fixtures.py" --fixtures "$out"
echo "== check_mobilevit.py" >&2
"$PY" "$HERE/check_mobilevit.py" --fixtures "$out"

if [[ "$mode" == "--check" ]]; then
  status=0
  while IFS= read -r -d '' f; do
    rel="${f#"$out"/}"
    if ! cmp -s "$f" "$FIXTURES/$rel"; then
      echo "DIFFERS: tests/fixtures/$rel" >&2; status=1
    fi
  done < <(find "$out" -type f -print0 | sort -z)
  [[ $status == 0 ]] && echo "regen.sh --check: all regenerated files are byte-identical to tests/fixtures" >&2
  exit $status
fi
(cd "$FIXTURES" && du -sh . >&2)
