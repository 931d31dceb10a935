# FITE avatar service: one entry point for install, tests, benchmarks and the demo.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed
export PYOPENGL_PLATFORM := osmesa

.PHONY: install viewer system-deps test test-quick bench demo demo-cli serve openapi lint format clean

install: $(STAMP) viewer

# Debian packages the project needs: OSMesa for off-screen rendering; libGL and libOpenGL, which
# pymeshlab loads at import; Chromium for the viewer's browser test; Node.js and npm, which build
# the viewer's bundle.
SYSTEM_LIBS := libOSMesa.so.8:libosmesa6 libGL.so.1:libgl1 libOpenGL.so.0:libopengl0
SYSTEM_BINS := chromium:chromium npm:npm
system-deps:
	@missing=""; for pair in $(SYSTEM_LIBS); do \
	  lib=$${pair%%:*}; pkg=$${pair##*:}; \
	  ldconfig -p | grep -q "$$lib" || missing="$$missing $$pkg"; \
	done; \
	for pair in $(SYSTEM_BINS); do \
	  bin=$${pair%%:*}; pkg=$${pair##*:}; \
	  command -v "$$bin" >/dev/null || missing="$$missing $$pkg"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing$$missing (apt-get)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	fi

# torch==2.13.0 first: it resolves to the local CPU build (an unpinned torch pulls CUDA). TORCH_INDEX
# (empty: pip's configured indexes) is where it comes from instead; the Dockerfile sets PyTorch's CPU index
# (https://download.pytorch.org/whl/cpu). INSTALL_EXTRAS: the optional dependencies (the image has none).
TORCH_INDEX ?=
INSTALL_EXTRAS ?= dev
# pyrender 0.1.45 pins PyOpenGL 3.1.0, which lacks OSMesaCreateContextAttribs: pyproject.toml lists
# pyrender's other requirements with PyOpenGL 3.1.10, and pyrender goes in last without its pin
# (--no-deps), so that pip has no conflict to report.
$(STAMP): pyproject.toml | system-deps
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))
	$(PIP) install -q -e '.$(if $(INSTALL_EXTRAS),[$(INSTALL_EXTRAS)])'
	$(PIP) install -q --no-deps pyrender==0.1.45
	touch $(STAMP)

# The web viewer's bundle (three.js from the npm registry, bundled by esbuild) into api/http/viewer/dist/,
# served at /viewer: npm ci again only when the lock file changes, the bundle again only when a source does.
VIEWER := api/http/viewer
VIEWER_MODULES := $(VIEWER)/node_modules/.package-lock.json
VIEWER_BUNDLE := $(VIEWER)/dist/viewer.js
viewer: $(VIEWER_BUNDLE)

$(VIEWER_MODULES): $(VIEWER)/package.json $(VIEWER)/package-lock.json | system-deps
	cd $(VIEWER) && npm ci --no-audit --no-fund
	touch $@

$(VIEWER_BUNDLE): $(VIEWER_MODULES) $(VIEWER)/build.mjs $(wildcard $(VIEWER)/src/*)
	cd $(VIEWER) && npm run --silent build

# Every test, over both cores (pyproject.toml's addopts: -n 2, the 30 slowest listed), with the line
# coverage of fite_core, api and worker (in-process code: the live stacks' subprocesses are not
# measured) summed up in one line; `make test-quick` skips the slow tests and coverage.
test: install
	$(PY) -m pytest -q --cov --cov-report=
	@echo "line coverage of fite_core, api and worker: $$($(PY) -m coverage report --format=total)%"

test-quick: install
	$(PY) -m pytest -q -m "not slow"

bench: install
	$(PY) -m bench

# The main job through the service (10-20 min on 2 cores): `fite serve` (API, a worker per queue,
# an embedded Redis), synthetic skirt scans uploaded with the Python client, stage one and stage
# two with short cpu-preset runs, the built-in dance animated and its 127 frames downloaded to
# out/demo/dance/, the service stopped. `make demo BARE=1`: the scans go up as bare meshes (no fits, Z-up
# millimetres) and a registration job fits them first (REGISTER_PRESET=fast; `default` is slower).
FITE := $(VENV)/bin/fite
DEMO := out/demo
DEMO_STEPS ?= 300
REGISTER_PRESET ?= fast
DANCE := fite_core/data/assets/motions/dance_127f.npz
demo: install
	$(PY) tools/service_demo.py --out $(DEMO)$(if $(BARE),-bare) --steps $(DEMO_STEPS) \
	  $(if $(BARE),--bare --register-preset $(REGISTER_PRESET))

# The same science with the command line only, no service.
demo-cli: install
	$(FITE) synth $(DEMO)-cli/data --outfits skirt --frames 24 --seed 0
	$(FITE) skinning default $(DEMO)-cli/skinning.npz --res 64 --float16
	$(FITE) template $(DEMO)-cli/data/skirt --skinning $(DEMO)-cli/skinning.npz --preset cpu --steps $(DEMO_STEPS) \
	  --out $(DEMO)-cli/skirt_template.npz
	$(FITE) avatar train $(DEMO)-cli/data/skirt --templates $(DEMO)-cli/skirt_template.npz --preset cpu \
	  --steps $(DEMO_STEPS) --out $(DEMO)-cli/avatar.pt
	$(FITE) animate $(DEMO)-cli/avatar.pt --outfit skirt --poses $(DANCE) --out $(DEMO)-cli/dance
	@echo "demo done: $(DEMO)-cli/dance/frame_*.ply (127 frames, x y z nx ny nz)"

# The service for real use: REDIS_URL and DATABASE_URL from the environment (see README).
serve: install
	$(FITE) serve $(SERVE_ARGS)

# openapi/openapi.json from the app (tests/api/test_openapi.py fails when it drifts).
openapi: install
	$(PY) -m api.http.openapi_doc

lint: install
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: install
	$(VENV)/bin/ruff check --fix .
	$(VENV)/bin/ruff format .

clean:
	rm -rf $(VENV) out .pytest_cache .ruff_cache .coverage
