"""What the thin Hydra scripts share: building, fitting, evaluating, writing a run.

This is the only module of the package that imports Hydra; ``import eaip_torch`` does not load
it, so a robot controller that imports the models gets no Hydra in its process.
"""

from __future__ import annotations

import json
import math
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
from omegaconf.errors import OmegaConfBaseException
from tqdm import tqdm

import eaip_torch as ep
from eaip_torch.experiment import (
    ViaPoint,
    evaluate,
    evaluate_via,
    fit_model,
    write_atomic,
    write_metrics,
)

# a sweep job's folder is named by its number and its overrides (hydra.sweep.subdir): a "/" in
# an override (a data.path) would nest folders, and a long list of overrides would pass the
# 255 bytes a file name may have (240 leave room for the job number before it)
JOB_DIRNAME_MAX = 240


def job_dirname(overrides: str) -> str:
    """The folder-name part of a sweep job's overrides (``hydra.job.override_dirname``): the
    separators of paths replaced by "_", and, past `JOB_DIRNAME_MAX` characters, the start of
    it and a hash of the whole (the job's .hydra/overrides.yaml holds them all)."""
    import hashlib

    name = str(overrides).replace("/", "_").replace("\\", "_")
    if len(name.encode()) > JOB_DIRNAME_MAX:  # (bytes: a file name's limit is in bytes)
        digest = hashlib.sha256(name.encode()).hexdigest()[:12]
        head = name.encode()[: JOB_DIRNAME_MAX - 13].decode(errors="ignore")
        name = f"{head}_{digest}"
    return name


if not OmegaConf.has_resolver("eaip_job_dirname"):
    OmegaConf.register_new_resolver("eaip_job_dirname", job_dirname)


class ConfigError(SystemExit):
    """A bad config value: the run stops before any work, with exit status 2 (a single run)
    or with the message in the job's error.txt (a multirun job)."""

    def __init__(self, message: str) -> None:
        super().__init__(2)
        self.message = message


def fail(msg: str):
    print(f"config error: {msg}", file=sys.stderr)
    raise ConfigError(msg)


# numpy's legacy seed, Lightning's seed_everything and the data builders take 0 ... 2**32 - 1
SEED_MAX = 2**32 - 1


def check_seed(cfg) -> int:
    seed = cfg.get("seed")
    if isinstance(seed, bool) or not isinstance(seed, int):
        fail(f"seed must be an int, got {type(seed).__name__} {seed!r}")
    if not 0 <= seed <= SEED_MAX:
        fail(f"seed must be an int in 0 ... {SEED_MAX}, got {seed}")
    return seed


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 - third-party code may use the global RNG
    torch.manual_seed(seed)


def build(cfg: DictConfig):
    """Model first: a bad model value fails before any data is generated. A bad value is a
    config error that names its group (model or data) and the argument."""
    observe = cfg.data.get("observe")
    observed = None
    if cfg.data.get("_target_", "").endswith("toy_experiment_data"):
        if observe not in ep.experiment.OBSERVE_MODES:
            fail(f"data.observe must be one of {ep.experiment.OBSERVE_MODES}, got {observe!r}")
        observed = [0, 1] if observe == "full" else [0]
    model_probe = _instantiate(cfg.model, "model", observed_dofs=observed or [0])
    del model_probe
    data = _instantiate(cfg.data, "data")
    model = _instantiate(cfg.model, "model", observed_dofs=data.observed_dofs)
    if model.uses_env and data.train.env.shape[-1] == 0:
        fail(
            f"model: an EaIP needs environment parameters and data={data.name} has none; "
            "use model=ip"
        )
    return model, data


def _instantiate(node, group: str, **kwargs):
    try:
        return instantiate(node, **kwargs)
    except InstantiationException as err:
        cause = err.__cause__ or err
        fail(f"{group}: {type(cause).__name__}: {cause}")
    except OmegaConfBaseException as err:  # a ??? left unset, an interpolation to nothing
        fail(f"{group}: {type(err).__name__}: {str(err).splitlines()[0]}")


