# FARM Lab: `make run` starts the app on the simulated rig; `make test` runs the whole suite.
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
SYS_STAMP := .make/system-packages
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

# Debian packages: headless Chromium for browser tests, libusb for pyrealsense2, EGL/Mesa for MuJoCo.
APT_PACKAGES := chromium libusb-1.0-0 libegl1 libgl1-mesa-dri libgles2 ffmpeg

.PHONY: install system run test lint typecheck frontend clean lerobot-env reproduce-cpu

install: $(STAMP)

$(SYS_STAMP):
	@mkdir -p .make
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO="sudo"; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi
	@touch $@

system: $(SYS_STAMP)

# A separate environment with LeRobot (the peer of `farm bench policy --peer-python` and of the export
# check FARM_LEROBOT_PYTHON): lerobot 0.4.x on Python 3.11, reusing this project's torch through a .pth.
LEROBOT_ENV := .venv-lerobot
lerobot-env: $(LEROBOT_ENV)/.stamp

$(LEROBOT_ENV)/.stamp: $(STAMP)
	python3.11 -m venv $(LEROBOT_ENV)
	echo "$(CURDIR)/$(VENV)/lib/python3.11/site-packages" > $(LEROBOT_ENV)/lib/python3.11/site-packages/farm.pth
	$(LEROBOT_ENV)/bin/pip install -q --no-deps lerobot==0.4.4 "accelerate>=1.10,<2" torchcodec
	$(LEROBOT_ENV)/bin/pip install -q "datasets>=4,<5" "huggingface-hub>=0.34.2,<0.36" "av>=15,<16" \
	    jsonlines draccus==0.10.0 "deepdiff>=7,<9" termcolor einops "diffusers>=0.27.2,<0.36"
	@touch $@

$(STAMP): pyproject.toml requirements.lock $(SYS_STAMP)
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip setuptools wheel
	$(BIN)/pip install -q -c requirements.lock -e '.[dev]'
	@touch $@

FRONTEND_SRC := $(shell find frontend/src -type f -not -name schema.d.ts 2>/dev/null) frontend/index.html frontend/vite.config.ts frontend/tsconfig.json

frontend/node_modules/.installed: frontend/package.json frontend/package-lock.json
	cd frontend && npm ci --no-audit --no-fund --loglevel=error
	@touch $@

# The dashboard's typed client is generated from the backend's OpenAPI schema at build time.
frontend/openapi.json: $(STAMP) $(shell find app/api -name '*.py') app/main.py
	$(BIN)/python -m app.openapi_dump $@

frontend/src/api/schema.d.ts: frontend/openapi.json frontend/node_modules/.installed
	cd frontend && npx openapi-typescript ./openapi.json -o ./src/api/schema.d.ts

frontend/dist/index.html: frontend/src/api/schema.d.ts $(FRONTEND_SRC)
	cd frontend && npm run build

frontend: frontend/dist/index.html

run: install frontend
	$(BIN)/farm serve --rig sim

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: install
	$(BIN)/mypy

# the dashboard build and the static checks run side by side (on a fresh machine the cold mypy run alone
# takes almost two minutes), then the suite
test: install
	$(MAKE) --jobs=2 --output-sync=target frontend lint typecheck
	$(BIN)/pytest $(PYTEST_ARGS)

# The paper's experiment on this CPU (hours; resumable: run it again after an interruption). Each policy's
# evaluation lands in results/sim-cpu/ and the README's table as soon as it is done.
reproduce-cpu: install
	$(BIN)/farm reproduce --profile cpu --out data/reproduce-cpu --results results/sim-cpu --readme README.md --ship

clean:
	rm -rf $(VENV) .make .pytest_cache .mypy_cache .ruff_cache
