"""Sweeps and evaluation keep their promises (issue 12): a failing job stays its own, report.py
lists finished, failed and missing jobs, a run folder from someone else runs no code."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import pytest
from conftest import cli_in_process, run_cli

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "data.n_train_per_object=4",
    "data.n_test_per_object=2",
    "data.n_novel_per_object=1",
    "data.length=120",
    "eval.observed_lengths=[20,60]",
    "eval.main_length=60",
    "eval.figures=false",
]


# in this process (the console scripts' own functions); run_cli where only a fresh Python shows
# the behaviour: the launchers' worker processes, DDP, a user's module on PYTHONPATH
_run = cli_in_process


def _jobs(sweep: Path) -> dict[int, Path]:
    return {int(p.name.split("_")[0]): p for p in sweep.iterdir() if p.name[0].isdigit()}


def _sweep(out: Path, launcher: str) -> Path:
    """model.n_basis=10,-1,20: job 1 is a config error, jobs 0 and 2 are good. The sweep exits 1
    and lists job 1, whichever process ran it."""
    extra = ["hydra/launcher=parallel", "hydra.launcher.n_jobs=2"] if launcher == "parallel" else []
    proc = (run_cli if launcher == "parallel" else _run)(
        "train.py",
        "-m",
        f"hydra.sweep.dir={out}",
        "model.n_basis=10,-1,20",
        *extra,
        *TINY,
        check=False,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "1 of 3 job(s) failed" in proc.stderr
    assert "job 1 (model.n_basis=-1): config error: model: ValueError: n_basis" in proc.stderr
    return out


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    return _sweep(tmp_path_factory.mktemp("sweep"), "basic")


def _check_sweep(sweep: Path) -> None:
    jobs = _jobs(sweep)
    assert sorted(jobs) == [0, 1, 2]
    assert (jobs[0] / "metrics.json").is_file() and (jobs[2] / "metrics.json").is_file()
    assert not (jobs[1] / "metrics.json").exists()
    err = (jobs[1] / "error.txt").read_text()
    assert "n_basis must be >= 2, got -1" in err
    rep = _run("report.py", str(sweep), "--no-figures")
    assert "2 finished, 1 failed, 0 missing" in rep.stdout
    assert "n_basis must be >= 2, got -1" in rep.stdout


def test_a_config_error_in_one_job_is_recorded_and_the_others_go_on(sweep):
    _check_sweep(sweep)


def test_the_same_with_the_joblib_launcher(tmp_path):
    _check_sweep(_sweep(tmp_path / "sweep", "parallel"))


# A job that is cheap to run: fixed noise levels (no selection), one observed length, no val split.
FAST = [
    "data.n_train_per_object=3",
    "data.n_test_per_object=1",
    "data.n_novel_per_object=1",
    "data.n_val_per_object=0",
    "data.length=80",
    "model.noise_var=0.01",
    "eval.observed_lengths=[30]",
    "eval.main_length=30",
    "eval.figures=false",
]


def test_a_sweep_whose_jobs_all_fail_exits_1_and_lists_them(tmp_path):
    """The console script: `-m model.n_basis=-1,-2` used to exit 0."""
    sweep = tmp_path / "sweep"
    proc = _run(
        "train.py", "-m", f"hydra.sweep.dir={sweep}", "model.n_basis=-1,-2", *FAST, check=False
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    listed = proc.stderr.split("2 of 2 job(s) failed:", 1)[1]
    for job, value in ((0, -1), (1, -2)):
        assert (
            f"job {job} (model.n_basis={value}): config error: model: ValueError: n_basis must "
            f"be >= 2, got {value}" in listed
        )
    assert "Traceback" not in proc.stderr


def test_a_good_run_after_a_failed_sweep_in_the_same_process_exits_0(tmp_path):
    """The exit status is the call's own: a sweep that failed earlier in the same process (a
    notebook, a test session) does not make a later good run exit 1."""
    failed = _run(
        "train.py",
        "-m",
        f"hydra.sweep.dir={tmp_path / 's'}",
        "model.n_basis=-1",
        *FAST,
        check=False,
    )
    assert failed.returncode == 1, failed.stdout + failed.stderr
    good = _run("train.py", f"hydra.run.dir={tmp_path / 'r'}", *FAST, check=False)
    assert good.returncode == 0, good.stdout + good.stderr
    assert (tmp_path / "r" / "metrics.json").is_file()


def _train_in_process(monkeypatch, *args) -> int:
    from eaip_torch.cli.train import main

    monkeypatch.setattr(sys, "argv", ["eaip-train", *args])
    return main()


@pytest.mark.parametrize(
    ("sweep_args", "bad_job", "bad", "good", "message"),
    [
        (["data=toy,nonexistent"], 1, "data=nonexistent", "data=toy", "Could not find 'data/"),
        (
            ["model=ip,eaip", "model.env_noise_var=0.01"],
            0,
            "model=ip",
            "model=eaip",
            "Could not override 'model.env_noise_var'",
        ),
    ],
    ids=["unknown-option", "key-one-option-lacks"],
)
def test_a_job_that_cannot_be_composed_is_reported_and_the_others_run(
    tmp_path, monkeypatch, capsys, sweep_args, bad_job, bad, good, message
):
    """An unknown group option, or a key that one option lacks, used to stop the whole sweep
    before any job ran; now that job is reported (error.txt in its own folder) and the others
    run."""
    from eaip_torch.cli.report import main as report

    sweep = tmp_path / "sweep"
    assert _train_in_process(monkeypatch, "-m", f"hydra.sweep.dir={sweep}", *sweep_args, *FAST) == 1
    err = capsys.readouterr().err
    assert f"1 of 2 job(s) failed:\n  job {bad_job} ({bad}): config error: " in err
    assert message in err
    jobs = {p.name: p for p in sweep.iterdir() if p.is_dir()}
    (done,) = [p for n, p in jobs.items() if good in n.split(",")]
    (failed,) = [p for n, p in jobs.items() if bad in n.split(",")]
    assert (done / "metrics.json").is_file() and not (failed / "metrics.json").exists()
    assert message in (failed / "error.txt").read_text()
    capsys.readouterr()
    assert report([str(sweep), "--no-figures"]) == 0
    out = capsys.readouterr().out
    assert "1 finished, 1 failed, 0 missing" in out and message in out


def test_report_lists_missing_and_corrupt_jobs(sweep, tmp_path):
    copy = tmp_path / "sweep"
    shutil.copytree(sweep, copy)
    jobs = _jobs(copy)
    shutil.rmtree(jobs[1])  # a job the sweep never got to
    (jobs[0] / "metrics.json").write_text('{"rows": [1, 2')  # cut off mid-write by hand
    rep = _run("report.py", str(copy), "--no-figures")
    assert "1 finished, 1 failed, 1 missing" in rep.stdout
    assert "corrupt metrics.json" in rep.stdout and "job 1" in rep.stdout


def test_evaluate_takes_a_sweep_job_checkpoint_whose_folder_holds_equals_signs(sweep, tmp_path):
    job = _jobs(sweep)[0]
    assert "=" in job.name and "," in job.name
    ev = tmp_path / "ev"
    _run(
        "evaluate.py",
        f"checkpoint={job / 'model.pt'}",
        f"hydra.run.dir={ev}",
        "eval.observed_lengths=[20,60]",
        "eval.main_length=60",
    )
    again = json.loads((ev / "metrics.json").read_text())["rows"]
    rows = json.loads((job / "metrics.json").read_text())["rows"]
    assert [r["dtw_mean"] for r in again] == pytest.approx([r["dtw_mean"] for r in rows])


def _tampered_run(sweep, tmp_path, edit) -> Path:
    run = tmp_path / "run"
    shutil.copytree(_jobs(sweep)[0], run)
    cfg = json.loads((run / "config_resolved.json").read_text())
    edit(cfg)
    (run / "config_resolved.json").write_text(json.dumps(cfg))
    return run


def test_evaluate_refuses_a_tampered_run_config_without_running_it(sweep, tmp_path):
    """The run folder's JSON names a function that writes a file where it is told: instantiating
    it would write any file (a .pth in site-packages runs at the next Python start)."""
    pwned = tmp_path / "PWNED"
    bad = {"_target_": "numpy.savetxt", "fname": str(pwned), "X": [1.0]}
    run = _tampered_run(sweep, tmp_path, lambda c: c.update(data=bad))
    proc = _run(
        "evaluate.py",
        f"checkpoint={run / 'model.pt'}",
        f"hydra.run.dir={tmp_path / 'ev'}",
        "eval.observed_lengths=[20,60]",
        "eval.main_length=60",
        check=False,
    )
    assert proc.returncode != 0
    assert "not one of the known data sources" in proc.stderr
    assert not pwned.exists()
    assert not (tmp_path / "ev" / "metrics.json").exists()


def _evaluate_in_process(monkeypatch, *args) -> None:
    """``eaip-evaluate ARGS`` in this process, its output on the test's own stderr; a refusal
    raises SystemExit as in the console script."""
    proc = cli_in_process("evaluate", *args, check=False)
    sys.stderr.write(proc.stderr)
    if proc.returncode:
        raise SystemExit(proc.returncode)


def test_evaluate_caps_what_a_foreign_config_may_build(sweep, tmp_path, monkeypatch, capsys):
    """data.n_train_per_object = 10**7 made eaip-evaluate build GBs; now it is refused by name
    before anything is built, and no evaluation folder is left behind."""
    run = _tampered_run(sweep, tmp_path, lambda c: c["data"].update(n_train_per_object=10**7))
    ev = tmp_path / "ev"
    with pytest.raises(SystemExit) as done:
        _evaluate_in_process(monkeypatch, f"checkpoint={run / 'model.pt'}", f"hydra.run.dir={ev}")
    assert done.value.code == 2
    err = capsys.readouterr().err
    assert "data.n_train_per_object = 10000000 would build about" in err
    assert "above the cap of 1024 MB" in err and "max_data_mb=" in err
    assert not ev.exists()


@pytest.mark.parametrize(
    ("spec", "key"),
    [
        ({"length": 10**8}, "length"),
        ({"n_novel_per_object": 10**8}, "n_novel_per_object"),
        ({"objects": {f"o{i}": 100.0 + i for i in range(3000)}, "n_train_per_object": 3000}, ""),
    ],
)
def test_recorded_data_sizes_are_capped_before_building(spec, key):
    from eaip_torch.runner import data_from_record

    target = {"_target_": "eaip_torch.experiment.toy_experiment_data"}
    with pytest.raises(ValueError, match=rf"x\.json: data\.{key}.* above the cap of 1024 MB"):
        data_from_record({**target, **spec}, "x.json")
    small = {**target, "n_train_per_object": 2, "n_test_per_object": 1, "length": 40}
    with pytest.raises(ValueError, match=r"about 0\.0\d+ MB .* above the cap of 0\.001 MB"):
        data_from_record(small, "x.json", max_mb=0.001)
    assert data_from_record(small, "x.json").train.demos.shape == (6, 40, 2)


USER_LIKELIHOOD = """
import eaip_torch as ep
from eaip_torch.environment import LinearEnvironmentLikelihood


