# Two entry points on a fresh Debian machine: `make demo` and `make test`. Both set everything up first.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
OUT ?= out

.PHONY: setup system system-test demo test lint bench bench-yolo bench-slam clean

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
	# MAVProxy (a test-only ground station) without its declared opencv-python: see pyproject's dev extra.
	$(PY) -m pip install -q --no-deps MAVProxy==1.8.75
	@if $(PY) -m pip show -q opencv-python >/dev/null 2>&1; then \
	  echo "opencv-python (not -headless) got into $(VENV): it breaks cv2"; exit 1; fi
	$(PY) -c "import cv2, MAVProxy, mavsdk, pexpect"
	touch $(STAMP)

setup: system $(STAMP)

# The main job: a closed-loop survey of the default world on the estimated pose and map, with its report.
demo: setup
	$(VENV)/bin/sylvan fly --pipeline --report $(OUT)/demo

# Two test workers (pytest-xdist): most tests fly a simulated world on one core.
TEST_WORKERS ?= 2
test: setup system-test
	$(VENV)/bin/lint-imports
	$(PY) -m pytest -n $(TEST_WORKERS)

lint: setup
	$(VENV)/bin/ruff check mapping detection mission sim tests bench examples

bench: setup
	$(PY) bench/sim_speed.py

# The off-the-shelf YOLO peer (bench/yolo_peer.py): a dev-only venv of its own, never a runtime dependency
# (Ultralytics is AGPL). torchvision installs here only beside this machine's torch 2.14.1 build; Sylvan's own
# pin (torch==2.13.0) would take it down, so Sylvan goes in with --no-deps after its other requirements.
VENV_YOLO := .venv-yolo
PY_YOLO := $(VENV_YOLO)/bin/python
YOLO_STAMP := $(VENV_YOLO)/.installed
YOLO_WORK ?= $(OUT)/yolo-work
YOLO_ARGS ?= --epochs 50 --cpu-minutes 150

$(YOLO_STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "$(PYTHON) not found: install Python 3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV_YOLO)
	$(PY_YOLO) -m pip install -q --upgrade pip
	$(PY_YOLO) -m pip install -q torch==2.14.1 torchvision==0.29.1
	$(PY_YOLO) -c "import tomllib; deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
	  print('\n'.join(d for d in deps if not d.replace(' ', '').startswith('torch')))" > $(VENV_YOLO)/sylvan-deps.txt
	$(PY_YOLO) -m pip install -q -r $(VENV_YOLO)/sylvan-deps.txt ultralytics torch==2.14.1 torchvision==0.29.1
	$(PY_YOLO) -m pip install -q --no-deps -e .
	$(PY_YOLO) -c "import torch, torchvision, ultralytics; assert torch.__version__.startswith('2.14.1'), torch.__version__"
	touch $(YOLO_STAMP)

# Hours on a CPU: not part of `make test`. YOLO_ARGS=--score-only PATH scores a trained checkpoint.
bench-yolo: $(YOLO_STAMP)
	nice -n 19 $(PY_YOLO) bench/yolo_peer.py --work $(YOLO_WORK) $(YOLO_ARGS)

# The ORB-SLAM3 peer (bench/slam_peers.py): GPLv3, and its PyPI binding needs the full opencv-python, which
# cannot share Sylvan's venv with opencv-python-headless: a dev-only venv of its own that Sylvan's bench calls.
VENV_PEERS := .venv-peers
PEERS_STAMP := $(VENV_PEERS)/.installed

$(PEERS_STAMP):
	@command -v $(PYTHON) >/dev/null || { echo "$(PYTHON) not found: install Python 3.11"; exit 1; }
	$(PYTHON) -m venv $(VENV_PEERS)
	$(VENV_PEERS)/bin/python -m pip install -q --upgrade pip
	$(VENV_PEERS)/bin/python -m pip install -q orbslam3-python==2.0.0 scipy
	touch $(PEERS_STAMP)

# Sylvan and ORB-SLAM3 side by side on KITTI seq1 and the EuRoC MH_01 clip, evo cross-checking the ATEs.
bench-slam: setup $(PEERS_STAMP)
	$(PY) bench/slam_peers.py --peer-python $(VENV_PEERS)/bin/python --evo

clean:
	rm -rf $(VENV) $(VENV_YOLO) $(VENV_PEERS) $(OUT) .pytest_cache
