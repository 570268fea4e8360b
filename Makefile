# The two set-up commands (see README.md):
#   make demo   install and run the main job (pre-op + one intra-op capture) on the demo case
#   make test   install the test extras, run the lint/type checks (scripts/lint.sh) and the test suite
.PHONY: install install-test demo lint test bench clean-demo

install:
	@bash scripts/install.sh

install-test:
	@bash scripts/install.sh test

demo: install
	.venv/bin/ralpmr demo cases/demo

# LINT_STRICT=1 makes lint findings (scripts/lint.sh: ruff + mypy) fail `make test`; at 0 they are reported only.
# src/ and flows/ are lint-clean: a new finding fails the build (LINT_STRICT=0 make test to only report).
LINT_STRICT ?= 1

lint: install-test
	@bash scripts/lint.sh

test: install-test
	@bash scripts/lint.sh || { [ "$(LINT_STRICT)" = 1 ] && exit 1; echo "lint: findings reported above; not fatal while LINT_STRICT=0"; }
	.venv/bin/python -m pytest -n 2 -q

bench: install
	for b in benchmarks/*.py; do .venv/bin/python $$b || exit 1; done

clean-demo:
	rm -rf cases/demo
