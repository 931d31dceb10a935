# FITE avatar service: one entry point for install, tests, benchmarks and the demo.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed
export PYOPENGL_PLATFORM := osmesa

.PHONY: install system-deps test test-quick bench demo lint format clean

install: $(STAMP)

# Debian packages the project needs at run time: OSMesa for off-screen float rendering;
# libGL and libOpenGL, which pymeshlab loads at import.
SYSTEM_LIBS := libOSMesa.so.8:libosmesa6 libGL.so.1:libgl1 libOpenGL.so.0:libopengl0
system-deps:
	@missing=""; for pair in $(SYSTEM_LIBS); do \
	  lib=$${pair%%:*}; pkg=$${pair##*:}; \
	  ldconfig -p | grep -q "$$lib" || missing="$$missing $$pkg"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing$$missing (apt-get)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	fi

# torch==2.13.0 first: it resolves to the local CPU build (an unpinned torch pulls CUDA).
# pyrender 0.1.45 pins PyOpenGL 3.1.0, which lacks OSMesaCreateContextAttribs: install
# pyrender, then PyOpenGL 3.1.10 over it.
$(STAMP): pyproject.toml | system-deps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q torch==2.13.0
	$(PIP) install -q -e '.[dev]'
	$(PIP) install -q pyrender==0.1.45
	$(PIP) install -q PyOpenGL==3.1.10
	touch $(STAMP)

test: install
	$(PY) -m pytest -q

test-quick: install
	$(PY) -m pytest -q -m "not slow"

bench: install
	$(PY) -m bench

# The main job end to end on the built-in body and data, with short cpu-preset runs (10-20 min
# on 2 cores): synthetic skirt scans -> diffused skinning -> stage one (template) -> stage two
# (avatar) -> the built-in dance animated as PLY point clouds in out/demo/dance/.
FITE := $(VENV)/bin/fite
DEMO := out/demo
DEMO_STEPS ?= 300
DANCE := fite_core/data/assets/motions/dance_127f.npz
demo: install
	$(FITE) synth $(DEMO)/data --outfits skirt --frames 24 --seed 0
	$(FITE) skinning default $(DEMO)/skinning.npz --res 64 --float16
	$(FITE) template $(DEMO)/data/skirt --skinning $(DEMO)/skinning.npz --preset cpu --steps $(DEMO_STEPS) \
	  --out $(DEMO)/skirt_template.npz
	$(FITE) avatar train $(DEMO)/data/skirt --templates $(DEMO)/skirt_template.npz --preset cpu \
	  --steps $(DEMO_STEPS) --out $(DEMO)/avatar.pt
	$(FITE) animate $(DEMO)/avatar.pt --outfit skirt --poses $(DANCE) --out $(DEMO)/dance
	@echo "demo done: $(DEMO)/dance/frame_*.ply (127 frames, x y z nx ny nz)"

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: install
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache
