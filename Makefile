# Two commands do all set-up: `make train` and `make test` (each installs into .venv if needed).
PY      := .venv/bin/python
STAMP   := .venv/.installed
TASK    ?= saucepan_to_hob
SEED    ?= 0
PRESET  ?=
ARGS    ?=
# experiment grids (experiments/run.py): NAME is the grid folder under experiments/results/
NAME    ?=
TASKS   ?= $(TASK)
METHODS ?= ac3 bc
# make test: pytest-xdist workers (0 = in-process), one test file per worker (module fixtures
# are built once); timings on the 2-core machine: experiments/results/cpu_suite_2026-12-17/
TEST_WORKERS ?= 2
SEEDS   ?= 0 1 2

.PHONY: install train test demos bench clean experiment ablation plot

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
	JAX_PLATFORMS=cpu $(PY) -m pytest tests -n $(TEST_WORKERS) --dist loadfile $(ARGS)

demos: $(STAMP)
	$(PY) -m envs.demos --task $(TASK) --out demos/$(TASK).npz $(ARGS)

# A grid of tasks x methods x seeds into experiments/results/$(NAME)/ (+ summary.json);
# finished runs are skipped, interrupted ones resumed. PRESET defaults to paper here.
experiment: $(STAMP)
	$(if $(NAME),,$(error NAME is required, e.g. make experiment NAME=main TASKS="saucepan_to_hob"))
	$(PY) -m experiments.run --name $(NAME) --tasks $(TASKS) --methods $(METHODS) --seeds $(SEEDS) --preset $(or $(PRESET),paper) $(ARGS)

# One of the paper's ablations (experiments/configs/ablations/$(NAME).json) into experiments/results/$(NAME)/.
ablation: $(STAMP)
	$(if $(NAME),,$(error NAME is required: one of $(basename $(notdir $(wildcard experiments/configs/ablations/*.json)))))
	$(PY) -m experiments.run --ablation $(NAME) --tasks $(TASKS) --seeds $(SEEDS) --preset $(or $(PRESET),paper) $(ARGS)

# Learning curves (curves_steps.png, curves_wallclock.png) into experiments/results/$(NAME)/.
plot: $(STAMP)
	$(if $(NAME),,$(error NAME is required, e.g. make plot NAME=main))
	$(PY) -m experiments.plot --name $(NAME) $(ARGS)

clean:
	rm -rf runs .pytest_cache
