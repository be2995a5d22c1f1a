"""``eaip-evaluate``: re-evaluate a trained run from its checkpoint (Hydra).

    eaip-evaluate checkpoint=outputs/runs/<date>/model.pt
    eaip-evaluate checkpoint=outputs/multirun/<date>/0_model=ip/model.pt
    eaip-evaluate checkpoint=... eval.observed_lengths=[25,50]

A run folder may come from someone else, so nothing in it names code to run: the model is read
with ``torch.load(weights_only=True)`` and its likelihood from the registry
([`register_likelihood`][eaip_torch.environment.register_likelihood]), and the data are rebuilt from
``config_resolved.json`` beside the checkpoint only by one of the package's own data builders
(`DATA_SOURCES`), its arguments checked against the builder's signature. A tampered file is refused,
and so is a record that would build more than ``max_data_mb`` MB of data (default 1024). metrics.csv
and metrics.json are written into this evaluation's run directory. A ``checkpoint=`` path may hold
``=`` and ``,`` (as sweep job folders do).

A model with a likelihood of your own needs its class registered in this process: name the
modules that register it with ``imports``, and they are imported before the checkpoint is read
(from the command line only, never from the run folder)::

    eaip-evaluate checkpoint=outputs/runs/<date>/model.pt imports=[my_pkg.lik]
"""

from __future__ import annotations

import importlib
import json
import math
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

import eaip_torch as ep
from eaip_torch.experiment import OBSERVE_MODES, write_metrics
from eaip_torch.runner import (
    ConfigError,
    check_eval,
    data_from_record,
    drop_unused_run_dir,
    evaluate_run,
    fail,
    run_meta,
    seed_everything,
)

_CHECKPOINT: list[str] = []  # a checkpoint= argument taken out of argv before Hydra parses it


def read_record(path: Path) -> dict:
    """The parts of a run's ``config_resolved.json`` an evaluation uses, checked."""
    if not path.is_file():
        fail(f"{path} does not exist; the checkpoint's run folder must hold it")
    try:
        rec = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        fail(f"{path} is not valid JSON ({err})")
    if not isinstance(rec, dict):
        fail(f"{path} must hold a JSON object, got {type(rec).__name__}")
    seed = rec.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int):
        fail(f"{path}: seed must be an int, got {seed!r}")
    data = rec.get("data")
    if not isinstance(data, dict):
        fail(f"{path}: data must be a mapping, got {type(data).__name__}")
    observe = data.get("observe", "custom")
    if observe not in (*OBSERVE_MODES, "custom"):
        fail(f"{path}: data.observe must be one of {OBSERVE_MODES}, got {observe!r}")
    noise = data.get("noise_std", 0.0)
    if isinstance(noise, bool) or not isinstance(noise, int | float) or not math.isfinite(noise):
        fail(f"{path}: data.noise_std must be a finite number, got {noise!r}")
    trainer = (rec.get("trainer") or {}).get("name", "closed_form")
    if trainer not in ("closed_form", "lightning"):
        fail(f"{path}: trainer.name must be closed_form or lightning, got {trainer!r}")
    return {"seed": seed, "data": data, "observe": observe, "noise": noise, "trainer": trainer}


def import_user_modules(names) -> list[str]:
    """Import the modules ``imports`` names (each registers a likelihood class, see
    [`register_likelihood`][eaip_torch.environment.register_likelihood]): a config error naming the
    entry otherwise."""
    if names is None:
        return []
    if isinstance(names, str) or not hasattr(names, "__iter__"):
        fail(f"imports must be a list of module names, e.g. imports=[my_pkg.lik], got {names!r}")
    names = list(names)
    for i, name in enumerate(names):
        if not isinstance(name, str) or not all(p.isidentifier() for p in name.split(".")):
            fail(f"imports[{i}] must be a dotted module name such as my_pkg.lik, got {name!r}")
        try:
            importlib.import_module(name)
        except ImportError as err:
            fail(
                f"imports[{i}]: cannot import {name!r} ({type(err).__name__}: {err}); "
                "is its folder on PYTHONPATH?"
            )
    return names


