# The two commands a newcomer needs: `make demo` and `make test`. Each builds .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.pcreg-installed
export NUMBA_THREADING_LAYER ?= omp

.PHONY: demo test docs bench gallery install clean

$(STAMP): pyproject.toml constraints.txt
	./scripts/ensure-system-deps.sh
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev,docs,las]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/pcreg demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

docs: $(STAMP)
	$(BIN)/python -m mkdocs build --strict --site-dir site

bench: $(STAMP)
	for script in benchmarks/bench_*.py; do $(BIN)/python $$script || exit 1; done

# Regenerate the pictures of docs/gallery.md from the demo and the examples.
gallery: $(STAMP)
	rm -rf build/gallery && mkdir -p build/gallery docs/gallery
	$(BIN)/pcreg demo --png docs/gallery/demo.png
	PCREG_EXAMPLES_OUT=build/gallery $(BIN)/python examples/register_two_files.py
	PCREG_EXAMPLES_OUT=build/gallery $(BIN)/python examples/serialize_and_plot.py
	cp build/gallery/*.png docs/gallery/

clean:
	rm -rf $(VENV) site build *.egg-info .pytest_cache
