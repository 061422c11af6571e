# The two commands a user needs: `make demo` and `make test`. Both create .venv when it is missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# torch is installed first and pinned: an unpinned torch pulls a multi-GB CUDA build.
TORCH ?= torch==2.13.0

.PHONY: test demo bootstrap bench clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet '$(TORCH)'
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $@

bootstrap: $(VENV)/.installed

test: bootstrap
	$(PY) -m pytest -q

demo: bootstrap
	rm -rf demo-output/session
	$(VENV)/bin/acquire plan fixtures/plans/smoke.yaml
	$(VENV)/bin/acquire run --plan fixtures/plans/smoke.yaml --out demo-output/session
	@echo "demo-output/session: frames.jsonl (journal), xray/*.dcm (DICOM XA), optical/*.png, truth/ (simulator's ground truth)"

bench: bootstrap
	$(PY) bench/render.py
	$(PY) bench/protocol.py
	$(PY) bench/acquire.py

clean:
	rm -rf demo-output .pytest_cache
