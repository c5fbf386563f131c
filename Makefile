# bonescaffold — every target sets up what it needs (.venv with pinned dependencies).
PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp
OUT ?= demo_out

.PHONY: demo test app bench lint format clean

$(STAMP): requirements.txt requirements-dev.txt pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -r requirements.txt -r requirements-dev.txt
	$(BIN)/python -m pip install -q --no-deps -e .
	# compile the Numba kernels now, two at a time, so the first design does not wait for them
	$(BIN)/bonescaffold warmup --jobs 2
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/bonescaffold demo --out $(OUT)

# the design studio on the phantom: open the URL it prints (Ctrl-C stops it)
app: $(STAMP)
	$(BIN)/bonescaffold app $(if $(PORT),--port $(PORT))

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

format: $(STAMP)
	$(BIN)/ruff format src tests benchmarks
	$(BIN)/ruff check --fix src tests benchmarks

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .ruff_cache
