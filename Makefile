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
	rm -rf demo-output/model
	$(VENV)/bin/sim-oracle --object fixtures/objects/cube.yaml --frames 40 --size 320 248 --fov 150 250 --dicom --out demo-output/model/data
	$(VENV)/bin/train-pose --data demo-output/model/data/dataset.yaml --cfg n --img 256 --epochs 3 --batch 8 --workers 0 --project demo-output/model/runs --name demo
	$(VENV)/bin/eval-pose --weights demo-output/model/runs/demo/best.pt --data demo-output/model/data --split val --out demo-output/model/eval
	$(VENV)/bin/predict-pose demo-output/model/data/dicom --weights demo-output/model/runs/demo/best.pt --out demo-output/model/predict
	@echo "demo-output/model: data/ (DESIGN §8 dataset from the simulator's truth), runs/demo/ (checkpoints, results.csv), eval/ (metrics), predict/ (pose JSON, overlays)"
	@echo "three epochs on 40 frames only show the pipeline: see bench/RESULTS.md for what training reaches"

bench: bootstrap
	$(PY) bench/render.py
	$(PY) bench/protocol.py
	$(PY) bench/acquire.py
	$(PY) bench/infer.py
	$(PY) bench/train.py
	$(PY) bench/calibrate.py --budget
	$(PY) bench/label.py --frames 300 --screw-frames 120 --budget

clean:
	rm -rf demo-output .pytest_cache
