# The README's two commands: `make demo` and `make test`. Both create .venv
# when it is absent and install everything the project needs into it.
PYTHON ?= python3
VENV ?= .venv
# torch is installed first and on its own: on the project's machines this
# exact version is a CPU wheel already on disk. Elsewhere pick your build,
# e.g. `make test TORCH_SPEC="torch==2.5.1"`.
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.dsafe-installed

export SDL_VIDEODRIVER ?= dummy
export PYTHONDONTWRITEBYTECODE = 1

.PHONY: install demo test lint bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

demo: install
	$(BIN)/dsafe demo --out outputs

# pytest exits 5 when it collected no test: that is a failure here, not a pass.
# TEST_WORKERS parallel pytest workers (pytest-xdist); 2 fits the project's 2-core machines.
TEST_WORKERS ?= 2
test: install
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --durations=10; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "make test: pytest collected no tests" >&2; exit 1; fi; exit $$rc

lint: install
	$(BIN)/ruff check dsafe_env dsafe_agents tests benchmarks examples

bench: install
	$(BIN)/python benchmarks/env_speed.py

clean:
	rm -rf $(VENV) outputs .pytest_cache
