# All set-up happens here: every target creates the virtual environment when it is missing.
SHELL := /bin/bash
PY312 := $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1 && { echo $$p; break; }; done)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
RUN_ENV := HF_HUB_OFFLINE=1 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl TOKENIZERS_PARALLELISM=false
PYTEST_ARGS ?=

.PHONY: venv test demo datasets clean-venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	@test -n "$(PY312)" || { echo "Python 3.12 not found: install it (LeRobot 0.6.1 needs Python >= 3.12)"; exit 1; }
	@test -x $(PY) || $(PY312) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[test]'
	@touch $(STAMP)

# The whole test suite, offline. pytest exits 5 when it collects no test, which fails this target.
test: $(STAMP)
	$(RUN_ENV) $(PY) -m pytest -n 2 --dist loadfile $(PYTEST_ARGS)

clean-venv:
	rm -rf $(VENV)
