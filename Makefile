# teleview: `make demo` and `make test` set everything up on a fresh Debian 12 machine (as root) and then run.
# A second run skips what is installed.

SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.teleview-installed
NODE_STAMP := node_modules/.teleview-installed
# teleview's own GStreamer elements (the C RTP gate in front of every receiver's jitter buffer)
NATIVE_DIR := src/teleview/transport/native
NATIVE_PLUGIN := $(NATIVE_DIR)/libgsttvrtpguard.so
DEMO_ARGS ?=
# the optional parts (pyproject.toml's extras) the tests need beside the core: all of them
EXTRAS ?= dev,rerun,calib,parquet,foxglove
PYTEST_ARGS ?=

APT_PACKAGES := \
	python3 python3-venv python3-dev build-essential pkg-config git \
	gstreamer1.0-tools gstreamer1.0-plugins-base gstreamer1.0-plugins-good gstreamer1.0-plugins-bad \
	gstreamer1.0-plugins-ugly gstreamer1.0-libav gstreamer1.0-nice \
	gir1.2-gstreamer-1.0 gir1.2-gst-plugins-base-1.0 gir1.2-gst-plugins-bad-1.0 \
	libgirepository1.0-dev libcairo2-dev libgstreamer1.0-dev libgstreamer-plugins-base1.0-dev \
	chromium firefox-esr xvfb iproute2 openssl

.PHONY: all setup apt venv node native test demo bench lint clean

all: test

apt:
	@missing=""; for p in $(APT_PACKAGES); do \
		dpkg-query -W -f='$${Status}\n' $$p 2>/dev/null | grep -q '^install ok installed' || missing="$$missing $$p"; \
	done; \
	if [ -n "$$missing" ]; then \
		echo "apt: installing$$missing"; \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $$missing; \
	fi
	@# Node.js and npm: any install that provides both commands will do (Debian's packages by default)
	@command -v npm >/dev/null || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends nodejs npm; }

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "$(PYTHON) not found: install Debian's python3"; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip wheel setuptools
	@# teleview now needs only plain OpenCV; both wheels own cv2/, so a venv that has the contrib build drops both first
	@if $(PY) -m pip show -q opencv-contrib-python-headless 2>/dev/null; then \
		$(PY) -m pip uninstall -y -q opencv-contrib-python-headless opencv-python-headless; fi
	$(PY) -m pip install -q -e '.[$(EXTRAS)]'
	@touch $@

venv: apt $(STAMP)

$(NODE_STAMP): package.json
	@if [ -f package-lock.json ]; then npm ci --no-audit --no-fund --silent; else npm install --no-audit --no-fund --silent; fi
	@touch $@

node: apt
	@if [ -f package.json ]; then $(MAKE) --no-print-directory $(NODE_STAMP); fi

$(NATIVE_PLUGIN): $(NATIVE_DIR)/tvrtpguard.c
	gcc -O2 -Wall -Wextra -Wno-unused-parameter -Werror -shared -fPIC -o $@ $< \
		$$(pkg-config --cflags --libs gstreamer-1.0 gstreamer-base-1.0 gstreamer-net-1.0 gio-2.0)

native: apt $(NATIVE_PLUGIN)

setup: apt venv node native

test: setup
	$(VENV)/bin/pytest $(PYTEST_ARGS)

demo: setup
	$(VENV)/bin/teleview demo $(DEMO_ARGS)

bench: setup
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

lint: setup
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports

clean:
	rm -rf $(VENV) node_modules .pytest_cache $(NATIVE_PLUGIN)
