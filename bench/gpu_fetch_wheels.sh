#!/usr/bin/env bash
# Download the wheels bench/gpu_wheels.txt pins, for the GPU burst (bench/gpu_train.sh) on a machine without network.
# Run here, where pip reaches the registries:
#
#   bench/gpu_fetch_wheels.sh               # CPython 3.12 manylinux x86_64 (the device's Python) into .whl/
#   bench/gpu_fetch_wheels.sh 3.11 .whl-cp311   # the same set for this machine's Python, for the local offline proof
#
# No dependencies are resolved (--no-deps): the list names each wheel. Wheels in DEST that the list does not pin (an
# older version, say) are removed, since two versions of one distribution stop the install. Both folders are ignored
# by git (.gitignore); name the folder in the device call's carry.
set -euo pipefail
cd "$(dirname "$0")/.."
PYV=${1:-3.12}
DEST=${2:-.whl}
LIST=bench/gpu_wheels.txt
mapfile -t SPECS < <(sed -e 's/#.*//' -e 's/[[:space:]]//g' -e '/^$/d' "$LIST")
[ "${#SPECS[@]}" -gt 0 ] || { echo "$LIST pins no wheel" >&2; exit 1; }
mkdir -p "$DEST"
PLATFORMS=()
for p in manylinux_2_28_x86_64 manylinux_2_27_x86_64 manylinux_2_17_x86_64 manylinux2014_x86_64 manylinux1_x86_64; do
  PLATFORMS+=(--platform "$p")
done
python3 -m pip download -q --no-deps --only-binary=:all: --python-version "$PYV" --implementation cp \
  "${PLATFORMS[@]}" -d "$DEST" "${SPECS[@]}"
# keep exactly the pinned files: a wheel's name is NAME-VERSION-..., NAME with '_' for '-' (PEP 427)
keep=()
for spec in "${SPECS[@]}"; do
  name=${spec%%==*}
  keep+=("$(echo "$name" | tr 'A-Z-.' 'a-z__')-${spec#*==}-")
done
for f in "$DEST"/*.whl; do
  base=$(basename "$f" | tr '[:upper:]' '[:lower:]')
  ok=0
  for k in "${keep[@]}"; do
    case "$base" in "$k"*) ok=1 ;; esac
  done
  if [ "$ok" = 0 ]; then
    echo "removing $f (not pinned in $LIST)"
    rm -f -- "$f"
  fi
done
ls -l "$DEST"/*.whl
du -ch "$DEST"/*.whl | tail -1
