"""The Hydra harness: configs compose, bad overrides fail early, train -> evaluate -> report."""

import json
from pathlib import Path

import pytest
from conftest import cli_in_process
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "eaip_torch" / "conf"
TINY = [
    "data.n_train_per_object=4",
    "data.n_test_per_object=2",
    "data.n_novel_per_object=1",
    "data.length=120",
    "eval.observed_lengths=[20,60]",
    "eval.main_length=60",
]


# in this process: the console script's own function, without a Python start per run
_run = cli_in_process


@pytest.mark.parametrize("model", ["ip", "eaip"])
@pytest.mark.parametrize("observe", ["full", "partial"])
def test_configs_compose(model, observe):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=[f"model={model}", f"data.observe={observe}"])
    assert cfg.model._target_.endswith("InteractionPrimitive" if model == "ip" else "AdaptiveIP")
    assert cfg.data.observe == observe
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        ev = compose("evaluate", overrides=["checkpoint=x.pt"])
    assert ev.checkpoint == "x.pt"


def test_train_evaluate_report_end_to_end(tmp_path):
    run = tmp_path / "run"
    out = _run("train.py", f"hydra.run.dir={run}", "data.observe=partial", *TINY)
    assert "DTW@60" in out.stdout
    for f in (
        "model.pt",
        "metrics.json",
        "metrics.csv",
        "fig2_data.png",
        "fig3_generalisation.png",
    ):
        assert (run / f).is_file(), f
    rows = json.loads((run / "metrics.json").read_text())["rows"]
    assert {r["observed"] for r in rows} == {20, 60}
    assert all(r["dtw_mean"] > 0 for r in rows)
    ev = tmp_path / "ev"
    _run(
        "evaluate.py",
        f"checkpoint={run / 'model.pt'}",
        f"hydra.run.dir={ev}",
        "eval.observed_lengths=[20,60]",
        "eval.main_length=60",
    )
    again = json.loads((ev / "metrics.json").read_text())["rows"]
    assert [r["dtw_mean"] for r in again] == pytest.approx([r["dtw_mean"] for r in rows])
    # the run's folder given as the checkpoint: named a folder, with the way to its model.pt
    proc = _run("evaluate.py", f"checkpoint={run}", f"hydra.run.dir={ev}2", check=False)
    assert proc.returncode == 2 and f"checkpoint {run} is a folder" in proc.stderr, proc.stderr


def test_two_job_multirun_and_report(tmp_path):
    sweep = tmp_path / "sweep"
    _run(
        "train.py",
        "-m",
        f"hydra.sweep.dir={sweep}",
        "model=ip,eaip",
        "data.observe=partial",
        "model.obs_space=position",
        "data.noise_std=0.0",
        "eval.figures=false",
        *TINY,
    )
    jobs = [p for p in sweep.iterdir() if p.is_dir() and not p.name.startswith(".")]
    assert len(jobs) == 2
    # a job that failed (no metrics) is reported and loses nothing of the others
    (sweep / "99_broken").mkdir()
    (sweep / "99_broken" / "error.txt").write_text("Traceback ...\nValueError: boom")
    rep = _run("report.py", str(sweep), "--rank", "dtw_mean", "--at", "60")
    assert "99_broken (ValueError: boom)" in rep.stdout and "Jobs ranked by dtw_mean" in rep.stdout
    assert (sweep / "results.md").is_file() and (sweep / "fig4_position_noise0.png").is_file()
    csv_rows = (sweep / "results.csv").read_text().splitlines()
    assert len(csv_rows) > 4
    # a figure that cannot be written (a full disk): one line and exit 1, and no new tables
    # beside the old figures (the figures are written first)
    import eaip_torch.plotting as plotting

    def full(*args, **kw):
        raise OSError(28, "No space left on device")

    (sweep / "results.md").unlink()
    saved, plotting.fig4_accuracy = plotting.fig4_accuracy, full
    try:
        rep = _run("report.py", str(sweep), check=False)
    finally:
        plotting.fig4_accuracy = saved
    assert rep.returncode == 1 and "report: could not write the report:" in rep.stderr
    assert "Traceback" not in rep.stderr and not (sweep / "results.md").exists()


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("model.n_basis=-3", "config error: model: ValueError: n_basis must be >= 2, got -3"),
        ("data.observe=sideways", "data.observe"),
        ("model.noise_var=-1", "noise_var"),
        ("model=gaussian_process", "model"),
    ],
)
def test_bad_overrides_fail_clearly_before_work(tmp_path, override, message):
    proc = _run("train.py", f"hydra.run.dir={tmp_path / 'r'}", override, *TINY, check=False)
    assert proc.returncode != 0
    assert message in proc.stderr
    assert not (tmp_path / "r" / "model.pt").exists()