# --- rebuilding a run's data from a file someone sent --------------------------------------------
# A run folder's config_resolved.json is foreign input: instantiating its ``data._target_``
# would call whatever it names (eaip_torch.atomic.write_atomic with a path into site-packages
# writes a .pth file that runs at the next Python start). The data are rebuilt instead by one
# of the package's own builders, named below, with arguments checked against its signature.
DATA_SOURCES = {
    "eaip_torch.experiment.toy_experiment_data": ("eaip_torch.experiment", "toy_experiment_data"),
    "eaip_torch.experiment.npz_experiment_data": ("eaip_torch.experiment", "npz_experiment_data"),
    "eaip_torch.data.baxter.baxter_experiment_data": (
        "eaip_torch.data.baxter",
        "baxter_experiment_data",
    ),
    "eaip_torch.data.toy_nonlinear.toy_nonlinear_experiment_data": (
        "eaip_torch.data.toy_nonlinear",
        "toy_nonlinear_experiment_data",
    ),
    "eaip_torch.data.lasa.lasa_experiment_data": ("eaip_torch.data.lasa", "lasa_experiment_data"),
}


def _plain(value, where: str) -> None:
    """JSON scalars, lists and mappings only, and no ``_target_`` at any depth."""
    if value is None or isinstance(value, bool | int | float | str):
        return
    if isinstance(value, list):
        for i, v in enumerate(value):
            _plain(v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str) or k.startswith("_"):
                raise ValueError(f"{where} has the key {k!r}; no key may name code or a hook")
            _plain(v, f"{where}.{k}")
        return
    raise ValueError(f"{where} must hold plain JSON values, got {type(value).__name__}")


# What a recorded data config may build: a run folder from someone else could ask for any
# number of demonstrations (data.n_train_per_object = 10**7 made eaip-evaluate allocate GBs).
MAX_DATA_MB = 1024


def _count(v) -> int:
    """A size argument as the builder will take it; anything else counts 0 (the builder then
    refuses it by name)."""
    return int(v) if isinstance(v, int) and not isinstance(v, bool) and v > 0 else 0


def _n_items(v, default) -> int:
    return len(v) if isinstance(v, dict | list) else len(default)


def _data_size(target: str, kwargs: dict) -> tuple[int, int, int, list[tuple[str, int]], str]:
    """An upper bound on what ``target(**kwargs)`` builds: (demonstrations, frames of the
    longest, DoFs, [(size argument, the demonstrations it asks for)], the argument that sets
    the frames). It counts each demonstration at the longest raw length the builder draws."""
    import inspect

    module, name = DATA_SOURCES[target]
    builder = getattr(__import__(module, fromlist=[name]), name)
    args = {
        k: p.default
        for k, p in inspect.signature(builder).parameters.items()
        if p.default is not inspect.Parameter.empty
    }
    args.update(kwargs)
    length = _count(args.get("length"))
    if name == "npz_experiment_data":
        return 0, 0, 0, [], "path"  # bounded by the file itself
    if name == "lasa_experiment_data":
        shapes = args.get("shapes")
        n = 7 * (len(shapes) if isinstance(shapes, list | tuple) else 1)
        # 1000 samples per LASA demonstration, or rate_hz (<= 1000 Hz) over <= 5 s
        return n, max(length, 5000), 2, [("shapes", n)], "length"
    frames_key = "length"
    if name == "toy_nonlinear_experiment_data":
        from .data.toy_nonlinear import OUTSIDE_OBJECTS, TRAIN_HEIGHTS, TRAIN_WIDTHS

        objects = _n_items(args.get("heights"), TRAIN_HEIGHTS) * _n_items(
            args.get("widths"), TRAIN_WIDTHS
        )
        novel, dofs, raw = _n_items(args.get("novel"), OUTSIDE_OBJECTS), 2, 1.25 * length
    elif name == "baxter_experiment_data":
        from .data.baxter import FRAME_RATE, NOVEL_OBJECTS, TRAIN_OBJECTS

        objects = _n_items(args.get("objects"), TRAIN_OBJECTS)
        novel, dofs = _n_items(args.get("novel"), NOVEL_OBJECTS), 13
        span = args.get("duration")
        seconds = [float(v) for v in span if _is_real(v)] if isinstance(span, list | tuple) else []
        raw = max(seconds, default=0.0) * FRAME_RATE
        frames_key = "duration" if raw > length else "length"
    else:  # toy_experiment_data: raw lengths drawn up to 1.25 length
        from .data.toy import NOVEL_OBJECTS, TRAIN_OBJECTS

        objects = _n_items(args.get("objects"), TRAIN_OBJECTS)
        novel, dofs, raw = _n_items(args.get("novel"), NOVEL_OBJECTS), 2, 1.25 * length
    asks = [
        (k, _count(v) * (novel if "novel" in k else objects))
        for k, v in args.items()
        if k.startswith("n_") and k.endswith("per_object")
    ]
    return sum(n for _, n in asks), max(length, math.ceil(raw)), dofs, asks, frames_key


