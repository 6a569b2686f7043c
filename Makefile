# The two commands of the README: `make paper` (set up, then run the paper's experiment matrix)
# and `make test` (set up, then run every test).
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= results/paper

.PHONY: setup paper test test-fast clean

# the paper needs the core, its figures (plots) and its matrix engine (campaign); the tests need
# every extra (pyproject.toml says what each brings)
$(VENV)/.installed-paper: pyproject.toml
	scripts/install-deps paper
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[plots,campaign]'
	$(VENV)/bin/hil build --quiet
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed-paper
	$(PY) -m pip install --quiet -e '.[plots,campaign,views,test]'
	touch $@

setup: $(VENV)/.installed-test

paper: $(VENV)/.installed-paper
	$(VENV)/bin/hil paper --out $(OUT)

test: $(VENV)/.installed-test
	scripts/install-deps test
	$(PY) -m pytest -q -rs --durations=15

# the tests a developer runs between edits: all but the realtime runs, the VM's and the long ones
test-fast: $(VENV)/.installed-test
	$(PY) -m pytest -q -rs --durations=15 -m 'not slow and not timing'

clean:
	rm -rf $(VENV) build *.egg-info
