# hierface — the two commands a new user needs:
#   make demo    runs the main job on a built-in default (or VIDEO=path/to/your/clip.mp4)
#   make test    installs everything the tests need and runs the whole suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
DEMO_OUT ?= demo
VIDEO  ?=
PYTEST_ARGS ?=

.PHONY: install demo test system-deps clean help

help:
	@echo "make demo [VIDEO=clip.mp4]   run the pipeline on a built-in default or your video -> $(DEMO_OUT)/"
	@echo "make test                    install and run the whole test suite"
	@echo "make install                 create $(VENV) with hierface and its dependencies"

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# System packages the tests need (Debian): chromium for the McGurk browser
# tests (Playwright drives /usr/bin/chromium; it never downloads a browser).
system-deps:
	@if ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "installing chromium (Debian) for the browser tests"; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	  else \
	    echo "chromium not found and not root: the browser tests will be skipped (sudo apt-get install chromium)"; \
	  fi; \
	fi

demo: install
	$(BIN)/hierface demo --out $(DEMO_OUT) $(foreach v,$(VIDEO),--video $(v))

test: install system-deps
	OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
