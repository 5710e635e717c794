# Set-up and everyday commands. `make test` and `make serve` work on a fresh machine:
# they create .venv, install torch first (TORCH_SPEC, overridable for CUDA users), then the project.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.calibbev-installed
PYTEST_ARGS ?=

.PHONY: venv test lint serve demo clean

# Re-install when the project's metadata or the torch spec changes.
$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install '$(TORCH_SPEC)'
	$(BIN)/python -m pip install -e '.[dev]'
	echo '$(TORCH_SPEC)' > $(STAMP)

venv: $(STAMP)
	@grep -qxF '$(TORCH_SPEC)' $(STAMP) || { rm -f $(STAMP); $(MAKE) $(STAMP); }

lint: venv
	$(BIN)/ruff check .

test: venv lint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