@pytest.mark.parametrize(
    ("override", "message"),
    [
        # the run's score is the DTW at main_length: once a NaN after the fit and the writes
        ("eval.main_length=30", "eval.main_length=30 must be one of eval.observed_lengths"),
        ("eval.figures=maybe", "eval.figures must be true or false, got str 'maybe'"),
    ],
)
def test_eval_settings_a_run_is_scored_by_fail_before_work(tmp_path, override, message):
    key = override.split("=", 1)[0]
    tiny = [o for o in TINY if not o.startswith(key)]
    proc = _run("train.py", f"hydra.run.dir={tmp_path / 'r'}", override, *tiny, check=False)
    assert proc.returncode == 2, proc.stderr
    assert f"config error: {message}" in proc.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("learner.lr=-1", "learner.lr must be a finite learning rate > 0, got -1"),
        ("learner.objective=foo", "learner.objective must be one of ['nll', 'mse', 'pose']"),
        ("learner.learn=[bogus]", "learner.learn must be a list of"),
        ("trainer.max_epochs=abc", "trainer.max_epochs must be an int >= 0 (or -1: no limit)"),
    ],
)
def test_lightning_settings_fail_before_the_trainer_starts(tmp_path, override, message):
    """trainer=lightning: a negative learning rate was a 44-line traceback from the
    optimiser, max_epochs=abc a bare AssertionError from Lightning's loop; each is a config
    error naming the key, exit 2, and no run folder left."""
    run = tmp_path / "r"
    proc = _run(
        "train.py", "trainer=lightning", f"hydra.run.dir={run}", override, *TINY, check=False
    )
    assert proc.returncode == 2, proc.stderr
    assert f"config error: {message}" in proc.stderr and "Traceback" not in proc.stderr
    assert not run.exists()


def test_paper_claims_direction_on_default_seed():
    """EaIP's partial-observation error at 300 steps is well below IP's (claim 2)."""
    import eaip_torch as ep
    from eaip_torch.experiment import evaluate, fit_model, toy_experiment_data

    data = toy_experiment_data(observe="partial")
    res = {}
    for cls in (ep.InteractionPrimitive, ep.EnvironmentAdaptiveIP):
        m = fit_model(cls(observed_dofs=data.observed_dofs), data)
        res[cls.uses_env] = evaluate(m, data, [300])[0]["dtw_mean"]
    assert res[True] < 0.5 * res[False], res


def test_a_failing_job_does_not_stop_the_sweep(tmp_path):
    """eval.main_length=2 makes the second job a config error; the first job's results stay."""
    sweep = tmp_path / "sweep"
    tiny = [o for o in TINY if not o.startswith("eval.main_length")]
    proc = _run(
        "train.py",
        "-m",
        f"hydra.sweep.dir={sweep}",
        "eval.main_length=60,2",
        "eval.figures=false",
        "model=eaip",
        *tiny,
        check=False,
    )
    assert proc.returncode == 1 and "job 1 (eval.main_length=2)" in proc.stderr, proc.stderr
    done = [p for p in sweep.iterdir() if (p / "metrics.json").is_file()]
    failed = [p for p in sweep.iterdir() if (p / "error.txt").is_file()]
    assert len(done) == 1 and len(failed) == 1
    assert "eval.main_length must be >= 3" in (failed[0] / "error.txt").read_text()
    # a job whose folder holds results of an earlier run but whose last run failed (it left
    # error.txt) is failed for the report, and nothing of it is aggregated
    (failed[0] / "metrics.json").write_bytes((done[0] / "metrics.json").read_bytes())
    rep = _run("report.py", sweep, "--no-figures", check=False)
    assert "1 finished, 1 failed" in rep.stdout + rep.stderr, rep.stdout + rep.stderr


