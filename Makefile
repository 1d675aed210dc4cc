# Two entry points for a fresh machine: `make demo` and `make test`. Both create .venv and install
# the package with the verified pins (constraints.txt); a second call skips the install.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.stamp-install
# The free disk (GB) a fresh install needs: torch with its CUDA libraries is 7.7 GB installed.
INSTALL_GB ?= 9
CHROMIUM := $(VENV)/.stamp-chromium
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo -n)
export MUJOCO_GL ?= egl
export HF_HUB_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false

.PHONY: install demo test test-slow lint format bench clean

$(STAMP): pyproject.toml constraints.txt plugins_contrib/cogrobot-film/pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@free=$$(df -Pk $(VENV) | awk 'NR == 2 {print int($$4 / 1048576)}'); \
	if ! $(BIN)/python -c "import torch" 2>/dev/null && [ "$$free" -lt $(INSTALL_GB) ]; then \
		echo "make: a fresh install into $(VENV) needs about $(INSTALL_GB) GB free on its disk; $$free GB is free (df -h $(VENV))"; exit 1; fi
	@echo "installing cogrobot and its pinned dependencies into $(VENV) (log: $(VENV)/install.log)"
	@echo "  a fresh install downloads several GB of wheels (torch with its CUDA libraries; 7.7 GB installed)"
	@echo "  and takes about 6 minutes, silently; to watch it: tail -f $(VENV)/install.log"
	@$(BIN)/python -m pip install -c constraints.txt -e '.[all,dev]' -e plugins_contrib/cogrobot-film \
		> $(VENV)/install.log 2>&1 || { grep -v "is ignored" $(VENV)/install.log | tail -40; exit 1; }
	touch $(STAMP)

# Headless Chromium from Debian's packages for the report test (tests/test_report_browser.py); apt-get runs
# only when /usr/bin/chromium is missing. If it cannot be installed the build goes on and that test skips.
$(CHROMIUM): | $(STAMP)
	@if test -x /usr/bin/chromium || { echo "installing chromium (apt-get) for the report test"; \
		$(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq chromium; }; \
	then touch $(CHROMIUM); else echo "chromium could not be installed: the report browser test will be skipped"; fi

install: $(STAMP) $(CHROMIUM)

demo: install
	$(BIN)/cogrobot run --run-dir runs/demo

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/lint-imports --no-cache

format: install
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

test: lint $(CHROMIUM)
	$(BIN)/python -m pytest -q

test-slow: install
	$(BIN)/python -m pytest -q -m slow

bench: install
	for b in benchmarks/bench_*.py; do $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
