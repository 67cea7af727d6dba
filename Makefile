# make demo   set up .venv if needed, then run the end-to-end demo
# make test   set up .venv if needed, then run the test suite
# make bench  set up, then run every benchmark in quick mode
# make reproduce  set up, then demonstrations -> dataset -> training -> evaluation (scripts/reproduce.py; hours)
.PHONY: setup demo test bench lint reproduce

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

reproduce: setup
	.venv/bin/python scripts/reproduce.py
