# Every target sets up the environment first when it is missing (see `setup`).
# Variables: CLASS=chair|table, SIZE=small|paper, SHARD=i/N, COUNT=N, RECIPE=smoke|cpu|paper, ZOO=DIR,
# ARGS="extra flags".
SHELL := /bin/bash
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.setup-stamp
CLASS ?= chair
SIZE ?= small
SHARD ?= 0/1
CACHE ?= cache
COUNT ?= 40
RECIPE ?= smoke
ZOO ?=
ARGS ?=
DEB_PACKAGES := libosmesa6 libgl1 libegl1 libxrender1 libxi6 libxkbcommon0 libsm6 libxxf86vm1 libxfixes3 libusb-1.0-0
export PYOPENGL_PLATFORM ?= osmesa
export OPENCV_IO_ENABLE_OPENEXR := 1

.PHONY: help setup lock test demo zoo objects dataset recording seg-recordings segment train qat export-jetson bench results launch clean

help:
	@grep -E '^## ' Makefile | sed 's/^## //'

## setup          build .venv from the pinned lock (quick when nothing changed)
setup: $(STAMP)

$(STAMP): requirements/lock.txt pyproject.toml
	@missing=$$(for p in $(DEB_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages: $$missing"; \
	  if [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  else sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; fi; \
	fi
	test -x $(PY) || python3.11 -m venv $(VENV) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --no-deps -r requirements/lock.txt
	$(PY) -m pip install -q --no-deps --no-build-isolation -e .
	touch $(STAMP)

## lock           pin the environment as installed into requirements/lock.txt (add a package first with
##                `.venv/bin/pip install --no-deps NAME==VERSION` and its dependencies, then `make lock`)
lock: $(STAMP)
	@head=$$(grep '^#' requirements/lock.txt); \
	$(PY) -m pip freeze --all --exclude-editable | grep -v "^pip==" | sort -f > requirements/lock.txt.tmp && \
	  (echo "$$head"; cat requirements/lock.txt.tmp) > requirements/lock.txt && rm requirements/lock.txt.tmp

## test           the test suite (what CI runs)
test: $(STAMP)
	$(VENV)/bin/lint-imports --no-cache  # no cache folder in the tree; the check takes under a second
	$(PY) -m pytest -q $(ARGS)

## demo           the main job on a small built-in default
demo: $(STAMP)
	$(PY) -m evaluation.demo $(ARGS)

## zoo            the whole chain of a recipe, resumable: make zoo RECIPE=smoke|cpu|paper [ZOO=DIR] (default cache/zoo/RECIPE)
zoo: $(STAMP)
	$(PY) -m pipeline run --recipe $(RECIPE) $(if $(ZOO),--zoo $(ZOO)) $(ARGS)

## objects        regenerate the committed object catalogue in assets/objects/
objects: $(STAMP)
	$(PY) -m scenegen.library catalogue --out assets/objects $(ARGS)

## dataset        render a keypoint dataset: make dataset CLASS=chair SIZE=small|paper SHARD=i/N
dataset: $(STAMP)
	$(PY) -m scenegen.dataset render --class $(CLASS) --size $(SIZE) --shard $(SHARD) --out $(CACHE)/datasets/$(CLASS) --merge $(ARGS)
	$(PY) -m scenegen.dataset validate --class $(CLASS) --out $(CACHE)/datasets/$(CLASS)

## recording      render a multi-camera RGB-D recording in the BEHAVE layout
recording: $(STAMP)
	$(PY) -m scenegen.recording --out $(CACHE)/recordings $(ARGS)

## seg-recordings render COUNT recordings (train-split objects, seeds 2000+) as segmentation training data
seg-recordings: $(STAMP)
	$(PY) -m scenegen.recording --out $(CACHE)/recordings_train --count $(COUNT) --seed 2000 --frames 3 \
	  --width 480 --height 360 --set objects.split=train $(ARGS)

## segment        train the per-pixel segmentation network (background, chair, table, person)
segment: $(STAMP)
	$(PY) -m training.segmentation train --config configs/segment.yaml $(ARGS)

## train          train a keypoint network: make train CLASS=chair
train: $(STAMP)
	$(PY) -m training.train --config configs/train.yaml --set data.cls=$(CLASS) $(ARGS)

## qat            quantization-aware fine-tuning of a trained keypoint network, for INT8: make qat CLASS=chair
qat: $(STAMP)
	$(PY) -m training.train --config configs/train_qat.yaml --set data.cls=$(CLASS) $(ARGS)

## export-jetson  export what make train / qat / segment wrote: ONNX FP32/FP16/INT8, cards, checkpoints (ZOO=DIR, default cache/zoo)
export-jetson: $(STAMP)
	$(PY) -m export.zoo $(if $(ZOO),--set out=$(ZOO)) $(ARGS)

## bench          run every benchmark and record the figures in docs/benchmarks.md
bench: $(STAMP)
	$(PY) -m evaluation.bench $(ARGS)

## results        docs/results.md and the README's results table from the zoo's cards, docs/benchmarks.json and docs/report
results: $(STAMP)
	$(PY) -m evaluation.results $(ARGS)

## launch         run the runtime against a recording: make launch ARGS="--source ... --object ..."
launch: $(STAMP)
	$(VENV)/bin/runtime launch $(ARGS)

clean:
	rm -rf $(VENV)
