# The two commands of the README:  `make demo`  and  `make test`.
# Both create .venv on a fresh machine (Python 3.10+), install the package, then run.

VENV   ?= .venv
PY     := $(VENV)/bin/python
ARCH   := $(shell uname -m)
# torch wheels: on x86_64 the machine serves torch 2.14.1 locally; on aarch64 the CPU build 2.9.1.
ifeq ($(ARCH),aarch64)
TORCH  := torch==2.9.1 torchvision==0.24.1
TORCH_GB := 2
else
TORCH  := torch==2.14.1 torchvision==0.29.1
TORCH_GB := 7
endif

.PHONY: install demo test test-all bench clean

$(VENV)/.installed: pyproject.toml
	@# torch's wheels fill TORCH_GB of disk: say so up front instead of pip's mid-install 'No space left on device'.
	@test -x $(PY) && $(PY) -c 'import torch' 2>/dev/null || { \
	  free=$$(df -Pk . | awk 'NR == 2 {print int($$4 / 1048576)}'); \
	  test "$$free" -ge $(TORCH_GB) || { echo "make install: $(TORCH) needs about $(TORCH_GB) GB free disk" \
	    "in $$(pwd), only $$free GB are free; free some space and run make again" >&2; exit 1; }; }
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH)
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

install: $(VENV)/.installed

## Main job: pretrain the tiny UniSplat on the built-in synthetic data (generated on first use).
demo: install
	$(VENV)/bin/unisplat fit --config configs/pretrain/tiny.yaml
	$(VENV)/bin/unisplat verdict $$(ls -t runs/pretrain_tiny/version_*/checkpoints/last.ckpt | head -n 1)

## The default test suite (what CI runs); `make test-all` adds the slow tests.
test: install
	$(PY) -m pytest -q

test-all: install
	$(PY) -m pytest -q -m "not gpu"

clean:
	rm -rf $(VENV) runs lightning_logs .pytest_cache
