"""``eaip-train``: fit an IP or EaIP, evaluate it and write checkpoint, metrics and figures.

Examples::

    eaip-train                                  # EaIP, toy data, full observation
    eaip-train model=ip data.observe=partial
    eaip-train trainer=lightning                # learn sigma^2, sigma_e^2, cov_reg
    eaip-train -m experiment=paper_toy          # the Section IV grid
    eaip-report outputs/multirun/<date>         # table + Fig 4 of a sweep
"""

from __future__ import annotations

import hydra
from omegaconf import DictConfig

from eaip_torch.runner import run_job


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    # in a sweep a failing job writes error.txt into its own directory and the sweep goes on
    return run_job(cfg)


if __name__ == "__main__":
    main()
