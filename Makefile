# iol-gen: `make demo` and `make test` work from a fresh clone (they create .venv first).
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test bench generate verify paper firmware fuzz clean report mutate snapshots

# plants with a design block get checked-in generated code, except those generate refuses by design
# (unicycle: its decoupling matrix is singular; tests/test_generated.py checks the refusal)
REFUSED  := plants/unicycle.yaml
DESIGNED := $(filter-out $(REFUSED),$(shell grep -l '^design:' plants/*.yaml))

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

# The paper's own design fails iol-gen's exact discrete-loop check (see README): generate refuses it (exit 2,
# the two failed checks in two lines). iol-gen tune then searches b_hat, the delays, the observer and alpha
# for the paper's sample time and reference model, writes the tuned plant file, and the main job generates
# it without --force (plants/third_order_tuned.yaml is that file, checked in).
demo: $(STAMP)
	@mkdir -p build/demo
	@echo "== the paper's design (plants/third_order.yaml) fails its checks:"
	@if $(BIN)/iol-gen generate plants/third_order.yaml -o build/demo/paper 2> build/demo/paper.err; then \
	    echo "unexpected: it passed"; exit 1; \
	else grep '^  - ' build/demo/paper.err; fi
	@echo "== iol-gen tune plants/third_order.yaml --free tdc --free tdo:"
	$(BIN)/iol-gen tune plants/third_order.yaml --free tdc --free tdo \
	    --write build/demo/third_order_tuned.yaml --name third_order_tuned
	@echo "== the tuned design passes, without --force:"
	$(BIN)/iol-gen analyze build/demo/third_order_tuned.yaml
	$(BIN)/iol-gen generate build/demo/third_order_tuned.yaml -o build/demo/third_order_tuned

generate: $(STAMP)
	@for plant in $(DESIGNED); do \
	    name=$$(basename $$plant .yaml); \
	    $(BIN)/iol-gen generate $$plant -o generated/$$name --force > /dev/null || exit 1; \
	    echo "generated/$$name/"; \
	done

test: $(STAMP)
	$(BIN)/pytest -q

# tests/snapshots/: every plant's analyze, simulate, verify and report output, rewritten from the current code
# (tests/test_snapshots.py compares them; review git diff tests/snapshots before committing them)
snapshots: $(STAMP)
	$(BIN)/python -m tests.test_snapshots

bench: $(STAMP)
	$(BIN)/python benchmarks/run.py

# every plant with a design: a fresh generation and the checked-in copy, against the CasADi reference
verify: $(STAMP)
	@for plant in $(DESIGNED); do \
	    name=$$(basename $$plant .yaml); \
	    $(BIN)/iol-gen verify $$plant || exit 1; \
	    $(BIN)/iol-gen verify $$plant --generated generated/$$name || exit 1; \
	done

# the design report of every plant, one HTML page each, into reports/ (not checked in); a plant whose report
# fails is named, the others are still written, and the target fails at the end
report: $(STAMP)
	@mkdir -p reports; failed=""; \
	for plant in plants/*.yaml; do \
	    name=$$(basename $$plant .yaml); \
	    if $(BIN)/iol-gen report $$plant -o reports/$$name.html > /dev/null; then echo "reports/$$name.html"; \
	    else echo "no report: $$plant (iol-gen report $$plant -o reports/$$name.html)"; failed="$$failed $$name"; fi; \
	done; \
	if [ -n "$$failed" ]; then echo "make report: failed for$$failed"; exit 1; fi

# the paper's simulation study (Figs. 1-2) and the pneumatic experiment (Figs. 4-6): studies/, written to results/
paper: $(STAMP)
	$(BIN)/python -m studies.paper_study

# per plant, a folder to copy into a firmware project: NAME.h, NAME.c and an example main.c
FIRMWARE_FLAGS ?= --force
firmware: $(STAMP)
	$(BIN)/iol-gen firmware firmware $(FIRMWARE_FLAGS)

# the property-based tests with about 25 times more examples (tests/conftest.py, profile "fuzz")
fuzz: $(STAMP)
	IOL_GEN_FUZZ=1 $(BIN)/pytest -q tests/test_fuzz_reader.py tests/test_fuzz_analysis.py tests/test_fuzz_cli.py tests/test_fuzz_templates.py tests/test_injection.py

# mutation testing of the core modules (mutmut; benchmarks/mutate.py): each module in a snapshot of the committed
# tree under build/mutate/, with its own tests, within MUTATE_FLAGS' budget (default 300 s a module, 8 modules,
# a tenth of the mutants); niced, as it takes both cores. Not part of make test. Report: build/mutate/report.md
MUTATE_FLAGS ?=
mutate: $(STAMP)
	nice -n 15 $(BIN)/python benchmarks/mutate.py $(MUTATE_FLAGS)

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis build