def check_max_mb(value) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not ok or not math.isfinite(value) or value <= 0:
        fail(f"max_data_mb must be a number of MB > 0, got {value!r}")
    return float(value)


@hydra.main(version_base="1.3", config_path="../conf", config_name="evaluate")
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    try:
        evaluate_checkpoint(cfg)
    except (Exception, ConfigError):
        # a refused file or value: no run folder with Hydra's files only is left behind
        drop_unused_run_dir(Path(hc.runtime.output_dir), hc.job.name)
        raise


def evaluate_checkpoint(cfg: DictConfig) -> None:
    """The evaluation ``eaip-evaluate`` runs with its composed config ``cfg``."""
    given = _CHECKPOINT[-1] if _CHECKPOINT else cfg.get("checkpoint")
    if not given:
        fail("give checkpoint=<run dir>/model.pt")
    ckpt = Path(given)
    if ckpt.is_dir():
        fail(
            f"checkpoint {ckpt} is a folder; give the model.pt in it: "
            f"checkpoint={ckpt / 'model.pt'}"
        )
    if not ckpt.is_file():
        fail(f"checkpoint {ckpt} does not exist")
    max_mb = check_max_mb(cfg.get("max_data_mb"))
    import_user_modules(cfg.get("imports"))
    record_path = ckpt.parent / "config_resolved.json"
    rec = read_record(record_path)
    check_eval(cfg.eval)
    seed_everything(rec["seed"])
    try:
        model = ep.InteractionPrimitive.load(ckpt)
        data = data_from_record(rec["data"], str(record_path), max_mb)
    except (TypeError, ValueError, OSError) as err:  # (OSError: a data file that is gone)
        hint = ""
        if isinstance(err, FileNotFoundError):
            hint = (
                "; the run recorded its data path as given, relative to the folder it ran in: "
                "run eaip-evaluate from there, or record an absolute data.path"
            )
        if "is not registered" in str(err):
            hint = "; with eaip-evaluate, name the module that registers it: imports=[my_pkg.lik]"
        fail(f"{type(err).__name__}: {err}{hint}")
    check_eval(cfg.eval, data)
    # only checked plain values from the record: nothing foreign is resolved or interpolated
    run_cfg = OmegaConf.create(
        {
            "seed": rec["seed"],
            "data": {"observe": rec["observe"], "noise_std": float(rec["noise"])},
            "trainer": {"name": rec["trainer"]},
            "eval": OmegaConf.to_container(cfg.eval, resolve=True),
        }
    )
    rows = evaluate_run(model, data, run_cfg)
    out = Path(HydraConfig.get().runtime.output_dir)
    meta = run_meta(run_cfg, model, data, float("nan"))
    meta["checkpoint"] = str(ckpt)
    write_metrics(rows, out, meta)
    for r in rows:
        print(
            f"{r['split']:5s} observed={r['observed']:4d} DTW={r['dtw_mean']:8.1f} "
            f"coverage95={r['coverage95']:.2f}"
        )
    print(f"wrote {out}")


def take_checkpoint(argv: list[str]) -> list[str]:
    """Take ``checkpoint=PATH`` out of ``argv``: Hydra's override grammar would read the ``=``
    and ``,`` of a sweep job's folder name as syntax (a sweep, or a parse error). Each call
    starts afresh: a path an earlier call in this process took is forgotten."""
    _CHECKPOINT.clear()
    rest = []
    for arg in argv:
        if arg.startswith("checkpoint="):
            _CHECKPOINT.append(arg.split("=", 1)[1])
        else:
            rest.append(arg)
    return rest


if __name__ == "__main__":
    sys.argv = take_checkpoint(sys.argv)
    main()
