# The two commands of the README: `make demo` and `make test`. Both create .venv when missing.
PYTHON ?= python3.11
VENV := .venv
# Debian/Ubuntu packages of the libraries the bpy wheel links but does not bundle (desktops have them)
BPY_LIBS := libgl1 libx11-6 libxext6 libxfixes3 libxi6 libxrender1 libxkbcommon0 libsm6 libice6 libxt6
PY := $(VENV)/bin/python

.PHONY: demo test extension clean

$(VENV)/.installed: requirements.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet -r requirements.txt
	@$(PY) -c "import bpy" >/dev/null || { echo "The bpy module does not load. On Linux it needs the system's X11 and GL libraries: apt-get install $(BPY_LIBS)" >&2; exit 1; }
	touch $@

extension: $(VENV)/.installed
	$(PY) scripts/build_extension.py --out dist

demo: extension
	$(PY) examples/demo.py --extension-dir dist --out out

test: $(VENV)/.installed
	$(PY) -m pytest

clean:
	rm -rf dist out
