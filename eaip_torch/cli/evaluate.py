"""``eaip-evaluate``: re-evaluate a trained run from its checkpoint (Hydra).

    eaip-evaluate checkpoint=outputs/runs/<date>/model.pt
    eaip-evaluate checkpoint=... eval.observed_lengths=[25,50]

The data are rebuilt from the run's own resolved config (``config_resolved.json`` beside the
checkpoint); metrics.csv and metrics.json are written into this evaluation's run directory.
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

import eaip_torch as ep
from eaip_torch.experiment import write_metrics
from eaip_torch.runner import evaluate_run, fail, run_meta, seed_everything


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    if not cfg.get("checkpoint"):
        fail("give checkpoint=<run dir>/model.pt")
    ckpt = Path(cfg.checkpoint)
    if not ckpt.is_file():
        fail(f"checkpoint {ckpt} does not exist")
    trained_cfg = OmegaConf.create(json.loads((ckpt.parent / "config_resolved.json").read_text()))
    seed_everything(int(trained_cfg.seed))
    model = ep.InteractionPrimitive.load(ckpt)
    data = instantiate(trained_cfg.data)
    merged = OmegaConf.merge(trained_cfg, {"eval": cfg.eval})
    rows = evaluate_run(model, data, merged)
    out = Path(HydraConfig.get().runtime.output_dir)
    meta = run_meta(trained_cfg, model, data, float("nan"))
    meta["checkpoint"] = str(ckpt)
    write_metrics(rows, out, meta)
    for r in rows:
        print(
            f"{r['split']:5s} observed={r['observed']:4d} DTW={r['dtw_mean']:8.1f} "
            f"coverage95={r['coverage95']:.2f}"
        )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
