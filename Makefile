# make demo   set up .venv if needed, then run the end-to-end demo
# make test   set up .venv if needed, then run the test suite
# make bench  set up, then run every benchmark in quick mode
.PHONY: setup demo test bench lint

setup:
	@bash scripts/setup.sh

demo: setup
	.venv/bin/compvla demo

test: setup
	.venv/bin/python -m pytest

bench: setup
	.venv/bin/python benchmarks/transport.py --quick

lint: setup
	.venv/bin/ruff check shared services tests benchmarks
