# raymvs: two commands on a fresh Debian machine with Python 3.11 (see README.md)
#   make demo   set everything up in .venv and reconstruct the bundled example
#   make test   set everything up in .venv and run the test suite
#   make lint   ruff format --check and ruff check (after the same set-up)
#   make clean  remove .venv and examples/out
#
# Settings, on the command line (make VAR=VALUE setup); after a set-up, `make clean` first:
#   PYTHON  the interpreter that creates .venv (default python3; raymvs needs 3.10-3.13)
#   TORCH   pip's arguments for PyTorch, installed before raymvs. The default, torch==2.13.0,
#           is the CPU build on this project's machines (a local wheel). Elsewhere on Linux
#           plain PyPI gives the multi-GB CUDA build; for the CPU one (README, Install):
#             make TORCH='torch --index-url https://download.pytorch.org/whl/cpu' setup
#           TORCH= (empty) installs none first: pip then takes torch as raymvs requires it.
PYTHON ?= python3
TORCH  ?= torch==2.13.0
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.raymvs-installed

# libusb-1.0, which open3d's wheels load: open3d 0.20's Linux wheel needs libusb-1.0.so.0 from
# the system (the 0.18 and 0.19 wheels need none), its macOS arm64 wheel Homebrew's
# /opt/homebrew/opt/libusb/lib/libusb-1.0.0.dylib. LIBUSB is the name that ld and ctypes know.
LIBUSB      := usb-1.0
LIBUSB_DEB  := libusb-1.0-0
# exits 0 when libusb-1.0 is there: ldconfig's cache (also in /sbin, /usr/sbin, which are not
# on a Debian user's PATH), Homebrew's copy, or loading it with ctypes; never needs root
LIBUSB_FOUND = ( for l in $$(command -v ldconfig) /sbin/ldconfig /usr/sbin/ldconfig; do \
		[ -x "$$l" ] && "$$l" -p 2>/dev/null | grep -q 'lib$(LIBUSB)\.so' && exit 0; \
	done; \
	[ "$(LIBUSB)" = usb-1.0 ] && [ -e /opt/homebrew/opt/libusb/lib/libusb-1.0.0.dylib ] && exit 0; \
	$(PYTHON) -c "import ctypes, ctypes.util, sys; n = ctypes.util.find_library('$(LIBUSB)'); \
		sys.exit(1) if n is None else ctypes.CDLL(n)" >/dev/null 2>&1 )

.PHONY: setup venv-check libusb install demo test lint clean

# the checks run every time; the installation only when .venv is missing, was removed as
# broken, or pyproject.toml changed (a second make, so that it sees what venv-check removed)
setup: venv-check libusb
	@$(MAKE) --no-print-directory install

install: $(STAMP)
	@:

# a .venv that a failed `python3 -m venv` left (no bin/pip), or whose python does not run
# (for instance the interpreter it was made from is gone), is removed and made again
venv-check:
	@if [ -e $(VENV) ] && ! { [ -x $(BIN)/pip ] && $(BIN)/python -c 'import pip' >/dev/null 2>&1; }; then \
		echo "$(VENV) is broken (no $(BIN)/pip, or $(BIN)/python does not run): making it again"; \
		rm -rf $(VENV); \
	fi

libusb:
	@if $(LIBUSB_FOUND); then :; \
	elif [ "$$(uname -s)" = Darwin ]; then \
		echo "note: open3d needs libusb, not found; install it with: brew install libusb"; \
	elif command -v apt-get >/dev/null 2>&1 && [ -f /etc/debian_version ]; then \
		SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
		echo "libusb-1.0 not found (open3d needs it): $${SUDO:+sudo }apt-get install $(LIBUSB_DEB)"; \
		{ $$SUDO apt-get update -qq && $$SUDO apt-get install -y -qq $(LIBUSB_DEB); } || { \
			echo "error: could not install $(LIBUSB_DEB); run: $${SUDO:+sudo }apt-get install $(LIBUSB_DEB)" >&2; \
			exit 1; }; \
	elif command -v dnf >/dev/null 2>&1; then \
		echo "note: open3d needs libusb-1.0, not found; install it with: sudo dnf install libusb1"; \
	elif command -v pacman >/dev/null 2>&1; then \
		echo "note: open3d needs libusb-1.0, not found; install it with: sudo pacman -S libusb"; \
	elif command -v zypper >/dev/null 2>&1; then \
		echo "note: open3d needs libusb-1.0, not found; install it with: sudo zypper install libusb-1_0-0"; \
	else \
		echo "note: open3d needs libusb-1.0 (libusb-1.0.so.0), not found; install it with the system's package manager"; \
	fi

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { \
		echo "error: $(PYTHON) not found: install Python 3.10-3.13, or make PYTHON=/path/to/python3" >&2; \
		exit 1; }
	@[ -x $(BIN)/python ] || $(PYTHON) -m venv $(VENV) || { \
		rm -rf $(VENV); \
		echo "error: '$(PYTHON) -m venv $(VENV)' failed (its message is above)" >&2; \
		if [ -f /etc/debian_version ]; then \
			SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
			PKG=$$($(PYTHON) -c 'import sys; print("python%d.%d-venv" % sys.version_info[:2])' 2>/dev/null || echo python3-venv); \
			echo "On Debian/Ubuntu the venv module is a package of its own: $${SUDO:+sudo }apt-get install $$PKG" >&2; \
		fi; \
		exit 1; }
	$(BIN)/python -m pip install -q --upgrade pip
	@# PyTorch first (TORCH above): an unpinned torch from PyPI would be the multi-GB CUDA build
	$(if $(strip $(TORCH)),$(BIN)/python -m pip install -q $(TORCH))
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
