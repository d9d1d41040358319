# The two commands of the README: `make demo` and `make test`. Both create .venv when missing.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python

.PHONY: demo test extension clean

$(VENV)/.installed: requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -r requirements.txt
	touch $@

extension: $(VENV)/.installed
	$(PY) scripts/build_extension.py --out dist

demo: extension
	$(PY) examples/demo.py --extension-dir dist --out out

test: $(VENV)/.installed
	$(PY) -m pytest

clean:
	rm -rf dist out
