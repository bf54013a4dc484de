#!/usr/bin/env bash
# Quick start, command 2: set up .venv/ (and, as root, Debian's chromium for the browser
# tests), then run ruff and the whole pytest suite. Extra arguments go to pytest.
source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
need=()
[ -x /usr/bin/chromium ] || need+=(chromium)        # the console's browser tests
command -v ip >/dev/null || need+=(iproute2)        # the two-namespace node test
if [ ${#need[@]} -gt 0 ] && [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
  echo "installing Debian packages for the tests: ${need[*]}"
  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null) \
    || echo "warning: could not install ${need[*]}; the tests that need them will fail" >&2
fi
if [ -f web/package-lock.json ] && [ ! -d web/node_modules ]; then
  (cd web && npm ci --no-audit --no-fund --silent)
fi
.venv/bin/ruff check .
.venv/bin/mypy  # the library, configured in pyproject.toml [tool.mypy]
set +e
.venv/bin/python -m pytest "$@"
rc=$?
set -e
# pytest exits 5 when no test was collected: that is a failure of the suite, not a pass.
exit $rc
