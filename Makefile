# Quick start: `make demo` runs the main job, `make test` the tests; both install into .venv first.
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.fp-adapter-installed

.PHONY: install demo press test test-claims lerobot-env test-lerobot test-slow lint bench reproduce
install: $(STAMP)
$(STAMP): pyproject.toml scripts/install.sh
	bash scripts/install.sh $(VENV)
	touch $@

demo: install
	$(BIN)/python examples/flip_pybullet.py --out results/flip_pybullet

press: install
	$(BIN)/python examples/press_and_slide.py --backend pybullet --plot press_and_slide.png

# The default suite, then ruff: timing-free, so it passes on a loaded machine.
test: install
	$(BIN)/python -m pytest -q
	$(BIN)/ruff check .

# The slow tests behind the README's figures: expert success >= 95% per task and backend (20
# seeds), the interaction-frame recovery figures, and the shipped checkpoints' success.
CLAIM_TESTS := tests/test_tasks.py tests/test_labelling.py tests/test_shipped_checkpoints.py
test-claims: install
	$(BIN)/python -m pytest -q -m slow $(CLAIM_TESTS)

# LeRobot's path (issue 15), in LeRobot 0.4.4's own environment (it needs torch < 2.11; PyPI's is
# a CUDA build, ~7 GB, created once in LEROBOT_ENV): the export read back by LeRobot's own
# LeRobotDataset, then examples/lerobot_act end to end at toy size (4 demos, 50 ACT steps).
LEROBOT_ENV ?= $(abspath .lerobot-env)
lerobot-env: install
	FP_LEROBOT_ENV=$(LEROBOT_ENV) $(BIN)/python examples/lerobot_act/run.py --setup-only
	$(LEROBOT_ENV)/bin/python -m pip install -q "pytest>=8"

test-lerobot: lerobot-env
	$(LEROBOT_ENV)/bin/python -c "from lerobot.datasets.lerobot_dataset import LeRobotDataset"
	$(LEROBOT_ENV)/bin/python -m pytest -q -p no:cacheprovider tests/test_lerobot_export.py
	FP_LEROBOT_ENV=$(LEROBOT_ENV) $(BIN)/python -m pytest -q -m slow tests/test_lerobot_act_example.py

test-slow: install
	$(BIN)/python -m pytest -q -m slow

lint: install
	$(BIN)/ruff check .

bench: install
	$(BIN)/fp-adapter bench controller --backend pybullet --json

reproduce: install
	PATH=$(abspath $(BIN)):$$PATH bash scripts/reproduce.sh runs
