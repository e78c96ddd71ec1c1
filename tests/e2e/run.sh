#!/usr/bin/env bash
# Runs the browser tests against a built binary; builds nothing.
#   tests/e2e/run.sh target/release/ablation-planner
# Needs node >= 20, `npm ci` done here, and Chromium at /usr/bin/chromium (or $CHROMIUM).
set -euo pipefail
if [ $# -ne 1 ]; then echo "usage: $0 PATH/TO/ablation-planner" >&2; exit 2; fi
bin=$(realpath "$1")
[ -x "$bin" ] || { echo "not an executable: $bin" >&2; exit 2; }
cd "$(dirname "$0")"
[ -d node_modules/playwright-core ] || { echo "run npm ci in tests/e2e first" >&2; exit 2; }
ABLATION_BIN="$bin" exec node --test --test-concurrency=1 --test-timeout=180000 ui.test.mjs