@ep.register_likelihood
class MyLinear(LinearEnvironmentLikelihood):
    \"\"\"The package's linear likelihood under a name of the user's own.\"\"\"
"""


def test_evaluate_imports_the_users_module_that_registers_a_likelihood(
    sweep, tmp_path, monkeypatch, capsys
):
    """`eaip-evaluate ... imports=[trustb_user_lik]`: "register your own class in this process"
    was impossible from a console script."""
    import torch

    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "trustb_user_lik.py").write_text(USER_LIKELIHOOD)
    run = _tampered_run(sweep, tmp_path, lambda c: None)
    payload = torch.load(run / "model.pt", weights_only=True)
    payload["config"]["env_likelihood"]["_target_"] = "trustb_user_lik.MyLinear"
    torch.save(payload, run / "model.pt")
    ev = ["eval.observed_lengths=[20,60]", "eval.main_length=60"]

    for imports, message in (
        ([], "imports=[my_pkg.lik]"),
        (["imports=[no_such_module]"], "imports[0]: cannot import 'no_such_module'"),
    ):
        with pytest.raises(SystemExit):
            _evaluate_in_process(monkeypatch, f"checkpoint={run / 'model.pt'}", *imports, *ev)
        assert message in capsys.readouterr().err
    assert "trustb_user_lik" not in sys.modules

    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path / "pkg"), str(ROOT)]))
    out = tmp_path / "ev"
    args = [f"checkpoint={run / 'model.pt'}", f"hydra.run.dir={out}", *ev]
    run_cli("evaluate.py", *args, "imports=[trustb_user_lik]")  # a fresh Python: PYTHONPATH
    again = json.loads((out / "metrics.json").read_text())["rows"]
    rows = json.loads((run / "metrics.json").read_text())["rows"]
    assert [r["dtw_mean"] for r in again] == pytest.approx([r["dtw_mean"] for r in rows])


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"_target_": "builtins.exec", "source": "1"}, "known data sources"),
        (
            {
                "_target_": "eaip_torch.experiment.toy_experiment_data",
                "objects": {"_target_": "numpy.savetxt", "fname": "x", "X": [1.0]},
            },
            "_target_",
        ),
        ({"_target_": "eaip_torch.experiment.npz_experiment_data", "path": "x", "evil": 1}, "evil"),
        (
            {"_target_": "eaip_torch.experiment.toy_experiment_data", "seed": {"a": [set()]}},
            "plain",
        ),
        (["_target_"], "mapping"),
    ],
)
def test_recorded_data_configs_only_build_known_sources(data, message, tmp_path):
    from eaip_torch.runner import data_from_record

    with pytest.raises(ValueError, match=message):
        data_from_record(data, "run/config_resolved.json")


def test_recorded_toy_config_rebuilds_the_same_data():
    import torch

    from eaip_torch.experiment import toy_experiment_data
    from eaip_torch.runner import data_from_record

    spec = {"observe": "partial", "n_train_per_object": 2, "n_test_per_object": 1, "length": 60}
    got = data_from_record(
        {"_target_": "eaip_torch.experiment.toy_experiment_data", **spec}, "x.json"
    )
    assert torch.equal(got.train.demos, toy_experiment_data(**spec).train.demos)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("eval.observed_lengths=[2]", "eval.observed_lengths[0] must be >= 3"),
        ("eval.observed_lengths=[20,60,1000]", "exceed the shortest test demonstration"),
        ("model.noise_var=abc", "noise_var must be 'auto' or a float > 0, got 'abc'"),
        ("data.noise_std=abc", "noise_std must be a number, got str 'abc'"),
        ("seed=abc", "seed must be an int, got str 'abc'"),
        ("seed=-1", "seed must be an int in 0 ... 4294967295, got -1"),
    ],
)
def test_bad_values_fail_before_training_naming_the_key(tmp_path, override, message):
    """A config error (exit 2) that names the key, before any work, and no run folder left
    behind: Hydra makes it (.hydra/ and train.log) before the run starts."""
    tiny = [o for o in TINY if o.split("=")[0] != override.split("=")[0]]
    proc = _run("train.py", f"hydra.run.dir={tmp_path / 'r'}", override, *tiny, check=False)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "r").exists()


def test_a_failed_run_keeps_a_folder_that_holds_anything_else(tmp_path, monkeypatch, capsys):
    run = tmp_path / "mine"
    run.mkdir()
    (run / "notes.txt").write_text("the user's own")
    for where, kept in ((run, True), (tmp_path / "fresh", False)):
        with pytest.raises(SystemExit) as exit_:
            _train_in_process(monkeypatch, f"hydra.run.dir={where}", "model.n_basis=-3", *FAST)
        assert exit_.value.code == 2
        assert "n_basis must be >= 2, got -3" in capsys.readouterr().err
        assert where.exists() == kept
    assert (run / "notes.txt").read_text() == "the user's own" and (run / ".hydra").is_dir()


# --- finding 5: a resumed run keeps the set-up it was trained with ------------------------------
LIGHTNING = [
    "trainer=lightning",
    "learner.folds=3",
    "learner.steps_per_epoch=2",
    "learner.batch_size=4",
    "learner.max_observed=60",
    "trainer.enable_progress_bar=false",
    "~logger",
]


def test_resuming_with_another_config_is_refused_listing_the_differences(tmp_path):
    run = tmp_path / "run"
    common = [f"hydra.run.dir={run}", *LIGHTNING, *TINY]
    _run("train.py", *common, "trainer.max_epochs=1")
    before = (run / "model.pt").read_bytes()
    proc = _run(
        "train.py",
        *common,
        "trainer.max_epochs=2",
        "learner.resume=last",
        "model.n_basis=10",
        "data.noise_std=2.0",
        check=False,
    )
    assert proc.returncode == 2, proc.stdout + proc.stderr
    # the data's content is compared too (a file at the same path may hold other demos)
    assert "refusing to resume with 3 difference(s)" in proc.stderr
    assert "model.n_basis: 20 -> 10" in proc.stderr and "data.noise_std: 0.0 -> 2.0" in proc.stderr
    assert "data.sha256: " in proc.stderr
    assert (run / "model.pt").read_bytes() == before


def test_ddp_run_writes_its_outputs_once_from_rank_zero(tmp_path):
    """Two CPU processes (gloo): rank 1 trains with rank 0 but writes and prints nothing."""
    run = tmp_path / "run"
    proc = run_cli(
        "train.py",
        f"hydra.run.dir={run}",
        *LIGHTNING,
        "trainer.max_epochs=2",
        "trainer.strategy=ddp",
        "trainer.devices=2",
        *TINY,
    )
    assert proc.stdout.count("DTW@60") == 1, proc.stdout
    assert proc.stdout.count("learned noise_var") == 1, proc.stdout
    meta = json.loads((run / "metrics.json").read_text())["meta"]
    assert meta["training"]["global_rank"] == 0 and meta["training"]["epochs"] == 2


def test_short_npz_recordings_are_refused_before_training_not_scored_nan(tmp_path):
    """The default eval lengths (up to 300 frames) on 2-second recordings: a config error
    naming the lengths, where it used to exit 0 with DTW@100 = nan."""
    import torch

    from eaip_torch.data import Recording, save_npz

    s, t = 8, 60
    time = torch.linspace(0, 1, t, dtype=torch.float64)
    height = torch.linspace(0.7, 1.0, s, dtype=torch.float64)
    bump = torch.sin(torch.pi * time) ** 2
    rec = Recording(
        human=torch.stack([time.expand(s, t), height[:, None] * bump], -1),
        robot=(height[:, None] * bump + 0.1).unsqueeze(-1),
        env=height[:, None],
        dt=1 / 30,
        human_names=["hx", "hz"],
        robot_names=["rz"],
        env_names=["height"],
    )
    path = save_npz(rec, tmp_path / "short.npz")
    run = tmp_path / "run"
    proc = _run("train.py", "data=npz", f"data.path={path}", f"hydra.run.dir={run}", check=False)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "exceed the shortest test demonstration (60 frames)" in proc.stderr
    assert not (run / "model.pt").exists()
