# The README's two commands: `make run` and `make test`. Both create .venv on first use.
PY      ?= python3
VENV    := .venv
VPY     := $(VENV)/bin/python
# torch is pinned here, in the install command, not in pyproject.toml: the pin names a
# CPU build that lies on our machines; users elsewhere get their own build.
TORCH_PIN ?= torch==2.13.0
STAMP   := $(VENV)/.installed

.PHONY: run test lint install clean mutation

$(STAMP): pyproject.toml eaip_torch/_dtw.c
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q "$(TORCH_PIN)" -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

# The main job: the paper's Section IV grid (IP/EaIP x full/partial x position/forcing x
# clean/noisy), then the table, the claims and Fig 4 of that sweep; the README's results
# section (between its results markers) is rewritten from that sweep.
run: $(STAMP)
	@sweep=outputs/paper_toy/$$(date +%Y-%m-%d_%H-%M-%S); \
	$(VPY) scripts/train.py -m experiment=paper_toy hydra.sweep.dir=$$sweep && \
	$(VPY) scripts/report.py $$sweep --update-readme README.md

lint: $(STAMP)
	$(VPY) -m ruff check .
	$(VPY) -m ruff format --check .

test: lint
	$(VPY) -m pytest

# Mutation testing (mutmut) of the core modules on their fast test subsets; slow, so not in
# CI. Writes outputs/mutation/report.md (kill rates and every survivor). One module:
# make mutation MODULES=dmp
MODULES ?=
mutation: $(STAMP)
	$(VPY) scripts/mutation.py $(MODULES)

clean:
	rm -rf $(VENV) build *.egg-info
