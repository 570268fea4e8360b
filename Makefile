# The two set-up commands (see README.md):
#   make demo   install and run the main job (pre-op + one intra-op capture) on the demo case
#   make test   install the test extras and run the test suite
.PHONY: install install-test demo test bench clean-demo

install:
	@bash scripts/install.sh

install-test:
	@bash scripts/install.sh test

demo: install
	.venv/bin/ralpmr demo cases/demo

test: install-test
	.venv/bin/python -m pytest -n 2 -q

bench: install
	for b in benchmarks/*.py; do .venv/bin/python $$b || exit 1; done

clean-demo:
	rm -rf cases/demo
