# The two commands of the README:
#   make demo   the whole pipeline on the synthetic world (provisions libtorch on first use;
#               THREADS=N sets every stage's libtorch threads)
#   make test   the whole test suite, formatting and lints included
# Both provision libtorch 2.11.0 from PyPI into a cache shared by every clone on this machine.
SHELL := bash
CARGO ?= cargo

# The libtorch variant (scripts/torch-variant.sh): cu130 on a machine with an NVIDIA driver or
# with MD4ALL_TORCH=cu130, else cpu. The cu130 build links the CUDA libtorch in the cache and
# lives in its own target folder, so the two variants never share build outputs.
TORCH_VARIANT := $(shell scripts/torch-variant.sh)
ifeq ($(TORCH_VARIANT),cu130)
  ifndef LIBTORCH
    export LIBTORCH := $(shell scripts/setup-libtorch.sh --root cu130)
    # The setup step provisions this LIBTORCH rather than taking it as the user's own.
    SETUP_ENV := env -u LIBTORCH
  endif
  export CARGO_TARGET_DIR ?= target/cu130
endif

.PHONY: setup demo test gpu-tests build release release-nccl lint fmt clean-demo

setup:
	@$(SETUP_ENV) scripts/setup-libtorch.sh $(TORCH_VARIANT)

build: setup
	$(CARGO) build --workspace --bins

release: setup
	$(CARGO) build --workspace --release --bins

# The release binaries with NCCL for data-parallel training on GPUs (MD4ALL_TORCH=cu130 make
# release-nccl on a machine without a driver); the headers come from PyPI
# (scripts/setup-cuda-headers.sh).
release-nccl: setup
	CUDA_HOME="$$(scripts/setup-cuda-headers.sh)" $(CARGO) build --workspace --release --bins \
	  --features md4all-depth/nccl,md4all-forkgan/nccl

demo: release
	@THREADS="$(THREADS)" scripts/demo.sh

# Binaries first: the end-to-end tests in tests/ drive them (cargo builds another package's
# binaries only for that package's own tests). The tests run side by side on libtorch's OpenMP
# pools: passive waiting keeps idle OpenMP threads from spinning on the cores others need
# (src/lib.rs, `command`); it changes no result.
test: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) build --workspace --bins
	OMP_WAIT_POLICY=PASSIVE $(CARGO) test --workspace
	$(CARGO) clippy --workspace --all-targets -- -D warnings

# The CUDA end-to-end tests (a machine with a GPU; benches/gpu_check.sh runs them).
gpu-tests: setup
	$(CARGO) build --workspace --bins
	$(CARGO) test -p md4all --features cuda-tests --test amp --test info -- --test-threads 1

lint: setup
	$(CARGO) fmt --all -- --check
	$(CARGO) clippy --workspace --all-targets -- -D warnings

fmt:
	$(CARGO) fmt --all

clean-demo:
	rm -rf demo
