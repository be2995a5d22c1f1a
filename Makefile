# The README's two commands: `make run` and `make test`. Both create .venv on first use:
# `make run` installs the extras the study needs ([all]), `make test` adds the test tools.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
# torch is pinned here, in the install command, not in pyproject.toml: the pin names a
# CPU build that lies on our machines; users elsewhere get their own build.
TORCH_PIN ?= torch==2.13.0
STAMP   := $(VENV)/.installed
STAMP_ALL := $(VENV)/.installed-all

.PHONY: run readme test lint install install-all docs docs-serve examples wheel release clean \
	mutation robustness fuzz

# [test] = [all] (train, robot, plot, ros, sweep, examples) + [docs] + the test tools
$(STAMP): pyproject.toml eaip_torch/_dtw.c
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q "$(TORCH_PIN)" -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

# [all] only: what the console scripts and the study use, no test tools
$(STAMP_ALL): pyproject.toml eaip_torch/_dtw.c
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q "$(TORCH_PIN)" -e ".[all]"
	touch $(STAMP_ALL)

install-all: $(STAMP_ALL)

# The main job: the paper's Section IV grid (IP/EaIP x full/partial x position/forcing x
# clean/noisy), then the table, the claims and Fig 4 of that sweep, all under outputs/
# (which git ignores): it changes no tracked file.
run: $(STAMP_ALL)
	@sweep=outputs/paper_toy/$$(date +%Y-%m-%d_%H-%M-%S); \
	$(VENV)/bin/eaip-train -m experiment=paper_toy hydra.sweep.dir=$$sweep && \
	$(VENV)/bin/eaip-report $$sweep

# The same sweep, then its headline table into README.md and every table into
# docs/results.md (each between its results markers).
readme: $(STAMP_ALL)
	@sweep=outputs/paper_toy/$$(date +%Y-%m-%d_%H-%M-%S); \
	$(VENV)/bin/eaip-train -m experiment=paper_toy hydra.sweep.dir=$$sweep && \
	$(VENV)/bin/eaip-report $$sweep --update-readme README.md --update-results docs/results.md

lint: $(STAMP)
	$(VPY) -m ruff check .
	$(VPY) -m ruff format --check .

# pytest includes the slow packaging checks (wheel, fresh venvs), the docs build
# (mkdocs build --strict) and the examples; `-m "not slow"` skips the fresh venvs. It runs in
# parallel (pytest-xdist: one worker per logical CPU, at most 4), each test file on one worker
# (--dist loadfile), so that a file's module fixtures are built once.
# The second pass re-runs the numeric tests (marker `numeric`, see tests/conftest.py) rounded
# another way, so that a tolerance that holds only on one machine's rounding fails here too:
# 2 threads, MKL's and OpenBLAS's generic kernels and ATen's unvectorised ones (other
# summation orders and blockings in the BLAS, other ulps in exp/log), and the toy fits' sums
# over the demonstrations in another order (EAIP_TEST_REORDER). About a minute on 2 cores.
test: lint
	$(VPY) -m pytest -n logical --maxprocesses=4 --dist loadfile --durations=10
	OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 MKL_CBWR=COMPATIBLE OPENBLAS_CORETYPE=Prescott \
	ATEN_CPU_CAPABILITY=default EAIP_TEST_REORDER=1 \
	$(VPY) -m pytest -m "numeric and not slow" -p no:cacheprovider -q

# the documentation site, into site/ (the API reference comes from the docstrings)
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict

docs-serve: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs serve

examples: $(STAMP)
	cd examples && for f in *.py; do ../$(VPY) $$f || exit 1; done

wheel: $(STAMP)
	$(VPY) -m pip wheel --no-deps --no-build-isolation -w dist .

# A release's files: the sdist and a wheel (python -m build), checked by twine. The version is
# eaip_torch.__version__ (pyproject.toml reads it). Publishing is then `twine upload dist/*`;
# .github/workflows/release.yml does all of it on a tag vX.Y.Z, with manylinux wheels.
release: $(STAMP_ALL)
	$(VPY) -m pip install -q "$(TORCH_PIN)" -e ".[release]"
	rm -rf dist
	$(VPY) -m build --outdir dist .
	$(VPY) -m twine check --strict dist/*
	@echo "built eaip_torch $$($(VPY) -c 'import eaip_torch; print(eaip_torch.__version__)') into dist/"

# The robustness table (auto noise levels against fixed ones on the toy, Baxter and LASA),
# rewritten between the robustness markers of docs/robustness.md; a few minutes, so not in CI.
robustness: $(STAMP)
	nice -n 10 $(VPY) scripts/robustness.py --shrinkage --update-readme docs/robustness.md

# A fuzz campaign: tests/test_fuzz.py with FUZZ_EXAMPLES examples per property from a random
# seed, printed first (SEED=<n> repeats a campaign), not the suite's fixed 40. Slow, so not
# in CI.
FUZZ_EXAMPLES ?= 300
SEED ?=
fuzz: $(STAMP)
	@seed=$(if $(SEED),$(SEED),$$(od -An -N4 -tu4 /dev/urandom | tr -d ' ')); \
	echo "fuzz campaign: make fuzz SEED=$$seed FUZZ_EXAMPLES=$(FUZZ_EXAMPLES)"; \
	EAIP_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) $(VPY) -m pytest tests/test_fuzz.py -m "" -q \
	-p no:cacheprovider --hypothesis-seed=$$seed

# Mutation testing (mutmut) of the core modules on their fast test subsets; slow, so not in
# CI. Writes outputs/mutation/report.md (kill rates and every survivor). One module:
# make mutation MODULES=dmp
MODULES ?=
mutation: $(STAMP)
	$(VPY) scripts/mutation.py $(MODULES)

clean:
	rm -rf $(VENV) build dist site *.egg-info
