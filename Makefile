# The two commands a newcomer runs: `make demo` and `make test`. Both install what they need first.
PYTHON ?= python3
UV := $(PYTHON) -m uv
export HF_HUB_OFFLINE := 1
export MUJOCO_GL := egl

.PHONY: setup demo test lint

setup:
	@$(UV) --version >/dev/null 2>&1 || $(PYTHON) -m pip install --quiet uv
	$(UV) sync --frozen

demo: setup
	$(UV) run ghvae submit jobs/demo.yaml

test: setup
	$(UV) run pytest -q -n auto --dist loadgroup

lint: setup
	$(UV) run ruff check .
	$(UV) run ruff format --check .
