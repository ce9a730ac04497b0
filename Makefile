# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
# torch is pinned first so that pip takes the CPU build from local disk instead of a CUDA build.
TORCH  ?= torch==2.13.0
STAMP  := $(VENV)/.installed
# Debian packages are installed when we are root on a Debian-like system; elsewhere a note says which.
APT_INSTALL := sh -c '{ [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && apt-get update -qq && \
	DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$$@" >/dev/null; } || \
	echo "note: please install the Debian package(s) $$*"' apt-install

.PHONY: install proto test lint demo bench clean

$(STAMP): pyproject.toml setup.py proto/defocus/v1/*.proto
	@# pyrealsense2's wheel links Debian's libusb-1.0-0 (the RealSense backend and its tests need it).
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || $(APT_INSTALL) libusb-1.0-0
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet "$(TORCH)"
	$(BIN)/pip install --quiet -e ".[agent,server,calib,dev]"
	touch $(STAMP)

install: $(STAMP)

# The gRPC code is generated next to the .proto files; every install runs this too (setup.py).
proto: $(STAMP)
	$(BIN)/python proto/generate.py

# The tests run on TEST_WORKERS pytest-xdist workers, each computing on one core (tests/conftest.py); the Ray
# tests on one of them, one cluster at a time. TEST_WORKERS=0 runs them in this process, one after another.
TEST_WORKERS ?= 2
test: $(STAMP)
	@# the report test renders report.html in headless Chromium
	@command -v chromium >/dev/null || $(APT_INSTALL) chromium
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadgroup

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# The whole workflow: a local depth-server, the simulated rig, upload, solve, report. Each run writes a new
# folder under demo-out/. MARIGOLD=PATH (a local Marigold-LCM checkpoint) uses the paper's prior, on the GPU
# where there is one.
demo: $(STAMP)
	$(BIN)/capture-agent demo -o demo-out $(if $(MARIGOLD),--marigold "$(MARIGOLD)" --device auto)

# The optics benchmark against the unfold baseline: about 7 min on 2 cores and up to 20 GB of memory (the
# baseline's, at 750×1126; each child is capped at 85 % of RAM and a size that cannot fit is skipped).
# `make bench BENCH_ARGS=--quick` takes about 20 s and under 1 GB.
BENCH_ARGS ?=
bench: $(STAMP)
	@echo "make bench: bench/optics_bench.py $(BENCH_ARGS) — about 7 min and up to 20 GB of memory without --quick"
	$(BIN)/python bench/optics_bench.py $(BENCH_ARGS)

clean:
	rm -rf $(VENV) demo-out bench-out .pytest_cache .ruff_cache
