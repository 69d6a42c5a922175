# The two quickstart commands: `make quickstart` (train OMIGA on the embedded default) and `make test`.
PYTHON ?= python3
STAMP := .venv-installed

.PHONY: install quickstart test bench

# Install the package with its pinned dependencies (torch for the SMAC importer tests, pytest).
# torch==2.13.0 resolves to the CPU wheel that ships with this machine image (see pyproject.toml).
$(STAMP): pyproject.toml
	$(PYTHON) -m pip install --quiet --disable-pip-version-check -e '.[torch,test]'
	@touch $(STAMP)

install: $(STAMP)

# Trains OMIGA on hopper-3x1-medium-lite (built from committed behaviour checkpoints on first use),
# then prints its evaluation return next to the dataset's behaviour return.
quickstart: $(STAMP)
	$(PYTHON) -m omiga train --dataset hopper-3x1-medium-lite --steps 30000 --seeds 0 \
		--eval-every 10000 --eval-episodes 10 --out runs/quickstart --overwrite

test: $(STAMP)
	$(PYTHON) -m pytest tests

bench: $(STAMP)
	$(PYTHON) benchmarks/train_speed.py
