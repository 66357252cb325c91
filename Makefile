# All set-up happens here: every target creates the virtual environment when it is missing.
SHELL := /bin/bash
PY312 := $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1 && { echo $$p; break; }; done)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
# PYTHONPATH puts this checkout first, so a git worktree sharing another checkout's venv tests its own code.
RUN_ENV := HF_HUB_OFFLINE=1 MUJOCO_GL=egl PYOPENGL_PLATFORM=egl TOKENIZERS_PARALLELISM=false \
	PYTHONPATH=$(CURDIR)$${PYTHONPATH:+:$$PYTHONPATH}
PYTEST_ARGS ?=
DEMO_ARGS ?=
DATASETS_ARGS ?=
BENCH_ARGS ?= main

.PHONY: venv system-deps test demo datasets bench-success clean-venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-deps
	@test -n "$(PY312)" || { echo "Python 3.12 not found: install it (LeRobot 0.6.1 needs Python >= 3.12)"; exit 1; }
	@test -x $(PY) || $(PY312) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	$(PY) -m pip install -e '.[test]'
	@touch $(STAMP)

# FFmpeg's shared libraries let torchcodec decode dataset videos; without them LeRobot falls back to
# PyAV (slower, and it prints a long warning). Installed with apt when we may; never fatal.
FFMPEG_LIBS := libavutil57 libavcodec59 libavformat59 libavdevice59 libavfilter8 libswscale6 libswresample4
system-deps:
	@if ldconfig -p 2>/dev/null | grep -q 'libavutil\.so\.5[678]'; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(FFMPEG_LIBS) >/dev/null) \
		|| echo "note: could not install FFmpeg libraries; LeRobot will decode videos with PyAV"; \
	else echo "note: FFmpeg 5/6 shared libraries not found; LeRobot will decode videos with PyAV (apt-get install $(FFMPEG_LIBS))"; fi

# The whole test suite, offline. pytest exits 5 when it collects no test, which fails this target.
test: $(STAMP)
	$(RUN_ENV) $(PY) -m pytest -n 2 --dist loadfile $(PYTEST_ARGS)

# record -> lerobot-train -> lerobot-eval on one_leg, on CPU; budgets via DEMO_ARGS (see --help).
demo: $(STAMP)
	$(RUN_ENV) $(PY) -m lerobot_hdflow.demo $(DEMO_ARGS)

# The paper's datasets: 100 successful + 50 failed `state` episodes per task x level into datasets/<task>_<level>/,
# cells in parallel, then the expert success table in benchmarks/results/datasets.md. Complete cells are
# skipped. Options via DATASETS_ARGS (python -m sim_envs.datasets --help), e.g. DATASETS_ARGS=--cabinet-high.
datasets: $(STAMP)
	$(RUN_ENV) OMP_NUM_THREADS=1 $(PY) -m sim_envs.datasets $(DATASETS_ARGS)

# The paper's success tables on our suite (benchmarks/success_table.py --help): every method trained and evaluated
# through lerobot-train / lerobot-eval on the same data, budget and seeds. BENCH_ARGS picks the table and budgets,
# e.g. BENCH_ARGS="planner --cells one_leg:low --episodes 20". Results in benchmarks/results/success_table/.
bench-success: $(STAMP)
	$(RUN_ENV) OMP_NUM_THREADS=1 $(PY) benchmarks/success_table.py $(BENCH_ARGS)

clean-venv:
	rm -rf $(VENV)
