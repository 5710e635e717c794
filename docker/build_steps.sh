#!/usr/bin/env bash
# The pip steps of docker/Dockerfile.cpu, run in a throwaway venv, for machines without a Docker engine (CI).
#
#   docker/build_steps.sh            install torch, then the project with its celery/postgres extras and the client,
#                                    then run the image's smoke check (calibbev --version, imports)
#   docker/build_steps.sh --dry-run  only resolve those installs (pip install --dry-run): every requirement has a
#                                    release that fits; nothing is installed
#
# TORCH_SPEC (default torch==2.13.0) and TORCH_INDEX_URL (default: none, i.e. pip's configured index; the
# Dockerfile uses the PyTorch CPU index) mirror the Dockerfile's build arguments. VENV picks the venv folder
# (default: a new temporary one, removed at the end), PYTHON the interpreter (default python3).
set -euo pipefail
mode=install
if [ "${1:-}" = "--dry-run" ]; then mode=dry-run; fi
repo=$(cd "$(dirname "$0")/.." && pwd)
python=${PYTHON:-python3}
torch_spec=${TORCH_SPEC:-torch==2.13.0}
index=()
if [ -n "${TORCH_INDEX_URL:-}" ]; then index=(--index-url "$TORCH_INDEX_URL"); fi
cleanup=
venv=${VENV:-}
if [ -z "$venv" ]; then
  cleanup=$(mktemp -d)
  venv=$cleanup/venv
  trap 'rm -rf "$cleanup"' EXIT
fi
export PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1
"$python" -m venv "$venv"
pip=("$venv/bin/python" -m pip)
if [ "$mode" = dry-run ]; then
  # One resolution of everything the image installs (torch first in the Dockerfile; here together, same result).
  "${pip[@]}" install --quiet --dry-run --ignore-installed --report "$venv/report.json" "${index[@]}" \
    "$torch_spec" "$repo[celery,postgres]" "$repo/clients/python"
  "$venv/bin/python" - "$venv/report.json" <<'PY'
import json, sys
report = json.load(open(sys.argv[1]))
names = sorted(i["metadata"]["name"].lower() for i in report["install"])
need = {"torch", "calibbev", "calibbev-client", "fastapi", "celery", "psycopg", "redis", "sqlalchemy", "alembic"}
missing = need - set(names)
if missing:
    sys.exit(f"the resolution lacks {sorted(missing)}")
print(f"resolved {len(names)} distributions: " + ", ".join(names))
PY
  exit 0
fi
"${pip[@]}" install --quiet "${index[@]}" "$torch_spec"
"${pip[@]}" install --quiet "$repo[celery,postgres]" "$repo/clients/python"
"$venv/bin/calibbev" --version
"$venv/bin/python" -c "import service.app, service.worker, calibbev_client; print('imports ok')"
