#!/usr/bin/env bash
# Debian's tools some tests drive as real processes: nginx (compose's balancer configuration,
# tests/deploy/test_balancer.py) and docker-compose (validates docker-compose.yml without an
# engine, tests/deploy/test_compose.py). Installed with apt-get where this runs as root; otherwise
# those tests skip, and this says so.
set -uo pipefail
missing=()
command -v nginx >/dev/null 2>&1 || [ -x /usr/sbin/nginx ] || missing+=(nginx-light)
command -v docker-compose >/dev/null 2>&1 || missing+=(docker-compose)
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}") >/dev/null 2>&1 \
    || echo "could not install ${missing[*]}: the tests that need them skip"
else
  echo "not root or no apt-get: ${missing[*]} not installed, the tests that need them skip"
fi
exit 0
