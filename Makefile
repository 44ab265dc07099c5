# Quick start: `make demo` (plant + ECU on the default bus, prints the results), `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
# On the project's shared build machines every process that opens a udp_multicast bus runs in
# a private network namespace so that multicast stays on the machine; elsewhere this is empty.
NETNS := $(shell test -x ../shared/tools/in-private-netns && echo ../shared/tools/in-private-netns)

.PHONY: demo test install clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test,mf4,parquet,auth,fleet]'   # the extras too: tests/test_extras.py, tests/test_secoc.py, tests/test_fleet.py
	touch $@

install: $(VENV)/.installed

demo: $(VENV)/.installed
	$(NETNS) $(PY) -m tools.demo

test: $(VENV)/.installed
	$(NETNS) $(PY) -m pytest

clean:
	rm -rf $(VENV) *.egg-info
