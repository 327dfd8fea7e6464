# Two entry points (see README): `make run` and `make test`. Both create ./.venv on first use
# and reuse it afterwards; the stamp file is refreshed when pyproject.toml changes.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test bench paper docs clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	# torch is pinned to the CPU wheel first, so that no other requirement pulls a CUDA build
	$(PY) -m pip install --quiet "torch==2.13.0"
	$(PY) -m pip install --quiet -e ".[robots,bayes,test]"
	touch $(STAMP)

run: $(STAMP)
	$(PY) -m experiments.dressing

test: $(STAMP)
	$(PY) -m pytest -q

# every experiment in full, then results/index.md (tables beside the paper's, claims, figures, run times)
paper: $(STAMP)
	$(PY) -m experiments.paper

# API reference from the docstrings (pdoc, the `docs` extra; also in `test`) into docs/ (git-ignored)
docs: $(STAMP)
	$(PY) tools/build_docs.py docs

bench: $(STAMP)
	$(PY) benchmarks/em.py
	$(PY) benchmarks/policy.py
	$(PY) benchmarks/robot.py
	$(PY) benchmarks/bayes.py
	$(PY) benchmarks/sweep.py

clean:
	rm -rf $(VENV) results benchmarks/results docs
