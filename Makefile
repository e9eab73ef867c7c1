# Two entry points, each installs what it needs into .venv first.
#   make demo        runs the main job (examples/fisheye_demo.py: the fisheye recipe on the synthetic world)
#   make test        runs ruff, mypy (core and backends) and the test suite
#   make quickstart  the core API in one minute (examples/quickstart.py)
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# torch 2.14.1 + torchvision 0.29.1 are the pair that imports timm on these machines.
TORCH := torch==2.14.1 torchvision==0.29.1

.PHONY: demo quickstart test install clean

$(BIN)/.installed: pyproject.toml lab/pyproject.toml
	test -d $(VENV) || $(PY) scripts/check_install_space.py
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH)
	$(BIN)/pip install -q -e ".[all,dev]"
	$(BIN)/pip install -q -e lab
	touch $@

install: $(BIN)/.installed

demo: install
	$(BIN)/python examples/fisheye_demo.py

quickstart: install
	$(BIN)/python examples/quickstart.py

test: install
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/python -m pytest

clean:
	rm -rf $(VENV)
