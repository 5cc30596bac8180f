# Two entry points on a fresh Debian machine: `make demo` and `make test`. Both set everything up first.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= out

.PHONY: setup system system-test demo test lint bench clean

# Debian packages the Python wheels need at run time (open3d links libusb and OpenGL/X11 libraries).
SYSTEM_LIBS := libusb-1.0-0 libgl1 libgomp1 libx11-6
# The review page is tested in a real headless browser, the station's PostgreSQL store on a real server.
SYSTEM_TEST_PKGS := chromium chromium-driver postgresql
define apt_install_missing
	@missing=""; for pkg in $(1); do \
	  dpkg-query -W -f='$${Status}' $$pkg 2>/dev/null | grep -q "install ok installed" || missing="$$missing $$pkg"; \
	done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi
endef

system:
	$(call apt_install_missing,$(SYSTEM_LIBS))

system-test:
	$(call apt_install_missing,$(SYSTEM_TEST_PKGS))

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "$(PYTHON) not found: install Python 3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

setup: system $(STAMP)

# The main job: a closed-loop survey of the default world on the estimated pose and map, with its report.
demo: setup
	$(VENV)/bin/sylvan fly --report $(OUT)/demo

test: setup system-test
	$(VENV)/bin/lint-imports
	$(PY) -m pytest

lint: setup
	$(VENV)/bin/ruff check mapping detection mission sim tests bench examples

bench: setup
	$(PY) bench/sim_speed.py

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
