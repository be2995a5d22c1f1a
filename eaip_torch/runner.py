"""What the thin Hydra scripts share: building, fitting, evaluating, writing a run.

This is the only module of the package that imports Hydra; ``import eaip_torch`` does not load
it, so a robot controller that imports the models gets no Hydra in its process.
"""

from __future__ import annotations

import json
import random
import sys
import time
import traceback
from pathlib import Path

import numpy as np
import torch
from hydra.core.hydra_config import HydraConfig
from hydra.errors import InstantiationException
from hydra.types import RunMode
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf
from tqdm import tqdm

import eaip_torch as ep
from eaip_torch.experiment import evaluate, fit_model, write_atomic, write_metrics


class ConfigError(SystemExit):
    pass


def fail(msg: str):
    print(f"config error: {msg}", file=sys.stderr)
    raise ConfigError(2)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - third-party code may use the global RNG
    torch.manual_seed(seed)


def build(cfg: DictConfig):
    """Model first: a bad model value fails before any data is generated."""
    try:
        observe = cfg.data.get("observe")
        observed = None
        if cfg.data.get("_target_", "").endswith("toy_experiment_data"):
            if observe not in ep.experiment.OBSERVE_MODES:
                fail(f"data.observe must be one of {ep.experiment.OBSERVE_MODES}, got {observe!r}")
            observed = [0, 1] if observe == "full" else [0]
        model_probe = instantiate(cfg.model, observed_dofs=observed or [0])
        del model_probe
        data = instantiate(cfg.data)
        model = instantiate(cfg.model, observed_dofs=data.observed_dofs)
    except InstantiationException as err:
        cause = err.__cause__ or err
        fail(f"{type(cause).__name__}: {cause}")
    return model, data


def run_job(cfg: DictConfig) -> float:
    """:func:`run_training`, except that in a multirun a failing job records its error in
    ``error.txt`` of its own directory and returns NaN, so the other jobs still run and
    ``eaip-report`` lists it as failed. A single run re-raises."""
    try:
        return run_training(cfg)
    except ConfigError:
        raise
    except Exception:
        hc = HydraConfig.get()
        if hc.mode != RunMode.MULTIRUN:
            raise
        out = Path(hc.runtime.output_dir)
        write_atomic(out / "error.txt", traceback.format_exc())
        print(f"job {hc.job.num} failed; see {out / 'error.txt'}", file=sys.stderr)
        return float("nan")


def run_training(cfg: DictConfig) -> float:
    out = Path(HydraConfig.get().runtime.output_dir)
    seed_everything(int(cfg.seed))
    model, data = build(cfg)
    t0 = time.perf_counter()
    training = None
    if cfg.get("trainer") is not None:  # trainer=lightning; the default closed form has none
        model, training = learn_hyperparameters(model, data, cfg, out)
    else:
        fit_model(model, data)
    fit_s = time.perf_counter() - t0
    resolved = OmegaConf.to_container(cfg, resolve=True)
    model.save(out / "model.pt")
    write_atomic(out / "config_resolved.json", json.dumps(resolved, indent=2))
    rows = evaluate_run(model, data, cfg)
    meta = run_meta(cfg, model, data, fit_s)
    if training is not None:
        meta["training"] = training
    write_metrics(rows, out, meta)
    if cfg.eval.get("figures", True):
        write_figures(model, data, cfg, out)
    task = cfg.get("task")
    if task is not None:  # a task's own protocol (e.g. the Baxter covering task, Section V)
        run_task = instantiate(task, _partial_=True)
        run_task(model, data, out, figures=bool(cfg.eval.get("figures", True)))
    main = [r for r in rows if r["split"] == "test" and r["observed"] == cfg.eval.main_length]
    score = main[0]["dtw_mean"] if main else float("nan")
    print(
        f"{meta['model']} ({meta['obs_space']}, observe={meta['observe']}, "
        f"noise={meta['noise_std']}): DTW@{cfg.eval.main_length} = {score:.1f}; wrote {out}"
    )
    return score


def learn_hyperparameters(model, data, cfg, out: Path):
    from eaip_torch.training import fit_hyperparameters

    t = OmegaConf.to_container(cfg.learner, resolve=True)
    if t.get("objective") == "pose":
        t["pose_loss"] = data.extras.get("pose_loss")
        if t["pose_loss"] is None:
            fail("learner.objective=pose needs a data set with a pose loss (data=baxter)")
    try:  # the lightning-hydra-template way: Trainer, loggers and callbacks from _target_
        trainer = instantiate(cfg.trainer, _partial_=True)
        loggers = [instantiate(c) for c in (cfg.get("logger") or {}).values() if c]
        callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c]
    except InstantiationException as err:
        cause = err.__cause__ or err
        fail(f"{type(cause).__name__}: {cause}")
    model, summary = fit_hyperparameters(
        model,
        data,
        out,
        seed=int(cfg.seed),
        trainer=trainer,
        logger=loggers,
        callbacks=callbacks,
        **t,
    )
    learned = ", ".join(f"{k}={v:.3g}" for k, v in summary["learned"].items())
    print(f"learned {learned} (val {summary['objective']} {summary['val_loss']:.4f})")
    return model, summary


def run_meta(cfg, model, data, fit_s: float) -> dict:
    return {
        "model": "eaip" if model.uses_env else "ip",
        "data": data.name,
        "observe": cfg.data.get("observe", "custom"),
        "obs_space": model.obs_space,
        "noise_std": float(cfg.data.get("noise_std", 0.0)),
        "seed": int(cfg.seed),
        "trainer": "closed_form" if cfg.get("trainer") is None else "lightning",
        "fit_seconds": fit_s,
        "n_train": int(data.train.demos.shape[0]),
        "n_test": int(data.test.demos.shape[0]),
        "length": data.length,
    }


def evaluate_run(model, data, cfg) -> list[dict]:
    lengths = list(cfg.eval.observed_lengths)
    rows = []
    for n in tqdm(lengths, desc="evaluate", leave=False, disable=not sys.stderr.isatty()):
        rows += evaluate(model, data, [n])
    if data.novel is not None:
        rows += evaluate(model, data, [cfg.eval.main_length], split="novel")
    if data.val is not None:
        rows += evaluate(model, data, [cfg.eval.main_length], split="val")
    return rows


def write_figures(model, data, cfg, out: Path) -> None:
    from eaip_torch import plotting

    if data.name != "toy":
        return
    plotting.fig2_data(data, out / "fig2_data.png")
    plotting.predictions_plot(model, data, out / "predictions.png", cfg.eval.main_length)
    if model.uses_env and tuple(model.observed_dofs) == (0,):
        plotting.fig3_generalisation(
            model, data, out / "fig3_generalisation.png", cfg.eval.main_length, seed=int(cfg.seed)
        )
