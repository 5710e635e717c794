#!/usr/bin/env bash
# Servers for the service's PostgreSQL + Redis + Celery tests (tests/service/test_postgres_celery.py), and the
# headless Chromium + chromedriver that the review page's browser test drives (tests/service/test_ui_browser.py).
#
# Sourced by .ci/run (which then runs `make test`), or run directly (`bash .ci/services.sh`), which prints the
# `export` lines the tests read. It starts PostgreSQL and Redis when the machine has them but they are not
# running, installs them from the distribution when they are missing and we are root with apt-get, and exports
#   CALIBBEV_TEST_POSTGRES_URL   postgresql+psycopg://calibbev:calibbev@127.0.0.1:<port>/postgres (a role that may
#                                create databases; each test run makes its own database)
#   CALIBBEV_TEST_REDIS_URL      redis://127.0.0.1:6379/15
# Idempotent and quiet (details in /tmp/calibbev-services.log). It never fails the caller: a server that cannot be
# started leaves its variable unset and the tests that need it skip, saying why.

_calibbev_services() {
  local log=/tmp/calibbev-services.log
  local as_root=0
  [ "$(id -u)" = "0" ] && as_root=1
  _cb_apt() {  # install Debian packages, bounded in time (CI has 90 minutes in all)
    [ "$as_root" = 1 ] && command -v apt-get >/dev/null 2>&1 || return 1
    export DEBIAN_FRONTEND=noninteractive
    timeout 300 apt-get install -y -qq "$@" >>"$log" 2>&1 && return 0
    timeout 300 apt-get update -qq >>"$log" 2>&1 && timeout 300 apt-get install -y -qq "$@" >>"$log" 2>&1
  }

  # --- Redis ---------------------------------------------------------------------------------------------------------
  command -v redis-server >/dev/null 2>&1 || _cb_apt redis-server
  if command -v redis-server >/dev/null 2>&1; then
    if ! redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1; then
      redis-server --port 6379 --bind 127.0.0.1 --daemonize yes --save '' --appendonly no --dir /tmp \
        --logfile /tmp/calibbev-redis.log >>"$log" 2>&1
      for _ in $(seq 50); do redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1 && break; sleep 0.1; done
    fi
    if redis-cli -h 127.0.0.1 -p 6379 ping >/dev/null 2>&1; then
      export CALIBBEV_TEST_REDIS_URL=redis://127.0.0.1:6379/15
    fi
  fi

  # --- Chromium (Debian's browser and its driver; Selenium is told their paths, so nothing is downloaded) ---------
  { command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; } || _cb_apt chromium chromium-driver

  # --- PostgreSQL ----------------------------------------------------------------------------------------------------
  command -v pg_lsclusters >/dev/null 2>&1 || _cb_apt postgresql
  if command -v pg_lsclusters >/dev/null 2>&1; then
    local line ver name port status
    line=$(pg_lsclusters -h 2>/dev/null | head -n 1)
    if [ -z "$line" ] && [ "$as_root" = 1 ]; then
      ver=$(ls /usr/lib/postgresql 2>/dev/null | sort -V | tail -n 1)
      [ -n "$ver" ] && pg_createcluster "$ver" main >>"$log" 2>&1
      line=$(pg_lsclusters -h 2>/dev/null | head -n 1)
    fi
    if [ -n "$line" ]; then
      read -r ver name port status _ <<<"$line"
      if [ "$status" != "online" ]; then
        pg_ctlcluster "$ver" "$name" start >>"$log" 2>&1
      fi
      for _ in $(seq 100); do pg_isready -q -h 127.0.0.1 -p "$port" >/dev/null 2>&1 && break; sleep 0.1; done
      if pg_isready -q -h 127.0.0.1 -p "$port" >/dev/null 2>&1; then
        if [ "$as_root" = 1 ] && command -v runuser >/dev/null 2>&1; then
          runuser -u postgres -- psql -p "$port" -qtAc \
            "DO \$\$BEGIN IF NOT EXISTS (SELECT FROM pg_roles WHERE rolname = 'calibbev') THEN
               CREATE ROLE calibbev LOGIN CREATEDB PASSWORD 'calibbev'; END IF; END\$\$;" >>"$log" 2>&1
        fi
        export CALIBBEV_TEST_POSTGRES_URL="postgresql+psycopg://calibbev:calibbev@127.0.0.1:${port}/postgres"
      fi
    fi
  fi
  local pg=unavailable rd=unavailable br=unavailable
  [ -n "${CALIBBEV_TEST_POSTGRES_URL:-}" ] && pg=up
  [ -n "${CALIBBEV_TEST_REDIS_URL:-}" ] && rd=up
  [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ] && br=installed
  echo "services: postgresql $pg, redis $rd, chromium $br (details: $log)" >&2
  return 0
}

_calibbev_services || true
unset -f _calibbev_services _cb_apt 2>/dev/null || true

if [ "${BASH_SOURCE[0]}" = "$0" ]; then  # executed, not sourced: print the variables for the caller
  [ -n "${CALIBBEV_TEST_POSTGRES_URL:-}" ] && echo "export CALIBBEV_TEST_POSTGRES_URL=$CALIBBEV_TEST_POSTGRES_URL"
  [ -n "${CALIBBEV_TEST_REDIS_URL:-}" ] && echo "export CALIBBEV_TEST_REDIS_URL=$CALIBBEV_TEST_REDIS_URL"
  exit 0
fi
