"""Learning an IP's hyperparameters with Lightning (imported only when asked for).

The closed-form fit of the paper (eq 8, eq 16) leaves sigma^2 (observation noise),
sigma_e^2 (environment noise) and the covariance regulariser to the user. Here they are
learned, in log space, by minimising an objective on held-out demonstrations:

* K folds over the S demonstrations (``folds="loo"`` = leave-one-out); for each fold a model
  is fitted in closed form on the other demonstrations (theta does not depend on the learned
  quantities, so this happens once);
* each training step draws (fold, held-out demonstration, observed length) triples, observes
  the held-out demonstration's first L raw frames (and its e*), conditions, and scores the
  predicted full trajectory of every DoF against the demonstration;
* objectives: ``nll`` (default) -- the predictive negative log-likelihood per point under the
  mean +- std band, in standardised units; ``mse``; ``pose`` -- a user-supplied differentiable
  function of the predicted and true trajectories in original units (for Baxter, the FK
  gripper-pose loss).

Conditioning is differentiable in the three quantities: the noise variances enter the
observation rows' noise, and the regulariser scales the diagonal columns of the prior factor
(a fold model fitted with cov_reg = c0 has those columns sqrt(c0 var); cov_reg = c multiplies
them by sqrt(c / c0), exactly). The phase t* is an argmax and is not differentiated.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence

import lightning as L
import torch
from torch.utils.data import DataLoader, Dataset

from . import engine, evidence, present
from ._grid import even_grid
from ._lightning import quiet_lightning
from .experiment import ExperimentData
from .primitives import InteractionPrimitive
from .strategy import PerCall

LEARNABLE = ("noise_var", "env_noise_var", "cov_reg")
OBJECTIVES = ("nll", "mse", "pose")


# one helper quiets Lightning for the whole package
_quiet_lightning = quiet_lightning


def _folds(s: int, folds: int | str, seed: int) -> list[list[int]]:
    if folds == "loo":
        return [[i] for i in range(s)]
    k = int(folds)
    if not 2 <= k <= s:
        raise ValueError(f"folds must be 'loo' or an int in [2, {s}], got {folds!r}")
    perm = torch.randperm(s, generator=torch.Generator().manual_seed(seed)).tolist()
    return [perm[i::k] for i in range(k)]


class HeldOutDataset(Dataset):
    """(fold, held-out demonstration, observed length) triples, fixed by the seed."""

    def __init__(self, folds, lengths, observed_grid, n_items, seed):
        g = torch.Generator().manual_seed(seed)
        pairs = [(f, j) for f, held in enumerate(folds) for j in held]
        shortest = int(lengths.min())
        grid = [n for n in observed_grid if n <= shortest] or [shortest]
        self.items = []
        for _ in range(n_items):
            f, j = pairs[int(torch.randint(len(pairs), (1,), generator=g))]
            n = grid[int(torch.randint(len(grid), (1,), generator=g))]
            self.items.append((f, j, n))

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


class HeldOutDataModule(L.LightningDataModule):
    """Serves held-out (fold, demo, observed length) triples of an
    [`ExperimentData`][eaip_torch.experiment.ExperimentData]:
    the toy study, the Baxter task or demonstrations read from NPZ files alike."""

    def __init__(
        self,
        data: ExperimentData,
        folds=5,
        min_observed=20,
        max_observed=200,
        steps_per_epoch=32,
        batch_size=8,
        val_items=32,
        seed=0,
        n_lengths=6,
    ):
        super().__init__()
        self.data = data
        self.fold_ids = _folds(int(data.train.demos.shape[0]), folds, seed)
        # observed lengths come from a small grid, so each (fold, length) phase is estimated
        # once, batched over the fold's held-out demonstrations
        grid = even_grid(min_observed, max_observed, n_lengths).round().long().unique()
        self.observed_grid = [int(n) for n in grid]
        self.kw = (steps_per_epoch, batch_size, val_items, seed)

    def _loader(self, n_items, seed, shuffle=False):
        _, bs, _, _ = self.kw
        ds = HeldOutDataset(
            self.fold_ids, self.data.train.lengths, self.observed_grid, n_items, seed
        )
        return DataLoader(ds, batch_size=bs, shuffle=False, collate_fn=list, num_workers=0)

    def train_dataloader(self):
        steps, bs, _, seed = self.kw
        # a new, seeded draw each epoch: resuming at epoch k sees exactly the same items
        epoch = self.trainer.current_epoch if self.trainer is not None else 0
        return self._loader(steps * bs, seed * 100003 + epoch)

    def val_dataloader(self):
        _, _, val_items, seed = self.kw
        return self._loader(val_items, seed + 7)


def start_values(model: InteractionPrimitive, data: ExperimentData) -> dict:
    """``model.config`` with every "auto" (a noise level or cov_reg) replaced by the value
    the closed-form search of [`eaip_torch.noise`][eaip_torch.noise] chooses on ``data.train``: the
    learner starts from those, and its fold models fit without searching again."""
    base = copy.deepcopy(model.config)
    spec = base.get("env_likelihood") or {}
    auto = (base["noise_var"], spec.get("noise_var"), base["cov_reg"], base["frame_correlation"])
    if "auto" not in auto:
        return base
    tr = data.train
    probe = type(model).from_config(copy.deepcopy(base))
    probe.fit(tr.demos, tr.env, lengths=tr.lengths)
    base["noise_var"] = float(probe.noise_var)
    base["frame_correlation"] = float(probe.frame_correlation)
    base["cov_reg"] = float(probe.cov_reg)
    if spec.get("noise_var") == "auto":
        base["env_likelihood"] = {**spec, "noise_var": probe.summary()["env_noise_var"]}
    return base


class HyperparameterLearner(L.LightningModule):
    """Learns log sigma^2, log sigma_e^2 and log cov_reg of a model by held-out prediction.

    Args:
        model: an unfitted [`InteractionPrimitive`][eaip_torch.primitives.InteractionPrimitive] /
            ``EnvironmentAdaptiveIP``; its constructor values are the initial values, a noise level
            "auto" starting at what the closed-form search chooses (`start_values`).
        data: the demonstrations (``data.train``: demos, env, lengths, raw).
        learn: which of ``noise_var``, ``env_noise_var``, ``cov_reg`` are learned.
        objective: ``nll`` | ``mse`` | ``pose``; ``pose_loss(pred, true)`` is required for
            ``pose`` (trajectories (B, T, N) in original units).
    """

    def __init__(
        self,
        model: InteractionPrimitive,
        data: ExperimentData,
        folds: Sequence[Sequence[int]],
        learn: Sequence[str] = ("noise_var", "env_noise_var"),
        objective: str = "nll",
        lr: float = 0.05,
        cov_reg_init: float = 1e-3,
        pose_loss: Callable | None = None,
    ) -> None:
        super().__init__()
        bad = [k for k in learn if k not in LEARNABLE]
        if bad:
            raise ValueError(f"learn must be a subset of {LEARNABLE}, got {list(learn)}")
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
        if objective == "pose" and pose_loss is None:
            raise ValueError("objective='pose' needs a pose_loss function")
        self.learn = (
            tuple(learn) if model.uses_env else tuple(k for k in learn if k != "env_noise_var")
        )
        self.objective, self.lr, self.pose_loss = objective, float(lr), pose_loss
        self.data = data
        base = start_values(model, data)
        self.base = base  # the config the fold models train at (every "auto" fixed)
        c0 = float(base["cov_reg"]) if base["cov_reg"] > 0 else cov_reg_init
        if "cov_reg" in self.learn:
            base["cov_reg"] = c0
        self.c0 = c0 if base["cov_reg"] > 0 else 0.0
        self.kind = type(model)
        self.fold_models: list[InteractionPrimitive] = []
        tr = data.train
        for held in folds:
            held_out = set(held)
            keep = [i for i in range(tr.demos.shape[0]) if i not in held_out]
            m = self.kind.from_config(copy.deepcopy(base))
            m.fit(tr.demos[keep], tr.env[keep], lengths=tr.lengths[keep])
            self.fold_models.append(m)
        self.folds = [list(f) for f in folds]
        self._phase: dict[tuple[int, int], dict[int, torch.Tensor]] = {}
        self.log_noise = torch.nn.Parameter(
            torch.tensor(math.log(base["noise_var"]), dtype=torch.float64)
        )
        env_init = 0.0
        if model.uses_env:
            env_init = float(self.fold_models[0].env_likelihood.noise_var.mean().log())
        self.log_env_noise = torch.nn.Parameter(torch.tensor(env_init, dtype=torch.float64))
        self.log_cov_reg = torch.nn.Parameter(
            torch.tensor(math.log(max(self.c0, 1e-12)), dtype=torch.float64)
        )
        for name, p in (
            ("noise_var", self.log_noise),
            ("env_noise_var", self.log_env_noise),
            ("cov_reg", self.log_cov_reg),
        ):
            p.requires_grad_(name in self.learn)

    # --- the learned values ------------------------------------------------------------------
    def values(self) -> dict[str, float]:
        out = {"noise_var": float(self.log_noise.detach().exp())}
        if self.kind.uses_env:
            out["env_noise_var"] = float(self.log_env_noise.detach().exp())
        if self.c0 > 0:
            out["cov_reg"] = float(self.log_cov_reg.detach().exp())
        return out

    def _fold_prior(self, fold: int):
        """The fold model's fitted state with the current hyperparameters: the noise
        variances and the regularised columns carry gradients, and nothing is kept between
        calls (a `PerCall` strategy). Every number a prediction of
        the final model would form comes from this state through the same functions."""
        m = self.fold_models[fold]
        changes = {"noise_var": self.log_noise.exp(), "strategy": PerCall()}
        if m.uses_env and "env_noise_var" in self.learn:
            changes["env_noise_override"] = self.log_env_noise.exp()
        if self.c0 > 0:
            changes["reg_scale"] = (self.log_cov_reg.exp() / self.c0).sqrt()
        return m.prior.replace(**changes)

    def held_out_prediction(self, fold: int, j: int, n_obs: int, prior=None):
        """(mean (1, T, N) in original units, chol (1, r, r), prior, the continuation from the
        present (`eaip_torch.present`) or None) of held-out demonstration j
        of ``fold`` observed for ``n_obs`` raw frames, by the public prediction path: the
        frames' and e*'s evidence terms through `conditioned` (which
        relinearises a nonlinear likelihood ``env_iterations`` times, as ``predict`` does),
        with t* fixed at what ``predict`` chooses under the initial values. With the current
        values it is ``predict`` of the model those values make (a test holds it so)."""
        prior = self._fold_prior(fold) if prior is None else prior
        tr = self.data.train
        od = list(prior.observed_dofs)
        obs, _ = _observe_one(tr, j, n_obs, od)
        z_obs = ((obs - prior.obs_loc) / prior.obs_scale).unsqueeze(0)
        t_star = self._fold_phase(fold, n_obs)[j].reshape(1)
        ez = prior.check_env(tr.env[j], 1) if prior.uses_env else None
        z_mean, chol = engine.conditioned(prior, evidence.frames(prior, z_obs, t_star), ez)
        mean = prior.mean_default_start(z_mean, z_obs[:, 0])
        now = present.observed_present(prior, z_obs, t_star.long()) if prior.from_present else None
        return present.apply_mean(prior, now, mean, z_mean), chol, prior, now

    def _held_out_loss(self, fold: int, j: int, n_obs: int, prior=None) -> torch.Tensor:
        """The objective of held-out demonstration j of ``fold`` observed for ``n_obs`` frames,
        on
        [`held_out_prediction`][eaip_torch.training.HyperparameterLearner.held_out_prediction]."""
        mean, chol, prior, now = self.held_out_prediction(fold, j, n_obs, prior)
        tr = self.data.train
        if self.objective == "pose":
            return self.pose_loss(mean, tr.demos[j].unsqueeze(0))
        mean = (mean - prior.loc) / prior.scale
        truth = ((tr.demos[j] - prior.loc) / prior.scale).unsqueeze(0)
        if self.objective == "mse":
            return ((mean - truth) ** 2).mean()
        var = predictive_variance(prior, chol, now) / prior.scale**2
        return 0.5 * (torch.log(2 * math.pi * var) + (truth - mean) ** 2 / var).mean()

    @torch.no_grad()
    def _fold_phase(self, fold: int, n_obs: int) -> dict[int, torch.Tensor]:
        """t* of every held-out demonstration of ``fold`` observed for ``n_obs`` frames (an
        argmax, not differentiated: estimated once, at the initial hyperparameters, as
        ``predict`` estimates it)."""
        key = (fold, n_obs)
        if key not in self._phase:
            m, held, tr = self.fold_models[fold], self.folds[fold], self.data.train
            od = list(m.observed_dofs)
            n = min([n_obs, *[int(tr.lengths[j]) for j in held]])
            obs = torch.stack([tr.raw[j][:n, od] for j in held])
            z = (obs - m.prior.obs_loc) / m.prior.obs_scale
            env = tr.env[held] if m.uses_env else None
            t_star = engine.estimate_t_star(m.prior, z, env)
            self._phase[key] = {j: t_star[i] for i, j in enumerate(held)}
        return self._phase[key]

    def _batch_loss(self, batch) -> torch.Tensor:
        priors = {f: self._fold_prior(f) for f in {f for f, _, _ in batch}}
        return torch.stack([self._held_out_loss(f, j, n, priors[f]) for f, j, n in batch]).mean()

    # metrics are averaged over the ranks (sync_dist): under DDP every rank logs the same
    # numbers, so metrics.json and the checkpoint's monitor do not depend on which rank wrote
    def training_step(self, batch, batch_idx):
        loss = self._batch_loss(batch)
        self.log("train_loss", loss, prog_bar=True, batch_size=len(batch), sync_dist=True)
        for k, v in self.values().items():
            self.log(k, v, batch_size=len(batch), sync_dist=True)
        return loss

    def validation_step(self, batch, batch_idx):
        loss = self._batch_loss(batch)
        self.log("val_loss", loss, prog_bar=True, batch_size=len(batch), sync_dist=True)
        return loss

    run_config: dict | None = None  # what the run was trained with, kept in its checkpoints

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint[RUN_CONFIG_KEY] = copy.deepcopy(self.run_config)

    def configure_optimizers(self):
        params = [
            p for p in (self.log_noise, self.log_env_noise, self.log_cov_reg) if p.requires_grad
        ]
        return torch.optim.Adam(params, lr=self.lr)


RUN_CONFIG_KEY = "eaip_run_config"
# what may change between an interrupted run and its resumption: the epochs to run, and how the
# run reports (resume itself, the progress bar)
RESUMABLE_KEYS = ("trainer.max_epochs", "trainer.enable_progress_bar", "learner.resume")


def predictive_variance(prior, chol: torch.Tensor, now) -> torch.Tensor:
    """The predictive variance (B, T, N) in original units, as ``Prediction.std`` squared:
    the rollout's latent spread (continued from the present where ``now`` is not None, see
    `band_variance`) plus the observation noise."""
    var = prior.band_variance(chol, noise=False)
    if now is not None:
        var = present.band_variance(prior, now, var, chol)
    return var + prior.noise_var * prior.band_noise_scale2


def _flatten(tree, prefix: str = "") -> dict:
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: tree}


def data_digest(data: ExperimentData) -> str:
    """A fingerprint (sha256) of the training demonstrations (demos, env, lengths): what a
    resumed run must share with the run it resumes, whatever file or config they came from."""
    import hashlib

    h = hashlib.sha256()
    tr = data.train
    for t in (tr.demos, tr.env, tr.lengths):
        if t is not None:
            h.update(torch.as_tensor(t).detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def config_differences(saved: dict, now: dict) -> list[str]:
    """``key: saved -> now`` for every leaf that differs, except `RESUMABLE_KEYS`."""
    a, b = _flatten(saved), _flatten(now)
    keys = sorted(set(a) | set(b))
    missing = "(absent)"
    return [
        f"{k}: {a.get(k, missing)!r} -> {b.get(k, missing)!r}"
        for k in keys
        if k not in RESUMABLE_KEYS and a.get(k, missing) != b.get(k, missing)
    ]


def check_resume(ckpt_path, run_config: dict) -> None:
    """Refuse to resume from ``ckpt_path`` unless it was written by a run of ``run_config``
    (max_epochs aside): a resumed run with another model, data or trainer config would mix
    what it learned on two set-ups. The message lists the differences."""
    from pathlib import Path

    path = Path(ckpt_path)
    if not path.is_file():
        raise ValueError(f"learner.resume: checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(
            f"learner.resume: {path} is not a readable Lightning checkpoint "
            f"({type(err).__name__}: {(str(err).splitlines() or [''])[0][:200]})"
        ) from None
    saved = ckpt.get(RUN_CONFIG_KEY) if isinstance(ckpt, dict) else None
    if not isinstance(saved, dict):
        raise ValueError(
            f"learner.resume: {path} carries no training config, so resuming cannot be checked "
            "against this run's; start a new run instead"
        )
    diff = config_differences(saved, run_config)
    if diff:
        raise ValueError(
            f"learner.resume: {path} was trained with another config; refusing to resume with "
            f"{len(diff)} difference(s) (checkpoint -> now): " + "; ".join(diff)
        )


def _observe_one(split, j: int, n_obs: int, dofs) -> tuple[torch.Tensor, torch.Tensor]:
    raw = split.raw[j]
    n_obs = min(n_obs, raw.shape[0])
    t = split.demos.shape[1]
    return raw[:n_obs, dofs], torch.tensor(1 + (n_obs - 1) * (t - 1) / (raw.shape[0] - 1))


def apply_hyperparameters(
    model: InteractionPrimitive, values: dict, base: dict | None = None, learn=None
) -> InteractionPrimitive:
    """A new, unfitted model of the same kind with the learned values set: from ``base``
    (the config the learner trained at, every "auto" fixed as `start_values` fixed it;
    by default ``model.config``), the values of ``learn`` (by default every one of
    ``values``) set, and nothing else changed."""
    cfg = copy.deepcopy(model.config if base is None else base)
    learn = tuple(values) if learn is None else tuple(learn)
    if "noise_var" in learn:
        cfg["noise_var"] = values["noise_var"]
    if "cov_reg" in learn and "cov_reg" in values:
        cfg["cov_reg"] = values["cov_reg"]
    if "env_noise_var" in learn and "env_noise_var" in values:
        spec = dict(cfg.get("env_likelihood") or {})
        if "noise_var" in spec:
            spec["noise_var"] = values["env_noise_var"]
            cfg["env_likelihood"] = spec
    return type(model).from_config(cfg)


def fit_hyperparameters(
    model: InteractionPrimitive,
    data: ExperimentData,
    out_dir,
    *,
    learn: Sequence[str] = ("noise_var", "env_noise_var"),
    objective: str = "nll",
    folds: int | str = 5,
    max_epochs: int = 10,
    lr: float = 0.05,
    steps_per_epoch: int = 16,
    batch_size: int = 8,
    min_observed: int = 20,
    max_observed: int = 200,
    seed: int = 0,
    logger="csv",
    resume: str | None = None,
    accelerator: str = "cpu",
    devices: int | str = 1,
    strategy: str = "auto",
    progress_bar: bool = True,
    callbacks: Sequence = (),
    pose_loss: Callable | None = None,
    run_config: dict | None = None,
    trainer: Callable[..., L.Trainer] | None = None,
) -> tuple[InteractionPrimitive, dict]:
    """Learn the hyperparameters of ``model`` on ``data.train`` and return a model fitted on
    all demonstrations with them, and a summary (initial and learned values, losses).

    Checkpoints go to ``out_dir/checkpoints`` (``last.ckpt`` every epoch); ``resume`` is a
    checkpoint path (or ``"last"``) to continue an interrupted run from. The checkpoints carry
    ``run_config`` (by default the model's config, the data's shape and these arguments), and
    resuming from one written under another config (``max_epochs`` aside) is refused with the
    differences listed. Under DDP the metrics are averaged over the ranks; the summary's
    ``global_rank`` tells the caller whether it is rank 0 (the one that writes outputs).

    ``logger`` is ``"csv"``, ``"tensorboard"``, ``"none"``, or Lightning logger objects (one or
    a list). ``trainer`` makes the ``lightning.Trainer`` (e.g. ``hydra.utils.instantiate(cfg,
    _partial_=True)`` of a ``_target_: lightning.Trainer`` config, any Trainer flags in it); it
    is called with the logger, the callbacks and the two flags this learner needs
    (``reload_dataloaders_every_n_epochs=1``, ``num_sanity_val_steps=0``), and then
    ``max_epochs``, ``accelerator``, ``devices``, ``strategy`` and ``progress_bar`` here are
    not used. Without a `ModelCheckpoint` among
    ``callbacks``, one keeps ``out_dir/checkpoints/last.ckpt`` every epoch.
    """
    from pathlib import Path

    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    out_dir = Path(out_dir)
    _quiet_lightning()
    L.seed_everything(seed, workers=True, verbose=False)
    dm = HeldOutDataModule(
        data, folds, min_observed, max_observed, steps_per_epoch, batch_size, seed=seed
    )
    if min_observed < 3 or max_observed < min_observed:
        raise ValueError(
            f"need 3 <= min_observed <= max_observed, got {min_observed} and {max_observed}"
        )
    learner = HyperparameterLearner(
        model, data, dm.fold_ids, learn, objective, lr, pose_loss=pose_loss
    )
    if run_config is None:
        tr = data.train.demos
        run_config = {
            "model": {"class": type(model).__name__, **model.config},
            "data": {"name": data.name, "train_shape": list(tr.shape), "sha256": data_digest(data)},
            "trainer": {
                "learn": list(learn),
                "objective": objective,
                "folds": folds,
                "lr": lr,
                "steps_per_epoch": steps_per_epoch,
                "batch_size": batch_size,
                "min_observed": min_observed,
                "max_observed": max_observed,
                "max_epochs": max_epochs,
            },
            "seed": seed,
        }
    learner.run_config = copy.deepcopy(run_config)
    ckpt_path = None
    if resume:
        ckpt_path = str(out_dir / "checkpoints" / "last.ckpt") if resume == "last" else resume
        check_resume(ckpt_path, run_config)
    initial = learner.values()
    if logger == "csv":
        log = CSVLogger(str(out_dir), name="lightning_logs")
    elif logger == "tensorboard":
        log = TensorBoardLogger(str(out_dir), name="lightning_logs")
    elif logger in (None, "none", False) or (isinstance(logger, list | tuple) and not logger):
        log = False
    elif isinstance(logger, str):
        raise ValueError(f"logger must be 'csv', 'tensorboard' or 'none', got {logger!r}")
    else:  # Lightning logger objects
        log = list(logger) if isinstance(logger, list | tuple) else logger
    callbacks = list(callbacks)
    if not any(isinstance(c, ModelCheckpoint) for c in callbacks):
        callbacks.insert(
            0,
            ModelCheckpoint(
                dirpath=str(out_dir / "checkpoints"),
                save_last=True,
                every_n_epochs=1,
                save_top_k=1,
                monitor="val_loss",
            ),
        )
    needed = dict(
        logger=log,
        callbacks=callbacks,
        reload_dataloaders_every_n_epochs=1,  # a new, seeded draw of held-out items per epoch
        num_sanity_val_steps=0,
    )
    if trainer is not None:
        trainer = trainer(**needed)
    else:
        trainer = L.Trainer(
            max_epochs=max_epochs,
            accelerator=accelerator,
            devices=devices,
            strategy=strategy,
            enable_progress_bar=progress_bar,
            enable_model_summary=False,
            log_every_n_steps=1,
            default_root_dir=str(out_dir),
            **needed,
        )
    try:
        trainer.fit(learner, datamodule=dm, ckpt_path=ckpt_path)
    except (torch.linalg.LinAlgError, ValueError) as err:
        # the values left where a held-out posterior exists (the checks above passed: what
        # fails inside the steps is the arithmetic of values gone too far)
        raise ValueError(
            f"the learning diverged: at {learner.values()} a held-out prediction failed "
            f"({type(err).__name__}: {str(err).splitlines()[0][:160]}); lower lr (now {lr}) "
            "or learn fewer values"
        ) from None
    # the values learned, and only those (a value not learned stays as configured)
    learned = {k: v for k, v in learner.values().items() if k in learner.learn}
    # the model the values were learned for: the learner's config (kappa and any other
    # "auto" as it trained at them) with the learned values, and nothing not learned changed
    final = apply_hyperparameters(model, learned, learner.base, learner.learn)
    final.fit(data.train.demos, data.train.env, lengths=data.train.lengths)
    summary = {
        "initial": initial,
        "learned": learned,
        "objective": objective,
        "epochs": int(trainer.current_epoch),
        "val_loss": float(trainer.callback_metrics.get("val_loss", float("nan"))),
        "train_loss": float(trainer.callback_metrics.get("train_loss", float("nan"))),
        "global_rank": int(trainer.global_rank),
    }
    return final, summary