def test_sweep_folders_take_paths_and_long_override_lists(tmp_path):
    """A "/" in an override (a data.path) made nested job folders that the report could not
    find, and a dozen overrides a name longer than a file name may be: each job's folder is
    its number and its overrides, "/" replaced, a long list cut to its start and a hash."""
    sweep = tmp_path / "sweep"
    proc = _run(
        "train.py",
        "-m",
        f"hydra.sweep.dir={sweep}",
        "model=ip,eaip",
        "eval.figures=false",
        f"+note={tmp_path}/a/b",
        "+zz=" + "x" * 300,
        *TINY,
    )
    assert proc.returncode == 0, proc.stderr
    jobs = sorted(p for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert len(jobs) == 2 and all((j / "metrics.json").is_file() for j in jobs)
    assert all(len(j.name.encode()) <= 255 and "_a_b," in j.name for j in jobs)
    rep = _run("report.py", sweep, "--no-figures")
    assert "2 finished, 0 failed" in rep.stdout, rep.stdout


def test_npz_recordings_train_through_hydra(tmp_path):
    """A user's own demonstrations in the NPZ schema train and evaluate through Hydra."""
    import torch

    from eaip_torch.data import Recording, save_npz

    g = torch.Generator().manual_seed(0)
    s, t = 8, 60
    time = torch.linspace(0, 1, t, dtype=torch.float64)
    height = torch.linspace(0.7, 1.0, s, dtype=torch.float64)
    bump = torch.sin(torch.pi * time) ** 2
    human = torch.stack([time.expand(s, t), height[:, None] * bump], -1)
    human = human + 0.01 * torch.randn(s, t, 2, dtype=torch.float64, generator=g)
    robot = (height[:, None] * bump + 0.1).unsqueeze(-1)
    rec = Recording(
        human=human,
        robot=robot,
        env=height[:, None],
        dt=0.1,
        human_names=["hx", "hz"],
        robot_names=["rz"],
        env_names=["height"],
        durations=torch.full((s,), 5.9, dtype=torch.float64),
    )
    path = save_npz(rec, tmp_path / "demos.npz")
    run = tmp_path / "run"
    _run(
        "train.py",
        "data=npz",
        f"data.path={path}",
        f"hydra.run.dir={run}",
        "eval.observed_lengths=[20,40]",
        "eval.main_length=40",
        "model.n_basis=10",
    )
    rows = json.loads((run / "metrics.json").read_text())["rows"]
    assert [r["observed"] for r in rows] == [20, 40]
    proc = _run("train.py", "data=npz", f"hydra.run.dir={tmp_path / 'bad'}", check=False)
    # the path left unset (???) is a config error naming it, not a traceback
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "config error: data: MissingMandatoryValue: Missing mandatory value: data.path" in (
        proc.stderr
    )


def test_console_evaluate_takes_a_sweep_jobs_checkpoint_path_as_it_is(tmp_path):
    # the ``eaip-evaluate`` entry point's function (eaip_torch.cli.run_evaluate), not the module's
    # main: a sweep job's folder name holds "=" and ",", which Hydra's grammar would parse as a
    # sweep
    path = tmp_path / "0_model=ip,data.observe=full" / "model.pt"
    proc = _run("evaluate", f"checkpoint={path}", f"hydra.run.dir={tmp_path}/run", check=False)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert f"checkpoint {path} does not exist" in out, out
    assert "override_grammar" not in out


def test_toy_data_without_novel_movements_has_no_novel_split():
    from eaip_torch.experiment import toy_experiment_data

    d = toy_experiment_data(n_train_per_object=3, n_test_per_object=1, n_novel_per_object=0)
    assert d.novel is None and d.extras["novel_objects"] == {}
    noisy = toy_experiment_data(
        n_train_per_object=3, n_test_per_object=1, noise_std=3.0, n_novel_per_object=0
    )
    assert noisy.novel is None and "clean_novel" not in noisy.extras
    assert toy_experiment_data(n_train_per_object=3, n_test_per_object=1).novel.demos.shape[0] == 10
    with pytest.raises(ValueError, match="n_novel_per_object must be >= 0"):
        toy_experiment_data(n_novel_per_object=-1)


@pytest.mark.parametrize("seed", [-1, 2.5, True])
def test_data_builders_name_a_bad_seed(seed):
    from eaip_torch.experiment import toy_experiment_data

    with pytest.raises((TypeError, ValueError), match=r"seed must be"):
        toy_experiment_data(seed=seed, n_train_per_object=2, n_test_per_object=1, length=30)


def test_report_help_shows_no_rest_markup(capsys):
    from eaip_torch.cli.report import main as report

    with pytest.raises(SystemExit) as done:
        report(["--help"])
    assert done.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: eaip-report") and "eaip-report: aggregate a sweep" in out
    assert "``" not in out


def test_a_second_evaluate_in_one_process_forgets_the_first_ones_checkpoint(tmp_path):
    """Each call of the ``eaip-evaluate`` function reads only its own ``checkpoint=``: a second
    call in the same process (a notebook, a test session) that gives none must not evaluate the
    first call's path."""
    first = tmp_path / "first" / "model.pt"
    proc = cli_in_process(
        "evaluate", f"checkpoint={first}", f"hydra.run.dir={tmp_path}/a", check=False
    )
    assert (
        proc.returncode != 0 and f"checkpoint {first} does not exist" in proc.stdout + proc.stderr
    )
    proc = cli_in_process("evaluate", f"hydra.run.dir={tmp_path}/b", check=False)
    out = proc.stdout + proc.stderr
    assert proc.returncode != 0
    assert str(first) not in out, out


def test_report_tables_name_each_job_that_shares_a_condition():
    """A sweep over another setting (model.n_basis=6,12) gives two jobs of one model,
    observation, space and noise: the tables keep one line per job, named by it (the last
    job's line used to stand alone); coverage is read where the header says."""
    from eaip_torch.cli.report import accuracy_table, robustness_table

    def row(job, observed, dtw):
        return {
            "job": job, "model": "eaip", "observe": "full", "obs_space": "position",
            "noise_std": 0.0, "split": "test", "observed": observed, "dtw_mean": dtw,
            "dtw_std": 1.0, "coverage95": 0.9 if observed == 50 else 0.5, "phase_error": 0.01,
        }  # fmt: skip

    rows = [row("0_model.n_basis=6", n, 400.0 + n) for n in (20, 50)]
    rows += [row("1_model.n_basis=12", n, 100.0 + n) for n in (20, 50)]
    acc = accuracy_table(rows)
    assert "| coverage95 @50 |" in acc  # no t*=100 row: the last length, and its coverage
    assert "| EaIP | full (job 0_model.n_basis=6) | 420 ± 1 | 450 ± 1 | 0.90 |" in acc
    assert "| EaIP | full (job 1_model.n_basis=12) | 120 ± 1 | 150 ± 1 | 0.90 |" in acc
    rob = robustness_table(rows, at=50)
    assert rob.count("(job ") == 2 and "450 ± 1" in rob and "150 ± 1" in rob
    one = accuracy_table(rows[2:])  # one job: the plain label
    assert "| EaIP | full | 120 ± 1 | 150 ± 1 | 0.90 |" in one
