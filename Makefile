# Two commands do all set-up: `make train` and `make test` (each installs into .venv if needed).
PY      := .venv/bin/python
STAMP   := .venv/.installed
TASK    ?= saucepan_to_hob
SEED    ?= 0
PRESET  ?=
ARGS    ?=

.PHONY: install train test demos bench clean

$(STAMP): pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

# With no PRESET: `paper` on an accelerator, `cpu` otherwise (the trainer says which it chose).
train: $(STAMP)
	$(PY) -m ac3_jax.train --task $(TASK) --seed $(SEED) $(if $(PRESET),--preset $(PRESET),) $(ARGS)

test: $(STAMP)
	JAX_PLATFORMS=cpu $(PY) -m pytest tests $(ARGS)

demos: $(STAMP)
	$(PY) -m envs.demos --task $(TASK) --out demos/$(TASK).npz $(ARGS)

clean:
	rm -rf runs .pytest_cache
