# Two commands do all set-up on a fresh Debian machine with Python 3.11:
#   make demo   runs the main job
#   make test   runs the test suite
# Both create .venv when missing and install everything, system packages included.

PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
SYSPKGS := libusb-1.0-0 libgl1 libegl1 libgomp1

.PHONY: demo test venv sysdeps clean

demo: $(STAMP)
	$(VENV)/bin/plcsafe demo

test: $(STAMP)
	$(PY) -m pytest -q

venv: $(STAMP)

# Open3D fails to import without libusb (and needs GL/EGL even headless).
sysdeps:
	@missing=""; for p in $(SYSPKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    echo "installing system packages:$$missing"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  else \
	    echo "plcsafe needs these system packages:$$missing"; \
	    echo "run: sudo apt-get install -y$$missing"; exit 1; \
	  fi; \
	fi

$(STAMP): pyproject.toml | sysdeps
	@command -v $(PYTHON) >/dev/null || { echo "plcsafe needs $(PYTHON) (Python >= 3.11) on PATH"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[sim,workstation,dev]'
	touch $(STAMP)

clean:
	rm -rf $(VENV) build *.egg-info
