#!/usr/bin/env bash
# Lint and type checks on src/ and flows/ (configured in pyproject.toml: [tool.ruff], [tool.mypy]).
#   scripts/lint.sh          run ruff check, ruff format --check and mypy; exit 1 if any of them finds something
#   scripts/lint.sh --fix    apply ruff's safe fixes and formatting first (then check as above)
# `make test` runs this before pytest; whether its failure fails the build is the Makefile's LINT_STRICT.
set -uo pipefail
cd "$(dirname "$0")/.."
BIN=${LINT_BIN:-.venv/bin}
paths=(src flows)
for tool in ruff mypy; do
  if [ ! -x "$BIN/$tool" ]; then
    echo "lint: $BIN/$tool not found (install the test extra: make install-test)" >&2
    exit 1
  fi
done
if [ "${1:-}" = "--fix" ]; then
  "$BIN/ruff" check --fix --quiet "${paths[@]}"
  "$BIN/ruff" format --quiet "${paths[@]}"
fi
failed=()
echo "lint: ruff check ${paths[*]}"
"$BIN/ruff" check --output-format concise --quiet "${paths[@]}" || failed+=("ruff check")
echo "lint: ruff format --check ${paths[*]}"
"$BIN/ruff" format --check --output-format concise "${paths[@]}" || failed+=("ruff format")
echo "lint: mypy (files from pyproject.toml)"
"$BIN/mypy" --no-error-summary --hide-error-context || failed+=("mypy")
if [ ${#failed[@]} -gt 0 ]; then
  echo "lint: FAILED: ${failed[*]}" >&2
  exit 1
fi
echo "lint: ok"
