# Two commands on a fresh machine: `make demo` and `make test`. Both set up what is missing.
PYTHON  ?= python3
VENV    := .venv
PY      := $(VENV)/bin/python
APT_PKGS := libusb-1.0-0 libgl1 libegl1 libgomp1 libvulkan1 mesa-vulkan-drivers chromium
GLTF_VALIDATOR := gltf-validator@2.0.0-dev.3.10
DEMO_OUT ?= demo_out

.PHONY: setup system-deps node-deps bytecode demo test bench clean
.DEFAULT_GOAL := demo

setup: system-deps $(VENV)/.installed bytecode

# Debian libraries Open3D needs (and Mesa's CPU Vulkan driver for offscreen rendering);
# chromium for the report's browser test.
system-deps:
	@missing=$$(for p in $(APT_PKGS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing system packages: $$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,bench,landmarks]'
	$(PY) -m pip install -q --no-deps mediapipe==0.10.14
	@touch $@

# The package's bytecode, compiled ahead: an environment with PYTHONDONTWRITEBYTECODE set
# would otherwise compile its modules again in every process (0.1-0.2 s a start).
bytecode: $(VENV)/.installed
	@$(PY) -m compileall -q o3dface bench

# npm packages the tests use (the Khronos glTF validator), into the git-ignored .cache/.
node-deps:
	@if command -v npm >/dev/null 2>&1 && [ ! -d .cache/node_modules/gltf-validator ]; then \
	  echo "installing $(GLTF_VALIDATOR) into .cache/node_modules"; \
	  npm install --no-audit --no-fund --silent --prefix .cache $(GLTF_VALIDATOR); \
	fi

demo: setup
	$(VENV)/bin/o3dface demo --out $(DEMO_OUT)

test: setup node-deps
	$(PY) -m pytest -q

bench: setup
	$(PY) -m bench

clean:
	rm -rf $(DEMO_OUT) .pytest_cache
