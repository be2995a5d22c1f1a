"""eval.via_points: the experiment configs hold a list, a run evaluates and draws it, the
report tabulates it, and a bad entry is a config error naming it."""

import importlib
import json
import re
from pathlib import Path
from types import SimpleNamespace

import pytest
from conftest import cli_in_process
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from eaip_torch.experiment import ViaPoint
from eaip_torch.runner import ConfigError, check_via_points

report = importlib.import_module("eaip_torch.cli.report")  # (eaip_torch.cli.report: the entry)
CONF = Path(__file__).resolve().parents[1] / "eaip_torch" / "conf"
TINY = [
    "data.n_train_per_object=4",
    "data.n_test_per_object=2",
    "data.n_novel_per_object=1",
    "data.length=120",
    "eval.observed_lengths=[60]",
    "eval.main_length=60",
]
DATA = SimpleNamespace(length=120, dof_names=["x", "y"], observed_dofs=[0])


@pytest.mark.parametrize("experiment", ["paper_toy", "paper_baxter"])
def test_the_experiment_configs_hold_a_via_point_list(experiment):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=[f"experiment={experiment}"])
        assert list(cfg.eval.via_points) == []
        cfg = compose(
            "config",
            overrides=[f"experiment={experiment}", "eval.via_points=[{step:-1,values:truth}]"],
        )
    assert OmegaConf.to_container(cfg.eval.via_points) == [{"step": -1, "values": "truth"}]


def _check(entries):
    return check_via_points(OmegaConf.create({"via_points": entries}), DATA, None)


def test_entries_are_read_with_their_defaults():
    vias = _check(
        [{"step": -1, "values": "truth"}, {"step": 30, "dofs": [0, 1], "values": [1, 2.5]}]
    )
    assert vias == [
        ViaPoint(119, (1,), None, 1e-6),  # -1 is the goal; dofs default to the unobserved
        ViaPoint(30, (0, 1), (1.0, 2.5), 1e-6),
    ]
    assert _check([]) == [] and check_via_points(OmegaConf.create({}), DATA, None) == []


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"step": 120, "values": "truth"}, r"eval.via_points\[0\].step must be an int in -120"),
        ({"step": 0, "values": "truth"}, r"eval.via_points\[0\].step is 0, the start state"),
        ({"step": 5.5, "values": "truth"}, r"eval.via_points\[0\].step must be an int"),
        ({"step": 5, "dofs": [2], "values": [1]}, r"dofs must be unique DoF indices in 0 \.\.\. 1"),
        ({"step": 5, "values": [1, 2]}, r"values must be 'truth' or 1 finite number\(s\)"),
        ({"step": 5, "values": ".nan"}, r"values must be 'truth' or 1 finite"),
        ({"step": 5, "values": "truth", "noise_var": 0}, r"noise_var must be a number > 0"),
        ({"step": 5, "value": 3}, r"unknown key\(s\) \['value'\]"),
    ],
)
def test_bad_entries_are_config_errors_naming_them(entry, message):
    with pytest.raises(ConfigError) as err:
        _check([entry])
    assert re.search(message, err.value.message), err.value.message


def test_a_run_evaluates_and_draws_its_via_points_and_the_report_shows_them(tmp_path):
    job = tmp_path / "sweep" / "0_via"
    cli_in_process(
        "train.py",
        f"hydra.run.dir={job}",
        "experiment=paper_toy",
        "model=ip",
        "data.observe=partial",
        "eval.via_points=[{step:60,values:truth}]",
        *TINY,
    )
    rows = json.loads((job / "metrics.json").read_text())["rows"]
    (via,) = [r for r in rows if r["split"] == "via"]
    assert via["observed"] == 60 and via["n_via"] == 1
    assert via["dtw_mean"] < via["dtw_mean_without"]  # a true via-point helps
    assert via["via_hit_error"] < 1e-2  # px
    assert (job / "via_points.png").is_file()
    assert report.main([str(tmp_path / "sweep"), "--no-figures"]) == 0
    text = (tmp_path / "sweep" / "results.md").read_text()
    assert "## Via-points (eval.via_points)" in text
    line = next(x for x in text.splitlines() if x.startswith("| 0_via |"))
    assert f"{via['dtw_mean_without']:.0f} → {via['dtw_mean']:.0f}" in line
