# The two set-up commands of the README: `make demo` and `make test`. Each creates .venv when
# missing and installs lqrl with the tested versions in constraints.txt.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench figures lint format install docs serve-docs clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@echo "Installing lqrl, torch (CPU) and the extras below into $(VENV) at the versions in constraints.txt: about 2 GB, about 3 minutes, quiet until done"
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[test,baselines,scale,bench,sumo,docs]'
	touch $(STAMP)
	@echo "Installed lqrl into $(VENV)"

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/lqrl demo --overwrite

test: $(STAMP)
	$(BIN)/python -m pytest

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_quantum.py
	$(BIN)/python benchmarks/bench_train.py
	$(BIN)/python benchmarks/profile_update.py
	$(BIN)/python benchmarks/ablate_safety.py
	$(BIN)/python benchmarks/bench_verify.py
	$(BIN)/python benchmarks/bench_vector_env.py
	$(BIN)/python benchmarks/bench_noise.py
	$(BIN)/python benchmarks/bench_traffic.py
	$(BIN)/python benchmarks/bench_shots.py
	$(BIN)/python benchmarks/learning_curves.py
	$(BIN)/python benchmarks/bench_platoon.py

# The documentation site into site/ (--strict: a broken link or reference fails the build).
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

serve-docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs serve

# The docs' images (benchmarks/figures.py RECIPES) and docs/figures.json; SLOW=1 adds the ones
# that train for many minutes, ONLY="policy_map certificate" picks some.
figures: $(STAMP)
	$(BIN)/python benchmarks/figures.py $(if $(SLOW),--slow) $(if $(ONLY),--only $(ONLY))

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

clean:
	rm -rf $(VENV) runs site .pytest_cache
