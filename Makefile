# toapos — set-up and everyday commands.  Quick start: `make demo`, `make test`.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed

.PHONY: install demo test test-slow bench lint clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/toapos demo --out demo-output

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadfile

test-slow: $(STAMP)
	$(BIN)/python -m pytest -n 2 --dist loadfile -m slow

bench: $(STAMP)
	$(BIN)/python -m benchmarks

# ruff's linter (pyflakes, pycodestyle, bugbear, isort, pyupgrade, numpy rules); the layout of
# continuation lines is hand-made, so `ruff format` is not enforced.
lint: $(STAMP)
	$(BIN)/ruff check toapos tests benchmarks

clean:
	rm -rf $(VENV) demo-output benchmarks/results .pytest_cache
