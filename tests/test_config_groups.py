"""The Hydra config groups as lightning-hydra-template users know them: `trainer` is a
`lightning.Trainer` through `_target_`, `logger/` and `callbacks/` groups, a `paths/` group, and a
user's own groups through `--config-dir`. The closed-form default needs no Lightning."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
from conftest import cli_in_process
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from eaip_torch.cli import CONFIG_DIR

TINY = [
    "data.n_train_per_object=4",
    "data.n_test_per_object=2",
    "data.n_novel_per_object=1",
    "data.length=120",
    "eval.observed_lengths=[20,60]",
    "eval.main_length=60",
    "eval.figures=false",
]


def _compose(*overrides, tmp_path=None):
    extra = [f"paths.output_dir={tmp_path}"] if tmp_path is not None else []
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("config", overrides=[*overrides, *extra])


def test_the_default_is_the_closed_form_fit():
    cfg = _compose()
    assert cfg.trainer is None and "learner" not in cfg
    assert set(cfg) >= {"paths", "data", "model", "logger", "callbacks", "eval", "seed"}
    assert cfg.paths.output_root == "outputs"
    assert cfg.logger.csv._target_ == "lightning.pytorch.loggers.CSVLogger"


def test_trainer_is_a_lightning_trainer_with_any_flag(tmp_path):
    import lightning as L

    cfg = _compose(
        "trainer=lightning",
        "trainer.max_epochs=3",
        "+trainer.gradient_clip_val=0.5",
        "+trainer.accumulate_grad_batches=2",
        tmp_path=tmp_path,
    )
    assert cfg.trainer._target_ == "lightning.Trainer"
    make = instantiate(cfg.trainer, _partial_=True)
    trainer = make(logger=False, enable_checkpointing=False)
    assert isinstance(trainer, L.Trainer)
    assert trainer.max_epochs == 3
    assert trainer.gradient_clip_val == 0.5 and trainer.accumulate_grad_batches == 2
    assert trainer.default_root_dir == str(tmp_path)
    assert cfg.learner.objective == "nll"


def test_callbacks_group_instantiates_checkpoint_early_stopping_and_rich_bar(tmp_path):
    from lightning.pytorch import callbacks as cb

    cfg = _compose(
        "trainer=lightning",
        "callbacks=[default,early_stopping,rich_progress_bar]",
        "callbacks.early_stopping.patience=5",
        tmp_path=tmp_path,
    )
    made = {k: instantiate(v) for k, v in cfg.callbacks.items()}
    assert isinstance(made["model_checkpoint"], cb.ModelCheckpoint)
    assert made["model_checkpoint"].dirpath == str(tmp_path / "checkpoints")
    assert made["model_checkpoint"].save_last
    assert isinstance(made["early_stopping"], cb.EarlyStopping)
    assert made["early_stopping"].patience == 5
    assert isinstance(made["rich_progress_bar"], cb.RichProgressBar)


@pytest.mark.parametrize(
    "name, cls, module",
    [
        ("csv", "CSVLogger", None),
        ("tensorboard", "TensorBoardLogger", "tensorboard"),
        ("mlflow", "MLFlowLogger", "mlflow"),
        ("wandb", "WandbLogger", "wandb"),
    ],
)
def test_logger_group(name, cls, module, tmp_path):
    cfg = _compose("trainer=lightning", f"logger={name}", tmp_path=tmp_path)
    (node,) = cfg.logger.values()
    assert node._target_ == f"lightning.pytorch.loggers.{cls}"
    if module is not None:  # mlflow and wandb are optional dependencies
        pytest.importorskip(module)
    logger = instantiate(node)
    assert type(logger).__name__ == cls
    assert "logger" not in _compose("trainer=lightning", "~logger")


def test_paths_group_moves_every_output(tmp_path):
    root = tmp_path / "somewhere"
    cli_in_process("train", f"paths.output_root={root}", *TINY, cwd=tmp_path)
    (run,) = (root / "runs").iterdir()
    assert (run / "model.pt").is_file() and (run / "metrics.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["somewhere"]


def test_a_users_own_config_group_through_config_dir(tmp_path):
    mine = tmp_path / "my_conf" / "model"
    mine.mkdir(parents=True)
    (mine / "small_ip.yaml").write_text(
        textwrap.dedent(
            """\
            defaults:
              - ip          # the packaged model/ip.yaml, then these values
              - _self_
            n_basis: 7
            noise_var: 0.02
            """
        )
    )
    run = tmp_path / "run"
    cli_in_process(
        "train",
        "--config-dir",
        tmp_path / "my_conf",
        "model=small_ip",
        f"hydra.run.dir={run}",
        *TINY,
        cwd=tmp_path,
    )
    cfg = json.loads((run / "config_resolved.json").read_text())
    assert cfg["model"]["_target_"] == "eaip_torch.InteractionPrimitive"
    assert cfg["model"]["n_basis"] == 7 and cfg["model"]["noise_var"] == 0.02
    assert json.loads((run / "metrics.json").read_text())["meta"]["model"] == "ip"


def test_closed_form_training_runs_without_lightning(tmp_path):
    """`lightning` made unimportable: the default command still trains, evaluates and writes."""
    run = tmp_path / "run"
    code = textwrap.dedent(
        f"""
        import sys
        sys.modules["lightning"] = None      # import lightning -> ImportError
        sys.argv = ["eaip-train", "hydra.run.dir={run}", *{TINY!r}]
        from eaip_torch.cli.train import main
        main()
        assert not [m for m in sys.modules if m.startswith("lightning.")]
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr
    meta = json.loads((run / "metrics.json").read_text())["meta"]
    assert meta["trainer"] == "closed_form"


def test_train_help_lists_every_group_with_an_example(monkeypatch, capsys):
    """`eaip-train --help` was Hydra's generic text, without learner or hydra/launcher."""
    import importlib

    train = importlib.import_module("eaip_torch.cli.train")
    evaluate = importlib.import_module("eaip_torch.cli.evaluate")

    def help_of(command, module) -> str:
        monkeypatch.setattr(sys, "argv", [command, "--help"])
        with pytest.raises(SystemExit) as done:
            module.main()
        assert done.value.code == 0
        return capsys.readouterr().out

    text = help_of("eaip-train", train)
    examples = [ln.split(None, 1) for ln in text.splitlines() if "  eaip-train " in ln]
    by_group = {parts[0]: parts[1] for parts in examples if len(parts) == 2}
    groups = sorted(p.name for p in CONFIG_DIR.iterdir() if p.is_dir() and p.name != "hydra")
    for group in [*groups, "learner", "hydra/launcher"]:
        assert group in by_group, (group, text)
        assert f"{group}=" in by_group[group] or f"{group}." in by_group[group], by_group[group]
    for group in groups:  # and the options Hydra finds
        options = sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))
        assert f"{group}: {', '.join(options)}" in text
    for launcher in (CONFIG_DIR / "hydra" / "launcher").glob("*.yaml"):
        assert launcher.stem in text.split("hydra/launcher:", 1)[1].splitlines()[0]
    assert "learner.objective" in text and "Exit status" in text

    text = help_of("eaip-evaluate", evaluate)
    assert "imports=[my_pkg.lik]" in text and "max_data_mb" in text
