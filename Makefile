# Two commands do all the set-up on a fresh machine:
#   make demo   -- the main job: synthetic bag -> replay through the lifter pipeline -> scores + plots
#   make test   -- the test suite (what CI runs)
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed

.PHONY: demo test venv clean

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

clean:
	rm -rf $(VENV) build install log out
