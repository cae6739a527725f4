# LTR2 workspace. Every target runs in the workspace environment through scripts/env.sh
# (venv first on PATH, devel/setup.bash sourced).
SHELL := /bin/bash
.DEFAULT_GOAL := help
ENV := scripts/env.sh

.PHONY: help setup test lint check-launch pytest rostest demo fuzz clean distclean

help:
	@echo "make setup         apt + venv + pip + catkin_make (idempotent; seconds when done)"
	@echo "make test          setup, then ruff, launch-file check, pytest, rostest"
	@echo "make demo          setup, then ltr2 demo --out runs/demo"
	@echo "make fuzz          setup, then 60 s of corrupted bags and routes fed to their readers (runs/fuzz/)"
	@echo "make lint          ruff check . and the import contract (.importlinter)"
	@echo "make check-launch  static check of launch/*.launch and tests/rostest/*.test"
	@echo "make clean         remove build/, devel/, caches and stamps (keeps .venv)"
	@echo "make distclean     clean, and remove .venv too"
	@echo "Run anything in the environment: scripts/env.sh CMD  (or: source scripts/env.sh)"

setup:
	@bash scripts/setup.sh

test: setup
	@bash scripts/run_tests.sh

lint: setup
	@$(ENV) ruff check .
	@$(ENV) scripts/lint_imports.sh

check-launch: setup
	@$(ENV) python3 scripts/check_launch.py

pytest: setup
	@$(ENV) python3 -m pytest -q tests/

rostest: setup
	@set -e; for t in tests/rostest/*.test; do [ -e "$$t" ] || continue; \
	  echo "=== rostest $$t ==="; \
	  scripts/rostest.sh "$$t"; done

demo: setup
	@$(ENV) ltr2 demo --out runs/demo

fuzz: setup
	@$(ENV) python3 scripts/fuzz_readers.py --seconds 60 --out runs/fuzz/readers.json

clean:
	rm -rf build devel install .stamps .pytest_cache .ruff_cache
	find . -path ./.venv -prune -o -name __pycache__ -type d -prune -exec rm -rf {} +
	find src -maxdepth 3 -name '*.egg-info' -type d -prune -exec rm -rf {} +

distclean: clean
	rm -rf .venv