def _is_real(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def check_data_size(spec: dict, where: str, max_mb: float = MAX_DATA_MB) -> None:
    """Refuse, before building anything, a recorded data config that would build more than
    ``max_mb`` MB: a ValueError naming the argument that asks for it and the cap."""
    target = spec.get("_target_")
    if target not in DATA_SOURCES:
        return
    kwargs = {k: v for k, v in spec.items() if k != "_target_"}
    n, frames, dofs, asks, frames_key = _data_size(target, kwargs)
    # float64; the time-scaled and the raw version of each demonstration, and as much again
    # for the clean (noise-free) copies that noisy data keep to score against
    mb = n * frames * dofs * 8 * 4 / 2**20
    if mb <= max_mb:
        return
    # name what grew the most over the builder's defaults: a count, or the frames
    n0, frames0, _, asks0, _ = _data_size(target, {})
    key = frames_key
    if asks and n / max(n0, 1) >= frames / max(frames0, 1):
        key = max(asks, key=lambda a: a[1] / max(dict(asks0).get(a[0], 0), 1))[0]
    value = kwargs.get(key, "its default")
    raise ValueError(
        f"{where}: data.{key} = {value} would build about {mb:,.{0 if mb >= 10 else 2}f} MB "
        "of demonstrations "
        f"({n:,} of up to {frames:,} frames), above the cap of {max_mb:g} MB for data rebuilt "
        "from a run's record; if you trust this run folder, raise the cap with max_data_mb=<MB>"
    )


def data_from_record(spec, where: str, max_mb: float = MAX_DATA_MB):
    """The ExperimentData a run's recorded ``data`` config describes, rebuilt only by a builder
    of `DATA_SOURCES` with the arguments its signature names, and only if it takes at most
    ``max_mb`` MB (`check_data_size`). Anything else (another target, an unknown argument,
    a nested ``_target_``, too large a size) is a ValueError naming ``where``."""
    import importlib
    import inspect

    if not isinstance(spec, dict):
        raise ValueError(f"{where}: 'data' must be a mapping, got {type(spec).__name__}")
    target = spec.get("_target_")
    if target not in DATA_SOURCES:
        raise ValueError(
            f"{where}: data._target_ {target!r} is not one of the known data sources "
            f"{sorted(DATA_SOURCES)}; a recorded config never names code to run"
        )
    kwargs = {k: v for k, v in spec.items() if k != "_target_"}
    _plain(kwargs, f"{where}: data")
    module, name = DATA_SOURCES[target]
    builder = getattr(importlib.import_module(module), name)
    known = set(inspect.signature(builder).parameters)
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise ValueError(
            f"{where}: data has argument(s) {unknown} that {target} does not take "
            f"(it takes {sorted(known)})"
        )
    check_data_size(spec, where, max_mb)
    return builder(**kwargs)


MIN_OBSERVED = 3  # frames: fewer give no velocity for the phase and are refused by predict


def check_eval(ev, data=None) -> tuple[list[int], int]:
    """``eval.observed_lengths`` and ``eval.main_length`` as ints, checked before any work:
    each >= 3 frames and, given ``data``, no longer than the shortest demonstration of every
    split that is evaluated at it (a longer one would have no rows and a NaN score)."""
    lengths = ev.get("observed_lengths")
    if isinstance(lengths, str) or not hasattr(lengths, "__iter__"):
        fail(f"eval.observed_lengths must be a list of frame counts, got {lengths!r}")
    lengths = list(lengths)
    if not lengths:
        fail("eval.observed_lengths must name at least one observed length, got []")
    main = ev.get("main_length")
    for name, v in [
        *((f"eval.observed_lengths[{i}]", v) for i, v in enumerate(lengths)),
        ("eval.main_length", main),
    ]:
        if isinstance(v, bool) or not isinstance(v, int):
            fail(f"{name} must be an int number of frames, got {type(v).__name__} {v!r}")
        if v < MIN_OBSERVED:
            fail(f"{name} must be >= {MIN_OBSERVED} frames, got {v}")
    if data is not None:
        for split in ("test", "novel", "val"):
            part = getattr(data, split, None)
            if part is None:
                continue
            shortest = int(part.lengths.min())
            asked = [*lengths, main] if split == "test" else [main]
            too_long = sorted({n for n in asked if n > shortest})
            if too_long:
                fail(
                    f"eval lengths {too_long} exceed the shortest {split} demonstration "
                    f"({shortest} frames); choose eval.observed_lengths and eval.main_length "
                    f"<= {shortest}"
                )
    return [int(n) for n in lengths], int(main)


def check_via_points(ev, data, model) -> list[ViaPoint]:
    """``eval.via_points`` (absent or [] for none) as `ViaPoint` s, checked before any
    work: each a mapping with ``step`` (an int in 1 ... T-1, or negative from the end),
    optional ``dofs`` (indices; by default every DoF that is not observed), ``values`` (one
    number per DoF, or ``truth``: each evaluated movement's own value there) and optional
    ``noise_var`` (> 0, relative to each DoF's variance)."""
    spec = ev.get("via_points")
    if spec is None:
        return []
    if isinstance(spec, str) or not hasattr(spec, "__iter__") or hasattr(spec, "keys"):
        fail(f"eval.via_points must be a list of via-points, got {spec!r}")
    t, n_dofs = data.length, len(data.dof_names)
    observed = set(data.observed_dofs)
    out = []
    for i, entry in enumerate(spec):
        where = f"eval.via_points[{i}]"
        if not hasattr(entry, "keys"):
            fail(
                f"{where} must be a mapping with step, values (and dofs, noise_var), got {entry!r}"
            )
        unknown = sorted(set(entry.keys()) - {"step", "dofs", "values", "noise_var"})
        if unknown:
            fail(f"{where} has unknown key(s) {unknown}; it takes step, dofs, values, noise_var")
        step = entry.get("step")
        if isinstance(step, bool) or not isinstance(step, int) or not -t <= step < t:
            fail(f"{where}.step must be an int in -{t} ... {t - 1}, got {step!r}")
        step = step + t if step < 0 else step
        if step == 0:
            fail(f"{where}.step is 0, the start state, which a prediction fixes; use 1 ... {t - 1}")
        dofs = entry.get("dofs")
        if dofs is None:
            dofs = [d for d in range(n_dofs) if d not in observed]
            if not dofs:
                fail(f"{where}.dofs: every DoF is observed (data.observe=full?); name the DoFs")
        if isinstance(dofs, int) and not isinstance(dofs, bool):
            dofs = [dofs]
        if isinstance(dofs, str) or not hasattr(dofs, "__iter__"):
            fail(f"{where}.dofs must be a list of DoF indices, got {dofs!r}")
        dofs = list(dofs)
        bad = [
            d for d in dofs if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d < n_dofs
        ]
        if bad or not dofs or len(set(dofs)) != len(dofs):
            fail(
                f"{where}.dofs must be unique DoF indices in 0 ... {n_dofs - 1} "
                f"({', '.join(data.dof_names)}), got {dofs!r}"
            )
        values = entry.get("values")
        if values == "truth":
            values = None
        else:
            if isinstance(values, int | float) and not isinstance(values, bool):
                values = [values]
            ok = (
                values is not None
                and not isinstance(values, str)
                and hasattr(values, "__iter__")
                and all(
                    isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                    for v in values
                )
            )
            if not ok or len(list(values)) != len(dofs):
                fail(
                    f"{where}.values must be 'truth' or {len(dofs)} finite number(s), one per "
                    f"DoF of dofs {dofs}, got {values!r}"
                )
            values = tuple(float(v) for v in values)
        noise = entry.get("noise_var", 1e-6)
        if isinstance(noise, bool) or not isinstance(noise, int | float) or not noise > 0:
            fail(f"{where}.noise_var must be a number > 0, got {noise!r}")
        out.append(ViaPoint(step, tuple(int(d) for d in dofs), values, float(noise)))
    return out


def run_job(cfg: DictConfig) -> float:
    """`run_training`, except that in a multirun a failing job (a config error or any
    other exception) records its error in ``error.txt`` of its own directory and returns NaN,
    so the other jobs still run, with the basic and the joblib launcher alike, and
    ``eaip-report`` lists it as failed. A single run re-raises (a config error exits 2)."""
    hc = HydraConfig.get()
    out = Path(hc.runtime.output_dir)
    if hc.mode == RunMode.MULTIRUN:  # a job run again into its folder: no earlier failure stays
        (out / "error.txt").unlink(missing_ok=True)
    try:
        return run_training(cfg)
    except Exception as err:
        if hc.mode != RunMode.MULTIRUN:
            drop_unused_run_dir(out, hc.job.name)
            raise
        text = traceback.format_exc()
        _record_failure(hc, text, f"{type(err).__name__}: {err}")
    except ConfigError as err:
        if hc.mode != RunMode.MULTIRUN:
            drop_unused_run_dir(out, hc.job.name)
            raise
        _record_failure(hc, f"config error: {err.message}\n", f"config error: {err.message}")
    return float("nan")


_HYDRA_FILES = {"config.yaml", "hydra.yaml", "overrides.yaml"}


def drop_unused_run_dir(out: Path, job_name: str) -> None:
    """Remove the folder of a single run that failed before writing anything: one that holds
    what Hydra writes at a run's start (``.hydra/`` with its three files, ``<job>.log``) and
    nothing else. A folder with anything else in it (an earlier run's outputs, a folder of the
    user's) is left as it is, and so is the folder the command runs in."""
    try:
        if not out.is_dir() or out.resolve() == Path.cwd().resolve():
            return
        log = out / f"{job_name}.log"
        entries = {p.name for p in out.iterdir()}
        hydra_dir = out / ".hydra"
        if not entries <= {".hydra", log.name}:
            return
        if hydra_dir.is_dir() and not {p.name for p in hydra_dir.iterdir()} <= _HYDRA_FILES:
            return
        for f in _HYDRA_FILES:
            (hydra_dir / f).unlink(missing_ok=True)
        if hydra_dir.is_dir():
            hydra_dir.rmdir()
        log.unlink(missing_ok=True)
        out.rmdir()
    except OSError:  # a file held open (Windows) or a race with another process: keep it
        pass


def _record_failure(hc, text: str, summary: str) -> None:
    out = Path(hc.runtime.output_dir)
    write_atomic(out / "error.txt", text)
    print(f"job {hc.job.num} failed ({summary}); see {out / 'error.txt'}", file=sys.stderr)


def check_scored(ev) -> None:
    """What a training run needs of ``eval`` beyond `check_eval`: its score is the test
    split's DTW at ``main_length``, which must be one of the lengths evaluated; ``figures``
    a bool."""
    lengths, main = list(ev.get("observed_lengths")), ev.get("main_length")
    if main not in lengths:
        fail(
            f"eval.main_length={main} must be one of eval.observed_lengths {lengths} (the run's "
            "score is the test split's DTW at it)"
        )
    figures = ev.get("figures", True)
    if not isinstance(figures, bool):
        fail(f"eval.figures must be true or false, got {type(figures).__name__} {figures!r}")


def run_training(cfg: DictConfig) -> float:
    out = Path(HydraConfig.get().runtime.output_dir)
    check_eval(cfg.eval)
    check_scored(cfg.eval)
    seed_everything(check_seed(cfg))
    model, data = build(cfg)
    check_eval(cfg.eval, data)
    check_via_points(cfg.eval, data, model)
    t0 = time.perf_counter()
    training = None
    if cfg.get("trainer") is not None:  # trainer=lightning; the default closed form has none
        model, training = learn_hyperparameters(model, data, cfg, out)
    else:
        fit_model(model, data)
    fit_s = time.perf_counter() - t0
    if training is not None and training.get("global_rank", 0) != 0:
        return float("nan")  # under DDP only rank 0 writes the run's outputs
    resolved = OmegaConf.to_container(cfg, resolve=True)
    model.save(out / "model.pt")
    write_atomic(out / "config_resolved.json", json.dumps(resolved, indent=2))
    rows = evaluate_run(model, data, cfg)
    main = [r for r in rows if r["split"] == "test" and r["observed"] == cfg.eval.main_length]
    score = main[0]["dtw_mean"] if main else float("nan")
    if not math.isfinite(score):  # never a run that exits 0 (or writes metrics) with DTW = nan
        raise ValueError(f"DTW@{cfg.eval.main_length} on the test split is {score}, not finite")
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
    print(
        f"{meta['model']} ({meta['obs_space']}, observe={meta['observe']}, "
        f"noise={meta['noise_std']}): DTW@{cfg.eval.main_length} = {score:.1f}; wrote {out}"
    )
    return score


def check_learner(learner: dict, trainer) -> None:
    """``learner`` and ``trainer.max_epochs`` (trainer=lightning), checked before the Trainer
    is built: a value Lightning or the learner would refuse mid-way (a negative learning rate
    deep in the optimiser, ``max_epochs=abc`` as a bare AssertionError) is a config error."""
    from eaip_torch.training import LEARNABLE, OBJECTIVES

    learn = learner.get("learn", [])
    if isinstance(learn, str) or not all(k in LEARNABLE for k in learn):
        fail(f"learner.learn must be a list of {list(LEARNABLE)}, got {learn!r}")
    objective = learner.get("objective", "nll")
    if objective not in OBJECTIVES:
        fail(f"learner.objective must be one of {list(OBJECTIVES)}, got {objective!r}")
    lr = learner.get("lr", 0.05)
    if (
        isinstance(lr, bool)
        or not isinstance(lr, int | float)
        or not (math.isfinite(lr) and lr > 0)
    ):
        fail(f"learner.lr must be a finite learning rate > 0, got {lr!r}")
    for key in ("steps_per_epoch", "batch_size", "min_observed", "max_observed"):
        v = learner.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
            fail(f"learner.{key} must be an int >= 1, got {v!r}")
    epochs = None if trainer is None else trainer.get("max_epochs")
    if epochs is not None and (
        isinstance(epochs, bool) or not isinstance(epochs, int) or epochs < -1
    ):
        fail(f"trainer.max_epochs must be an int >= 0 (or -1: no limit), got {epochs!r}")


def learn_hyperparameters(model, data, cfg, out: Path):
    from eaip_torch.training import data_digest, fit_hyperparameters

    t = OmegaConf.to_container(cfg.learner, resolve=True)
    check_learner(t, cfg.get("trainer"))
    if t.get("objective") == "pose":
        t["pose_loss"] = data.extras.get("pose_loss")
        if t["pose_loss"] is None:
            fail("learner.objective=pose needs a data set with a pose loss (data=baxter)")
    # what a resumed run must share with the one it resumes (see training.check_resume)
    run_config = {
        "model": OmegaConf.to_container(cfg.model, resolve=True),
        # the data's config and its content: a file at the same path may hold other demos
        "data": {
            **OmegaConf.to_container(cfg.data, resolve=True),
            "sha256": data_digest(data),
        },
        "trainer": OmegaConf.to_container(cfg.trainer, resolve=True),
        "learner": OmegaConf.to_container(cfg.learner, resolve=True),
        "seed": int(cfg.seed),
    }
    try:  # the lightning-hydra-template way: Trainer, loggers and callbacks from _target_
        trainer = instantiate(cfg.trainer, _partial_=True)
        loggers = [instantiate(c) for c in (cfg.get("logger") or {}).values() if c]
        callbacks = [instantiate(c) for c in (cfg.get("callbacks") or {}).values() if c]
    except InstantiationException as err:
        cause = err.__cause__ or err
        fail(f"{type(cause).__name__}: {cause}")
    try:
        model, summary = fit_hyperparameters(
            model,
            data,
            out,
            seed=int(cfg.seed),
            run_config=run_config,
            trainer=trainer,
            logger=loggers,
            callbacks=callbacks,
            **t,
        )
    except ValueError as err:
        if str(err).startswith("learner.resume"):
            fail(str(err))
        raise
    if summary.get("global_rank", 0) != 0:
        return model, summary
    learned = ", ".join(f"{k}={v:.3g}" for k, v in summary["learned"].items())
    print(f"learned {learned} (val {summary['objective']} {summary['val_loss']:.4f})")
    return model, summary


def run_meta(cfg, model, data, fit_s: float) -> dict:
    return {
        "model": ("mixture" if type(model).__name__ == "MixtureIP" else "")
        or ("eaip" if model.uses_env else "ip"),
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
        **noise_meta(model),
    }


def noise_meta(model) -> dict:
    """The noise levels the run used and, where "auto" chose them, the held-out objective's
    curves (``model.noise_selection``, see [`eaip_torch.noise`][eaip_torch.noise])."""
    summary = model.summary()
    out = {"noise_var": summary["noise_var"], "noise_var_spec": summary["noise_var_spec"]}
    out["cov_reg"], out["cov_reg_spec"] = summary["cov_reg"], summary["cov_reg_spec"]
    chosen = (summary["noise_selection"] or {}).get("chosen", ())
    out["frame_correlation"] = summary["frame_correlation"]
    out["frame_correlation_spec"] = "auto" if "frame_correlation" in chosen else "fixed"
    if model.uses_env:
        out["env_noise_var"] = summary["env_noise_var"]
        out["env_noise_var_spec"] = summary["env_noise_var_spec"]
    out["noise_selection"] = summary["noise_selection"]
    return out


def evaluate_run(model, data, cfg) -> list[dict]:
    lengths = list(cfg.eval.observed_lengths)
    rows = []
    for n in tqdm(lengths, desc="evaluate", leave=False, disable=not sys.stderr.isatty()):
        rows += evaluate(model, data, [n])
    if data.novel is not None:
        rows += evaluate(model, data, [cfg.eval.main_length], split="novel")
    if data.val is not None:
        rows += evaluate(model, data, [cfg.eval.main_length], split="val")
    vias = check_via_points(cfg.eval, data, model)
    rows += evaluate_via(model, data, vias, cfg.eval.main_length)
    return rows


def write_figures(model, data, cfg, out: Path) -> None:
    from eaip_torch import plotting

    vias = check_via_points(cfg.eval, data, model)
    if vias:
        plotting.via_points_plot(model, data, out / "via_points.png", cfg.eval.main_length, vias)
    if type(model).__name__ == "MixtureIP":
        from eaip_torch.plotting import plot_responsibilities

        frames, env, titles = _first_test_frames(model, data, cfg)
        plot_responsibilities(model, frames, out / "responsibilities.png", env, titles)
    if data.name != "toy":
        return
    plotting.fig2_data(data, out / "fig2_data.png")
    plotting.predictions_plot(model, data, out / "predictions.png", cfg.eval.main_length)
    if model.uses_env and tuple(model.observed_dofs) == (0,):
        plotting.fig3_generalisation(
            model, data, out / "fig3_generalisation.png", cfg.eval.main_length, seed=int(cfg.seed)
        )


def _first_test_frames(model, data, cfg, samples=(0, 5, 10)):
    """(frames, env, titles) of a few test movements' first ``eval.main_length`` frames."""
    n = cfg.eval.main_length
    obs, _ = data.test.observe(n, data.observed_dofs)
    picked = [s for s in samples if s < obs.shape[0]] or [0]
    env = data.test.env[picked] if model.uses_env else None
    titles = [f"test {s} ({data.test.labels[s]}), first {n} frames" for s in picked]
    return obs[picked], env, titles
