# raymvs: two commands on a fresh Debian machine with Python 3.11 (see README.md)
#   make demo   set everything up in .venv and reconstruct the bundled example
#   make test   set everything up in .venv and run the test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.raymvs-installed

.PHONY: setup demo test lint clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	@# open3d's wheel needs libusb-1.0 from Debian
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		$$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq libusb-1.0-0; \
	fi
	@[ -x $(BIN)/python ] || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	@# the CPU build of torch first: an unpinned torch would pull a multi-GB CUDA build
	$(BIN)/python -m pip install -q torch==2.13.0
	@# the extra ray: --executor ray and its tests (tests/test_ray_executor.py)
	$(BIN)/python -m pip install -q -e '.[dev,ray]'
	@touch $(STAMP)

demo: setup
	$(BIN)/raymvs reconstruct examples/tabletop/images examples/out/tabletop.ply --max-size 320
	$(BIN)/raymvs view examples/out/tabletop.ply --png examples/out/tabletop.png

test: setup
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff format --check raymvs_cli tests benchmarks weights_recipe
	$(BIN)/ruff check raymvs_cli tests benchmarks weights_recipe

clean:
	rm -rf $(VENV) examples/out
