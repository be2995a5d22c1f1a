"""``eaip-train``: fit an IP or EaIP, evaluate it and write checkpoint, metrics and figures.

Examples::

    eaip-train                                  # EaIP, toy data, full observation
    eaip-train model=ip data.observe=partial
    eaip-train trainer=lightning                # learn sigma^2, sigma_e^2, cov_reg
    eaip-train -m experiment=paper_toy          # the Section IV grid
    eaip-report outputs/multirun/<date>         # table + Fig 4 of a sweep

``eaip-train --help`` lists the config groups with an example each. A single run with a bad
config value exits with status 2 before any work. In a sweep (``-m``) a failing job records its
error in ``error.txt`` of its own folder and the other jobs go on; a job that cannot be composed
(an unknown group option, a key its options lack) is reported the same way without running. A
sweep with any failed job exits with status 1 and lists the failed jobs.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

from eaip_torch.runner import run_job


def _find_sweeper() -> None:
    """Make the package's sweeper plugin (``hydra_plugins/eaip_torch_sweeper``, beside
    ``eaip_torch``) importable from a source checkout whose editable install maps
    ``eaip_torch`` only; an installed wheel ships it in site-packages."""
    try:
        found = importlib.util.find_spec("hydra_plugins.eaip_torch_sweeper") is not None
    except ImportError:  # no hydra_plugins at all
        found = False
    root = Path(__file__).resolve().parents[2]
    if not found and (root / "hydra_plugins" / "eaip_torch_sweeper").is_dir():
        sys.path.append(str(root))


_find_sweeper()


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def _train(cfg: DictConfig) -> float:
    # in a sweep a failing job writes error.txt into its own directory and the sweep goes on
    return run_job(cfg)


def main() -> int:
    """Run ``eaip-train`` with ``sys.argv``: 0 when every job finished, 1 when a job of a sweep
    failed (the sweeper has printed the list); a single run's config error exits 2."""
    try:
        from hydra_plugins import eaip_torch_sweeper as sweeper
    except ImportError:  # hydra/sweeper=basic with the plugin missing: Hydra's own behaviour
        sweeper = None
    else:  # this call's sweep only: a sweep that an earlier call in this process ran is not it
        sweeper._LAST = None
    _train()
    return 1 if sweeper is not None and sweeper.last_failures() else 0


if __name__ == "__main__":
    sys.exit(main())
