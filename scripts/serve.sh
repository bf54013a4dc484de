#!/usr/bin/env bash
# Quick start, command 1: set up .venv/ and run the lab server on simulated arms
# (SQLite file ./encbilat.db). Extra arguments go to `encbilat serve`.
source "$(dirname "${BASH_SOURCE[0]}")/_venv.sh"
if [ -f web/package-lock.json ] && [ ! -d web/node_modules ]; then
  (cd web && npm ci --no-audit --no-fund --silent)   # uPlot for the console (no CDN)
fi
exec .venv/bin/encbilat serve "$@"
