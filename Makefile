# The two set-up commands: `make demo` and `make test`. Each creates .venv by itself.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo rig plans test bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	$(BIN)/python -m needlerig.planner  # compiles the planner's kernels once (45-60 s), cached beside the code
	touch $(STAMP)

demo: $(STAMP)
	MPLBACKEND=Agg $(BIN)/python -m needlerig demo --true-radius 157 --nominal-radius 150 --out out/demo --json out/demo/report.json

# the emulated rig and its daemon (configs, journal, socket, logs in ./rig); stop with Ctrl-C
rig: $(STAMP)
	@$(BIN)/needlerig rig --emulated --dir rig

plans: $(STAMP)
	mkdir -p out
	for f in examples/targets/*.yaml; do \
	  name=$$(basename $$f .yaml); echo "== $$name"; \
	  MPLBACKEND=Agg $(BIN)/needlerig plan --targets-file $$f --plot out/$$name-cost.png --overlay out/$$name-plan.png || exit 1; \
	done
	@echo "plots written to out/"

test: $(STAMP)
	$(BIN)/ruff check needlerig tests benchmarks
	$(BIN)/mypy  # the packages in pyproject.toml [tool.mypy] packages
	MPLBACKEND=Agg $(BIN)/python -m pytest -q -p no:cacheprovider tests

bench: $(STAMP)
	for b in benchmarks/*.py; do echo "== $$b"; MPLBACKEND=Agg $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache
