# Two commands do all set-up on a fresh machine: `make dataset` and `make test`.
# Both first run `install`, which is skipped when the stamp for the current
# pins exists.
SHELL := /bin/bash
.DEFAULT_GOAL := help

PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
# Debian packages the stack needs beyond a base image: Open3D loads libusb,
# Mitsuba's LLVM backend needs LLVM 19 (LLVM 15 aborts in the path tracer),
# the evaluation report's test renders the HTML in headless Chromium.
APT_PACKAGES := libusb-1.0-0 libllvm19 chromium
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
SETUP_HASH := $(shell cat requirements.txt requirements-lock.txt pyproject.toml | sha256sum | cut -c1-12)-$(shell echo $(APT_PACKAGES) | sha256sum | cut -c1-6)
STAMP := $(VENV)/.installed-$(SETUP_HASH)

RECIPE ?= mini
OUT ?=
DATA ?= data/mini
METHODS ?= all
WORKERS ?=
STOP_RULE ?= both
MODE ?=
REVISITS ?=
STARTS ?=
VERSUS_CACHED ?=
RESULTS ?=
SPARSE ?=
SCENES ?=
SPLIT ?=
BENCH ?=
MAP ?=
QUERY ?=
FOCAL ?=
CONFIG ?= cpu-small
ANL_CONFIG ?= anl
FRAMES ?= ../shared/data/7scenes-redkitchen
REGRESSOR_SCENES ?=
REGRESSOR_NAME ?=

.PHONY: help install dataset real-scene test bench relocalise forest regressor-encoder addon eval train train-anl clean-venv

help:
	@echo "make dataset [RECIPE=mini] [OUT=data/<recipe>] [WORKERS=n] [RAY_ADDRESS=addr]  build a dataset (installs on first use)"
	@echo "make real-scene [FRAMES=dir] [OUT=data/real-<dir>]  a one-scene dataset from a real RGB-D sequence (7-Scenes layout)"
	@echo "make test                                       run the test suite (installs on first use)"
	@echo "make bench [BENCH='name ...']                   run benchmarks -> benchmarks/results/*.json"
	@echo "make relocalise MAP=dir QUERY=dir OUT=dir [FOCAL=px]  adapt the forest to MAP, localise QUERY"
	@echo "make forest                                     retrain the shipped forest on the acl-synthetic train split"
	@echo "make regressor-encoder [REGRESSOR_SCENES=0] [REGRESSOR_NAME=acl15]  pretrain the regressor's encoder (docs/regressor.md)"
	@echo "make eval [DATA=data/mini] [METHODS=all] [OUT=reports/<date>] [WORKERS=n] [RAY_ADDRESS=addr] [STOP_RULE=both|ambiguity|paper,ambiguity-motion] [SPARSE=default|m1,m2] [SCENES=n] [STARTS=n] [SPLIT=val|test] [MODE=cached [REVISITS=live|frozen]|live [VERSUS_CACHED=<cached OUT>]] [RESULTS=results/<dataset>]  baselines + policies under each stop rule -> OUT/report.html (+ RESULTS/<mode>/<rule>/summary.json)"
	@echo "make addon                                      build the Blender extension zip -> dist/aclkit-<version>-<platform>.zip"
	@echo "make train [CONFIG=cpu-small]                   PPO on the policy/configs/<CONFIG>.yaml run -> runs/<name>/ (resumes)"
	@echo "make train-anl [ANL_CONFIG=anl]                 ANL: PPO on the Markov belief, eval/configs/<ANL_CONFIG>.yaml -> runs/<name>/ (resumes), shipped to policy/artifacts/anl.zip"
	@echo "make install                                    only the set-up: apt packages, .venv, pins"

install: $(STAMP)

$(STAMP): requirements.txt requirements-lock.txt pyproject.toml
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $$missing; \
	fi
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt -c requirements-lock.txt
	$(PY) -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e .
	@rm -f $(VENV)/.installed-*
	@touch $@
	@echo "set-up complete ($(STAMP))"

dataset: install
	$(VENV)/bin/aclkit dataset --recipe $(RECIPE) $(if $(OUT),--out $(OUT)) $(if $(WORKERS),--workers $(WORKERS)) $(if $(RAY_ADDRESS),--ray-address $(RAY_ADDRESS))

# A real posed RGB-D sequence as a one-scene dataset (orchestrate/real_scene.py): the TSDF world mesh, the real
# keyframes as the basis stream, then the usual stages; `make eval DATA=<OUT>` evaluates it.
real-scene: install
	$(VENV)/bin/aclkit real-scene --frames $(FRAMES) $(if $(OUT),--out $(OUT))

test: install
	$(PY) -m pytest -q

bench: install
	$(VENV)/bin/aclkit bench $(BENCH)

relocalise: install
	@test -n "$(MAP)" -a -n "$(QUERY)" -a -n "$(OUT)" || { echo "usage: make relocalise MAP=<folder> QUERY=<folder> OUT=<folder> [FOCAL=<px>]"; exit 2; }
	$(VENV)/bin/aclkit relocalise --map $(MAP) --query $(QUERY) --out $(OUT) $(if $(FOCAL),--focal $(FOCAL))

forest: install
	$(VENV)/bin/aclkit dataset --recipe acl-synthetic --out data/acl-synthetic --split train
	$(PY) -m policy.relocaliser.forest

# The scene-coordinate regressor's encoder (policy/regressor/configs/encoder.yaml; resumes from runs/regressor-<name>/).
# REGRESSOR_SCENES=0 uses every acl-synthetic train scene whose render stage has run (the shipped encoder: the first 3);
# give it another REGRESSOR_NAME so the shipped artefact is not overwritten.
regressor-encoder: install
	$(VENV)/bin/aclkit dataset --recipe acl-synthetic --out data/acl-synthetic --split train --stages scene,scan,render
	$(PY) -m policy.regressor.encoder_training --config policy/regressor/configs/encoder.yaml \
	  $(if $(REGRESSOR_SCENES),--max-scenes $(REGRESSOR_SCENES)) $(if $(REGRESSOR_NAME),--name $(REGRESSOR_NAME))

# STOP_RULE=both (the default): every method under the default rule and the paper's, each into OUT/<rule>/, and
# OUT/report.html with both side by side; one rule (STOP_RULE=ambiguity) writes into OUT itself.
# RESULTS=results/<dataset>: also the committed form, RESULTS/<mode>/<rule>/summary.json + report.md (eval/results_summary.py).
eval: install
	$(VENV)/bin/aclkit eval --data $(DATA) --methods $(METHODS) $(if $(OUT),--out $(OUT)) $(if $(WORKERS),--workers $(WORKERS)) $(if $(RAY_ADDRESS),--ray-address $(RAY_ADDRESS)) $(if $(STOP_RULE),--stop-rule $(STOP_RULE)) $(if $(SPARSE),--sparse $(SPARSE)) $(if $(SCENES),--scenes $(SCENES)) $(if $(STARTS),--starts $(STARTS)) $(if $(SPLIT),--split $(SPLIT)) $(if $(MODE),--mode $(MODE)) $(if $(REVISITS),--revisits $(REVISITS)) $(if $(VERSUS_CACHED),--versus-cached $(VERSUS_CACHED)) $(if $(RESULTS),--summary-out $(RESULTS))

# The zip bundles a copy of aclkit/, pipeline/, policy/ and the wheels the stages import
# (blender_addon/build_addon.py says which and why); it installs offline.
addon: install
	$(PY) blender_addon/build_addon.py

# PPO training (policy/agent/train.py): TensorBoard logs, checkpoints and the exported policy in runs/<name>/;
# a config with a teacher: block (cpu-small-teacher) first imitates the oracle teacher (docs/teacher.md);
# rerunning resumes from the newest checkpoint (and skips finished imitation phases).
train: install
	$(PY) -m policy.agent.train --config $(CONFIG)

# ANL (eval/anl_train.py, docs/anl.md): PPO on Markov localisation's belief over the train scenes that have their
# 'model' stage; resumes from runs/<name>/checkpoints/ (each segment stops after wall_clock_limit_s); --ship copies
# the export to policy/artifacts/anl.zip, the checkpoint `aclkit eval --methods anl` runs.
train-anl: install
	$(PY) -m eval.anl_train --config $(ANL_CONFIG) --ship

clean-venv:
	rm -rf $(VENV)
