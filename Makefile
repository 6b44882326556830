# Two commands do all the set-up on a fresh machine:
#   make demo   -- the main job: synthetic bag -> replay through the lifter pipeline -> scores + plots
#   make test   -- the test suite (what CI runs)
# and, for everyday work, make test-fast: the tests that are neither slow, dds nor build (under 2 minutes)
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test test-fast test-dds venv clean

$(STAMP): requirements.txt setup.py package.xml
	test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet -r requirements.txt
	$(VENV)/bin/python -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/seurat demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q test

test-fast: $(STAMP)
	$(VENV)/bin/python -m pytest -q -m "not slow and not dds and not build" test

test-dds: $(STAMP)
	$(VENV)/bin/python -m pytest -q -m dds test

clean:
	rm -rf $(VENV) build install log out
