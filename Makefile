# Set-up is part of every target: a fresh machine needs only `make demo` or `make test`.
VENV     := .venv
PY       := $(VENV)/bin/python
STAMP    := $(VENV)/.installed
APT_PKGS := libegl1 libgl1 libglx0 libx11-6 libudev1 libusb-1.0-0 libvulkan1 \
            mesa-vulkan-drivers xvfb xauth xdotool imagemagick g++ ninja-build
DEMO_DIR ?= demo

.PHONY: all setup system test demo bench reproduce-check clean

all: test

# Debian packages Open3D's renderer and the GUI tests link against, and the compiler and ninja that build
# sim/native.cpp (skipped when present).
system:
	@missing=""; for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

# torch==2.13.0 first: that pin is the CPU build here; a looser spec pulls a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV) || { rm -rf $(VENV); \
	  echo "make: python3 -m venv failed (on Debian: apt-get install python3-venv)"; exit 2; }
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	$(PY) -c "from sim import native; assert native.module() is not None"   # build the compiled transfers once
	touch $(STAMP)

setup: system $(STAMP)

test: setup
	$(PY) -m pytest -q -p no:cacheprovider -n 2 --dist loadfile --no-loadscope-reorder tests

demo: setup
	$(PY) scripts/demo.py $(DEMO_DIR)

bench: setup
	$(PY) bench/sim_bench.py
	$(PY) bench/edit_bench.py
	$(PY) bench/propagate_bench.py
	$(PY) bench/locality_bench.py
	$(PY) bench/gui_bench.py
	$(PY) bench/window_floor_bench.py
	$(PY) bench/large_grid_bench.py
	$(PY) bench/pressure_bench.py
	$(PY) bench/allocator_bench.py
	$(PY) bench/pose_bench.py
	$(PY) bench/highres_bench.py
	xvfb-run -a -s "-screen 0 1280x800x24" $(PY) bench/gil_bench.py
	$(PY) bench/dambreak_bench.py --cells 16 32 64 --phiflow --out bench/results/dambreak.json

# the four reproductions at their preview scale, from scratch in a new folder and without videos
# (about 2 min here): exit 1 when an edit no longer does what its figure shows (summary.json's
# falls_short), which the suite's tiny runs are too coarse to tell. A new folder, because a rerun
# reuses finished parents and passes, which would measure the old code's frames again
reproduce-check: setup
	d=$$(mktemp -d /tmp/liquidctl-reproduce-check.XXXXXX) && echo "reproduce-check: $$d" && \
	  $(PY) -m liquidctl reproduce --all --check --no-video --out $$d

clean:
	rm -rf $(VENV) $(DEMO_DIR) bench/results
