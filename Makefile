# Quick start: `make demo` runs the main job, `make test` the tests; both install into .venv first.
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.fp-adapter-installed

.PHONY: install demo press test test-claims test-slow lint bench reproduce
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

test-slow: install
	$(BIN)/python -m pytest -q -m slow

lint: install
	$(BIN)/ruff check .

bench: install
	$(BIN)/fp-adapter bench controller --backend pybullet --json

reproduce: install
	PATH=$(abspath $(BIN)):$$PATH bash scripts/reproduce.sh runs
