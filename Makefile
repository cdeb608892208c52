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

.PHONY: install system run test lint typecheck frontend clean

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

$(STAMP): pyproject.toml requirements.lock $(SYS_STAMP)
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip setuptools wheel
	$(BIN)/pip install -q -c requirements.lock -e '.[dev]'
	@touch $@

frontend/dist/index.html: $(shell find frontend/src frontend/package.json frontend/index.html -type f 2>/dev/null)
	@if [ -f frontend/package.json ]; then cd frontend && npm ci --no-audit --no-fund --loglevel=error && npm run build; fi

frontend: $(if $(wildcard frontend/package.json),frontend/dist/index.html,)

run: install frontend
	$(BIN)/farm serve --rig sim

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: install
	$(BIN)/mypy

test: install frontend lint typecheck
	$(BIN)/pytest $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) .make .pytest_cache .mypy_cache .ruff_cache
