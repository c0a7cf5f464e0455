# Every target sets itself up from nothing: venv, install, then the job.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp

.PHONY: test lint rehearse bench soak unit hil clean

$(STAMP): pyproject.toml setup.py ik/_ckernel.c drivers/meca500/_sendguard.c
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,lint]'
	touch $(STAMP)

# ruff (lint rules and formatting) and mypy (files and strictness in pyproject.toml); part of make test
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy

test: lint
	$(PY) -m pytest unit_tests hil_tests -q --durations=15
	# the pure-Python IK fallback (used where no C compiler built ik._ckernel) gets the same ik tests
	PCNL_IK_PURE_PYTHON=1 $(PY) -m pytest unit_tests/test_ik_kinematics.py unit_tests/test_ik_reparam.py unit_tests/test_ik_rcm.py unit_tests/test_ik_limits_experiment.py -q

unit: $(STAMP)
	$(PY) -m pytest unit_tests -q

hil: $(STAMP)
	$(PY) -m pytest hil_tests -q

rehearse: $(STAMP)
	$(VENV)/bin/pcnl-twin rehearse

bench: $(STAMP)
	$(PY) -m bench

# ten minutes of shadow-mode teleoperation with faults injected at random (loopback rig)
soak: $(STAMP)
	$(VENV)/bin/pcnl-twin soak --minutes 10 --out out/soak

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis .mypy_cache .ruff_cache build *.egg-info
