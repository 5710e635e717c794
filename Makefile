# Set-up and everyday commands. `make test` and `make serve` work on a fresh machine:
# they create .venv, install torch first (TORCH_SPEC, overridable for CUDA users), then the project.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.calibbev-installed
PYTEST_ARGS ?=
DEMO_DIR ?= var/demo
DEMO_PORT ?= 8765

.PHONY: venv test lint serve demo clean

# Re-install when the project's metadata or the torch spec changes.
$(STAMP): pyproject.toml clients/python/pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install '$(TORCH_SPEC)'
	$(BIN)/python -m pip install -e '.[dev]' -e clients/python
	echo '$(TORCH_SPEC)' > $(STAMP)

venv: $(STAMP)
	@grep -qxF '$(TORCH_SPEC)' $(STAMP) || { rm -f $(STAMP); $(MAKE) $(STAMP); }

lint: venv
	$(BIN)/ruff check .

test: venv lint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

# The service on 127.0.0.1:8000: SQLite under ./var, the embedded worker, the shipped model (docs/SERVICE.md).
serve: venv
	$(BIN)/calibbev serve --host 127.0.0.1 --port 8000

# Simulate a short drive, start the service in the background, submit the log with the client, print the result.
demo: venv
	mkdir -p $(DEMO_DIR)
	$(BIN)/calibbev simulate --rig rigs/synthetic_surround6.json --frames 10 --seed 7 --out $(DEMO_DIR)/drive.mcap
	@CALIBBEV_DATA_DIR=$(DEMO_DIR)/data $(BIN)/calibbev serve --host 127.0.0.1 --port $(DEMO_PORT) \
	    > $(DEMO_DIR)/server.log 2>&1 & pid=$$!; \
	trap 'kill $$pid 2>/dev/null; wait $$pid 2>/dev/null' EXIT; \
	url=http://127.0.0.1:$(DEMO_PORT); \
	$(BIN)/calibbev-client --url $$url ready --wait 180 > /dev/null \
	    || { echo "the service did not become ready; $(DEMO_DIR)/server.log says:"; tail -n 20 $(DEMO_DIR)/server.log; \
	         exit 1; }; \
	$(BIN)/calibbev-client --url $$url submit --rig rigs/synthetic_surround6.json --log $(DEMO_DIR)/drive.mcap \
	    --wait --out $(DEMO_DIR)/result

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache .hypothesis
