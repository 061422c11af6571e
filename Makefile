# The two commands a user needs: `make demo` and `make test`. Both create .venv when it is missing.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
# torch is installed first and pinned: an unpinned torch pulls a multi-GB CUDA build.
TORCH ?= torch==2.13.0

.PHONY: test demo bootstrap bench clean

# Quiet unless something fails: pip and the build backend say much that is not an error (an editable install's
# notice, the machine's index settings), which a newcomer reads as a failed install. All of it goes to
# .venv/install.log, printed in full when a step fails.
LOG := $(VENV)/install.log
$(VENV)/.installed: pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "installing xray6d and its dependencies into $(VENV) (torch first; about a minute on a 2-core machine); log: $(LOG)"
	@: > $(LOG)
	@set -f; for step in "--upgrade pip" "$(TORCH)" "-e .[dev]"; do \
		$(PY) -m pip install --quiet $$step >> $(LOG) 2>&1 || { cat $(LOG); echo "error: pip install $$step failed (log: $(LOG))"; exit 1; }; \
	done
	@touch $@

bootstrap: $(VENV)/.installed

# One worker per core, a test file to a worker (its module fixtures are built once); the slowest tests are listed at
# the end, so that the next slow one shows.
test: bootstrap
	$(PY) -m pytest -q -n auto --dist loadfile --durations=15

# The whole chain on the simulated lab: calibrate the rig (camera, its mounting, the board's print), acquire the
# cube, label it from the optical view of the board (no truth read), train both stages (whole frame, then the point
# stage that finds the cube's balls), evaluate, predict; then a summary against the simulator's truth.
DEMO := demo-output
demo: bootstrap
	@if [ -e $(DEMO) ]; then echo "make demo: the previous $(DEMO)/ is replaced (move it away first to keep it)"; fi
	@rm -rf $(DEMO)
	$(VENV)/bin/acquire run --plan fixtures/plans/calib_camera.yaml --out $(DEMO)/sessions/calib-camera
	$(VENV)/bin/calibrate camera $(DEMO)/sessions/calib-camera --out $(DEMO)/calib/camera.yaml
	$(VENV)/bin/acquire run --plan fixtures/plans/calib_dome.yaml --out $(DEMO)/sessions/calib-dome
	$(VENV)/bin/calibrate dome $(DEMO)/sessions/calib-dome --camera $(DEMO)/calib/camera.yaml --out $(DEMO)/calib/dome.yaml
	$(VENV)/bin/acquire run --plan fixtures/plans/calib_board.yaml --out $(DEMO)/sessions/calib-board
	$(VENV)/bin/calibrate board $(DEMO)/sessions/calib-board --camera $(DEMO)/calib/camera.yaml --out $(DEMO)/calib/board.yaml
	$(VENV)/bin/acquire run --plan fixtures/plans/demo_cube.yaml --out $(DEMO)/sessions/cube
	$(VENV)/bin/label project $(DEMO)/sessions/cube --calib $(DEMO)/calib --out $(DEMO)/data
	$(VENV)/bin/train-pose --data $(DEMO)/data/dataset.yaml --cfg n --img 256 --epochs 3 --batch 8 --workers 0 --project $(DEMO)/model/runs --name demo
	$(VENV)/bin/train-pose --data $(DEMO)/data/dataset.yaml --points 256 --first $(DEMO)/model/runs/demo/best.pt --epochs 3 --batch 8 --workers 0 --project $(DEMO)/model/runs --name demo-points
	$(VENV)/bin/eval-pose --weights $(DEMO)/model/runs/demo-points/best.pt --data $(DEMO)/data --split val --out $(DEMO)/model/eval
	$(VENV)/bin/predict-pose $(DEMO)/data/dicom --weights $(DEMO)/model/runs/demo-points/best.pt --out $(DEMO)/model/predict
	$(PY) bench/demo_summary.py $(DEMO)

bench: bootstrap
	$(PY) bench/render.py
	$(PY) bench/protocol.py
	$(PY) bench/acquire.py
	$(PY) bench/infer.py
	$(PY) bench/train.py
	$(PY) bench/calibrate.py --budget
	$(PY) bench/label.py --frames 300 --screw-frames 120 --budget
	$(PY) bench/bulge.py --seeds 1-9
	$(PY) bench/kill_resume.py --kills 50

clean:
	rm -rf demo-output .pytest_cache
