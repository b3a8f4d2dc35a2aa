# The README's two commands: `make demo` (the main job on the embedded default: a sequence the
# synthetic generator renders, no download) and `make test` (the test suite). Both bootstrap
# .venv on first use and are idempotent.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-all test-opencl venv bench bench-peers device-wheels clean

venv: $(STAMP)

# Reinstall only when the package metadata changes. torch==2.13.0 is the CPU build on disk.
# setuptools writes giga_tof_cl.egg-info beside the sources while it installs; the editable
# install keeps its metadata in .venv, so the leftover goes and the checkout stays as cloned.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[train,dev]'
	@# no device that compiles kernels (the pip PoCL on a CPU its LLVM does not know): add
	@# Intel's CPU runtime
	@$(VENV)/bin/giga-tof devices > /dev/null 2>&1 || $(PY) -m pip install -q -e '.[train,dev,intel-cpu]'
	@rm -rf giga_tof_cl.egg-info
	@touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/giga-tof demo

# Default suite (slow tests deselected). pytest exit 5 (no tests collected) is a failure.
# The suite writes nothing into the checkout; bytecode caches go to the temp folder too.
PYCACHE := PYTHONPYCACHEPREFIX=$${TMPDIR:-/tmp}/giga-tof-cl-pycache
test: $(STAMP)
	@$(PYCACHE) $(PY) -m pytest -m "not slow" -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi; exit $$rc

test-all: $(STAMP)
	@$(PYCACHE) $(PY) -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests: failing"; exit 1; fi; exit $$rc

# The other OpenCL implementations this machine can reach (Intel's CPU runtime from pip, PoCL 3.1
# and Oclgrind from Debian where apt has them), installed into .opencl/ (the ICD loader is
# pointed there with OCL_ICD_VENDORS, never at the system's vendor folder), then on each and on
# the pip PoCL: validate, the opencl_portable tests and a short profile. NAMES=... runs a few.
test-opencl: $(STAMP)
	@bash opencl/install.sh
	@$(PY) opencl/check.py $(NAMES)

bench: $(STAMP)
	$(PY) bench/engine_vs_torch.py

# The engine against torch, onnxruntime and OpenVINO (bench/peers.py); their packages are the
# optional bench extra, installed here only.
bench-peers: $(STAMP)
	$(PY) -m pip install -q -e '.[train,dev,bench]'
	@rm -rf giga_tof_cl.egg-info
	$(PY) bench/peers.py

# Wheels for bench/device_check.sh on a GPU machine without network access (Python 3.12 there).
device-wheels: $(STAMP)
	$(PY) -m pip download -q --only-binary=:all: --python-version 3.12 --no-deps \
		-d .device/wheels pyopencl pytools platformdirs siphash24 typing_extensions openexr

clean:
	rm -rf $(VENV) build *.egg-info
