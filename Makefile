# The two commands of the README: `make paper` (set up, then run the paper's experiment matrix)
# and `make test` (set up, then run every test).
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= results/paper

.PHONY: setup paper test test-fast clean

# the paper needs the core, its figures (plots) and its matrix engine (campaign); the tests need
# every extra (pyproject.toml says what each brings). --no-compile: a module's bytecode is written
# when it is first imported, so the venv holds it for what the bench imports, not for every module
# of every package, nor for pip's own (PYTHONDONTWRITEBYTECODE reaches pip's build subprocesses).
# fmpy declares the cmake wheel for its own build helper; the FMU build runs the system's cmake
# (scripts/install-deps), and nothing of the bench imports setuptools at run time (pip builds the
# editable install in an isolated environment), so the paper's venv goes without both.
$(VENV)/.installed-paper: pyproject.toml
	scripts/install-deps paper
	python3 -m venv $(VENV)
	PYTHONDONTWRITEBYTECODE=1 $(PY) -m pip install --quiet --no-compile --upgrade pip
	PYTHONDONTWRITEBYTECODE=1 $(PY) -m pip install --quiet --no-compile -e '.[plots,campaign]'
	PYTHONDONTWRITEBYTECODE=1 $(PY) -m pip uninstall --quiet --yes cmake setuptools
	$(VENV)/bin/hil build --quiet
	$(PY) -m compileall -q hil controller_rt plant_fmu
	touch $@

# the tests start hundreds of processes: every module's bytecode is written once here (the
# bench's own packages with the paper's venv above), also where PYTHONDONTWRITEBYTECODE would keep
# each process compiling what it imports
$(VENV)/.installed-test: $(VENV)/.installed-paper
	$(PY) -m pip install --quiet -e '.[plots,campaign,parquet,views,test]'
	$(PY) -m compileall -q -j 0 $(VENV)/lib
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
