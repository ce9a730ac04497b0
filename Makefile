# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
# torch is pinned first so that pip takes the CPU build from local disk instead of a CUDA build.
TORCH  ?= torch==2.13.0
STAMP  := $(VENV)/.installed

.PHONY: install proto test lint demo bench clean

$(STAMP): pyproject.toml setup.py proto/defocus/v1/*.proto
	@# pyrealsense2's wheel links libusb-1.0 (Debian: libusb-1.0-0); installed here when we may.
	@ldconfig -p | grep -q 'libusb-1.0.so.0' || { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null && \
		apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null; } || \
		echo "note: libusb-1.0 is missing (apt-get install libusb-1.0-0); the RealSense backend and its tests need it"
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet "$(TORCH)"
	$(BIN)/pip install --quiet -e ".[agent,server,calib,dev]"
	touch $(STAMP)

install: $(STAMP)

# The gRPC code is generated next to the .proto files; every install runs this too (setup.py).
proto: $(STAMP)
	$(BIN)/python proto/generate.py

test: $(STAMP)
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

# Each run writes a new folder under demo-out/: results are never overwritten.
demo: $(STAMP)
	$(BIN)/depth-server render-sample -o demo-out/$$(date +%Y%m%d-%H%M%S)

bench: $(STAMP)
	$(BIN)/python bench/optics_bench.py

clean:
	rm -rf $(VENV) demo-out bench-out .pytest_cache .ruff_cache
