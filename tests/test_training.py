"""Lightning hyperparameter learning, resume, and sweeps through the launchers."""

import json
import subprocess
import sys
import warnings
from pathlib import Path

import lightning as L
import pytest
import torch
from conftest import cli_in_process, tol

import eaip_torch as ep
from eaip_torch.experiment import toy_experiment_data
from eaip_torch.training import HeldOutDataModule, HyperparameterLearner, fit_hyperparameters

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(n_train_per_object=4, n_test_per_object=2, n_novel_per_object=1, length=120)
FAST = dict(
    folds=3,
    steps_per_epoch=3,
    batch_size=4,
    min_observed=20,
    max_observed=60,
    progress_bar=False,
    logger="none",
)


@pytest.fixture(scope="module")
def tiny():
    return toy_experiment_data(observe="full", noise_std=2.0, **TINY)


def _val_loss(learner, items) -> float:
    """The held-out objective on ``items``, as the learner's validation step computes it (run
    here without a Trainer, whose absence Lightning's self.log only warns of)."""
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", "You are trying to `self.log")
        return float(learner.validation_step(items, 0))


def test_training_lowers_the_held_out_objective(tiny, tmp_path):
    model = ep.EnvironmentAdaptiveIP(observed_dofs=tiny.observed_dofs, noise_var=1.0)
    dm = HeldOutDataModule(tiny, folds=3, min_observed=20, max_observed=60, val_items=12)
    before = HyperparameterLearner(model, tiny, dm.fold_ids, ("noise_var", "env_noise_var"))
    items = dm.val_dataloader().dataset.items
    loss0 = _val_loss(before, items)
    final, summary = fit_hyperparameters(model, tiny, tmp_path, max_epochs=6, lr=0.2, **FAST)
    after = HyperparameterLearner(final, tiny, dm.fold_ids, ("noise_var", "env_noise_var"))
    loss1 = _val_loss(after, items)
    assert loss1 < loss0 - 0.1, (loss0, loss1)
    assert summary["learned"]["noise_var"] < 1.0
    # the summary records the model's value: one rounding at most (measured 0)
    learned = summary["learned"]["noise_var"]
    assert final.is_fitted and final.noise_var == pytest.approx(learned, rel=tol(), abs=0)


class _Kill(L.Callback):
    """Raises at the start of the last epoch: one epoch done and checkpointed, one to go."""

    def on_train_epoch_start(self, trainer, module):
        if trainer.current_epoch == trainer.max_epochs - 1:
            raise RuntimeError("killed mid-training")


def test_resume_after_interruption_reaches_the_same_result(tiny, tmp_path):
    model = ep.EnvironmentAdaptiveIP(observed_dofs=tiny.observed_dofs, noise_var=0.5)
    learn = ("noise_var", "env_noise_var", "cov_reg")
    epochs = 2  # the resumed epoch's Adam steps start from the checkpointed moments
    _, straight = fit_hyperparameters(
        model, tiny, tmp_path / "a", max_epochs=epochs, learn=learn, **FAST
    )
    with pytest.raises(RuntimeError, match="killed"):
        fit_hyperparameters(
            model, tiny, tmp_path / "b", max_epochs=epochs, learn=learn, callbacks=[_Kill()], **FAST
        )
    assert (tmp_path / "b" / "checkpoints" / "last.ckpt").is_file()
    _, resumed = fit_hyperparameters(
        model, tiny, tmp_path / "b", max_epochs=epochs, learn=learn, resume="last", **FAST
    )
    assert resumed["epochs"] == epochs
    # the checkpoint restores the parameters and Adam's state exactly, so both runs repeat the
    # same steps; were they rounded differently, Adam's normalised step (lr <= 1 in log space)
    # carries a gradient's relative rounding, eps x the held-out loss's terms (batch x T x
    # DoFs), into each of the epochs x steps (measured 0)
    n_terms = FAST["batch_size"] * tiny.length * len(tiny.dof_names)
    rel = tol(size=epochs * FAST["steps_per_epoch"] * n_terms)
    for k, v in straight["learned"].items():
        assert resumed["learned"][k] == pytest.approx(v, rel=rel, abs=0), k


def test_lightning_checkpoint_loads_with_weights_only(tiny, tmp_path):
    model = ep.InteractionPrimitive(observed_dofs=tiny.observed_dofs)
    fit_hyperparameters(model, tiny, tmp_path, max_epochs=1, **FAST)
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)
    assert set(ckpt["state_dict"]) >= {"log_noise"}


def test_bad_training_arguments(tiny, tmp_path):
    model = ep.InteractionPrimitive(observed_dofs=tiny.observed_dofs)
    with pytest.raises(ValueError, match="learn must be"):
        fit_hyperparameters(model, tiny, tmp_path, learn=("width",), **FAST)
    with pytest.raises(ValueError, match="objective"):
        fit_hyperparameters(model, tiny, tmp_path, objective="l1", **FAST)
    with pytest.raises(ValueError, match="folds"):
        fit_hyperparameters(model, tiny, tmp_path, **{**FAST, "folds": 1})


HYDRA_TINY = [f"data.{k}={v}" for k, v in TINY.items()] + [
    "eval.observed_lengths=[20,60]",
    "eval.main_length=60",
    "eval.figures=false",
]


def _train(*args, timeout=400):
    """``eaip-train ARGS`` in a fresh Python: the launchers start processes of their own."""
    proc = subprocess.run(
        [sys.executable, "-m", "eaip_torch.cli.train", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc


def test_lightning_trainer_through_hydra(tmp_path):
    run = tmp_path / "run"
    out = cli_in_process(
        "train",
        "trainer=lightning",
        f"hydra.run.dir={run}",
        "trainer.max_epochs=2",
        "learner.steps_per_epoch=2",
        "learner.folds=3",
        "learner.max_observed=60",
        "trainer.enable_progress_bar=false",
        *HYDRA_TINY,
    )
    assert "learned noise_var=" in out.stdout
    assert "Tip" not in out.stdout + out.stderr
    meta = json.loads((run / "metrics.json").read_text())["meta"]
    assert meta["trainer"] == "lightning" and "learned" in meta["training"]
    assert list((run / "lightning_logs").rglob("metrics.csv"))


@pytest.mark.parametrize("launcher", ["parallel", "submitit_local"])
def test_two_job_sweeps_complete_and_aggregate(tmp_path, launcher):
    sweep = tmp_path / "sweep"
    extra = (
        ["hydra.launcher.n_jobs=2"] if launcher == "parallel" else ["hydra.launcher.timeout_min=5"]
    )
    _train(
        "-m",
        f"hydra/launcher={launcher}",
        *extra,
        f"hydra.sweep.dir={sweep}",
        "model=ip,eaip",
        "data.observe=partial",
        *HYDRA_TINY,
    )
    jobs = sorted(p.name for p in sweep.iterdir() if (p / "metrics.json").is_file())
    assert len(jobs) == 2, jobs
    rep = cli_in_process("report", sweep, "--rank", "dtw_mean", "--at", "60", "--no-figures")
    assert rep.returncode == 0, rep.stderr
    assert rep.stdout.count("| 1 |") == 1 and "| 2 |" in rep.stdout


def test_resume_refuses_other_data_or_model_in_process(tiny, tmp_path):
    model = ep.EnvironmentAdaptiveIP(observed_dofs=tiny.observed_dofs, noise_var=0.5)
    fit_hyperparameters(model, tiny, tmp_path, max_epochs=1, **FAST)
    other = ep.EnvironmentAdaptiveIP(observed_dofs=tiny.observed_dofs, noise_var=0.5, n_basis=10)
    with pytest.raises(ValueError, match=r"model\.n_basis: 20 -> 10"):
        fit_hyperparameters(other, tiny, tmp_path, max_epochs=2, resume="last", **FAST)
    noisier = toy_experiment_data(observe="full", noise_std=3.0, **TINY)
    with pytest.raises(ValueError, match=r"data\.sha256"):
        fit_hyperparameters(model, noisier, tmp_path, max_epochs=2, resume="last", **FAST)
    _, summary = fit_hyperparameters(model, tiny, tmp_path, max_epochs=2, resume="last", **FAST)
    assert summary["epochs"] == 2


def test_metrics_are_synced_across_ranks(tiny, monkeypatch):
    """Every value the learner logs is averaged over DDP ranks (sync_dist=True)."""
    model = ep.InteractionPrimitive(observed_dofs=tiny.observed_dofs)
    dm = HeldOutDataModule(tiny, folds=3, min_observed=20, max_observed=60, val_items=4)
    learner = HyperparameterLearner(model, tiny, dm.fold_ids, ("noise_var",))
    calls = []
    monkeypatch.setattr(learner, "log", lambda name, value, **kw: calls.append((name, kw)))
    items = dm.val_dataloader().dataset.items
    learner.training_step(items, 0)
    learner.validation_step(items, 0)
    names = {n for n, _ in calls}
    assert {"train_loss", "val_loss", "noise_var"} <= names
    assert all(kw.get("sync_dist") is True for _, kw in calls), calls


def test_the_learned_model_is_the_one_its_values_were_learned_for(tiny, tmp_path):
    """The fold models train at the start values (every "auto" fixed, kappa included); the
    model returned used to start again from the config, searching kappa anew under the
    learned sigma^2 (kappa 100 learned, 1 returned: 20 px off on the toy), and to fix
    sigma_e^2 at fold 0's value where it was not learned ('loo' became a float 3x off).
    Now: the start values, the learned ones set, nothing else changed."""
    from eaip_torch.training import start_values

    model = ep.EnvironmentAdaptiveIP(observed_dofs=tiny.observed_dofs, env_noise_var="loo")
    start = start_values(model, tiny)
    final, summary = fit_hyperparameters(
        model, tiny, tmp_path, learn=("noise_var",), max_epochs=1, **FAST
    )
    assert final.frame_correlation == start["frame_correlation"]
    # what was learned, and only that: sigma_e^2 stayed as configured
    assert list(summary["learned"]) == ["noise_var"]
    assert final.noise_var == pytest.approx(summary["learned"]["noise_var"], rel=1e-12)
    assert final.config["env_likelihood"]["noise_var"] == "loo"  # not learned: as configured
    built = ep.EnvironmentAdaptiveIP.from_config({**start, "noise_var": final.noise_var})
    built.fit(tiny.train.demos, tiny.train.env, lengths=tiny.train.lengths)
    obs, _ = tiny.test.observe(40, tiny.observed_dofs)
    a = final.predict(obs, env=tiny.test.env).mean
    assert torch.equal(a, built.predict(obs, env=tiny.test.env).mean)


def test_a_learning_rate_that_diverges_is_named_not_a_raw_failure(tiny, tmp_path):
    """A learning rate far too large drives the values to where no held-out posterior exists:
    the failure (a LinAlgError from a Cholesky, or a check deep in the evidence blaming the
    fitted state) names the divergence, the values it reached and the lr to lower."""
    model = ep.EnvironmentAdaptiveIP(observed_dofs=tiny.observed_dofs)
    with pytest.raises(ValueError, match=r"^the learning diverged: at \{.*lower lr \(now 500"):
        fit_hyperparameters(
            model,
            tiny,
            tmp_path,
            objective="mse",
            lr=500.0,
            max_epochs=2,
            learn=("noise_var", "env_noise_var", "cov_reg"),
            **FAST,
        )
