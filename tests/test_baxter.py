"""The Baxter covering task: generator (eaip_torch.data.baxter) and evaluation
(eaip_torch.baxter.task). Small configurations keep the whole file fast."""

import itertools
import math
import warnings
from pathlib import Path

import pytest
import torch
from conftest import tol

import eaip_torch as ep
from eaip_torch.baxter.task import (
    covering_success,
    evaluate_task,
    paired_models,
    robot_pose_loss,
    robot_poses,
    run_baxter_task,
)
from eaip_torch.data.baxter import (
    baxter_experiment_data,
    make_baxter_data,
    to_experiment_data,
)
from eaip_torch.experiment import evaluate
from eaip_torch.kinematics import BASE_HEIGHT, BaxterLeftArm

SMALL = dict(n_per_object=3, length=100, n_novel_per_object=2, progress=False)


@pytest.fixture(scope="module")
def small():
    return make_baxter_data(seed=0, **SMALL)


@pytest.fixture(scope="module")
def small_results(small):
    model = ep.EnvironmentAdaptiveIP(observed_dofs=list(range(6)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # limit warnings are checked in their own test
        return evaluate_task(model, small)


def _raw_joints(raw):
    return raw[:, 6:]


def test_shapes_and_names(small):
    assert small.train.human.shape == (9, 100, 6)
    assert small.train.robot.shape == (9, 100, 7)
    assert small.novel.env.flatten().tolist() == [1.0, 1.0]
    assert small.labels_train == ["stool"] * 3 + ["chair"] * 3 + ["cabinet"] * 3
    lengths = small.lengths_train
    assert bool(((lengths >= 120) & (lengths <= 180)).all())
    assert [len(r) for r in small.raw_train] == lengths.long().tolist()
    # (L - 1) / 30 s, computed here and by the generator: one rounding each (measured 0)
    want = ((lengths - 1) / 30.0).tolist()
    assert small.train.durations.tolist() == pytest.approx(want, rel=tol(size=2), abs=0)


def test_demonstrations_cover_every_object_within_limits(small):
    arm = BaxterLeftArm()
    raws = [*zip(small.raw_train, small.labels_train), *zip(small.raw_novel, small.labels_novel)]
    for raw, label in raws:
        q = _raw_joints(raw)
        report = arm.check_limits(q, 1.0 / 30.0)
        assert bool(report.ok), label
        assert float(report.max_velocity_ratio) < 1.0
        geom = small.objects[label]
        cover = covering_success(arm.forward_kinematics(q).position, geom)
        assert cover.success, (label, cover)
        # the designed margin: 8-15 cm over the top, ending 5-10 cm below it
        assert 0.07 <= cover.min_clearance <= 0.16
        assert geom.height - 0.11 <= cover.end_height <= geom.height - 0.04


def test_early_frames_say_little_about_the_height(small):
    # the first 50 frames (1.5 s) stay in the settling phase: hand heights do not separate
    # the objects (as the paper's partner's did not)
    early = {}
    for raw, label in zip(small.raw_train, small.labels_train):
        early.setdefault(label, []).append(float(raw[:50, [2, 5]].mean()) + BASE_HEIGHT)
    means = {k: sum(v) / len(v) for k, v in early.items()}
    assert max(means.values()) - min(means.values()) < 0.08
    # while the full demonstrations peak with the object
    peaks = {
        label: float(raw[:, [2, 5]].max()) + BASE_HEIGHT
        for raw, label in zip(small.raw_train, small.labels_train)
    }
    assert peaks["cabinet"] > peaks["stool"] + 0.05


def test_deterministic_for_a_seed():
    kw = dict(n_per_object=1, length=50, n_novel_per_object=1, duration=(4.0, 4.5), progress=False)
    a, b = make_baxter_data(seed=7, **kw), make_baxter_data(seed=7, **kw)
    assert torch.equal(a.train.human, b.train.human)
    assert torch.equal(a.train.robot, b.train.robot)
    assert torch.equal(a.raw_novel[0], b.raw_novel[0])
    other = make_baxter_data(seed=8, **kw)
    assert not torch.equal(other.train.human, a.train.human)


def test_pose_space_matches_forward_kinematics():
    kw = dict(
        n_per_object=1,
        length=60,
        n_novel_per_object=1,
        noise_std=0.0,
        duration=(4.0, 4.5),
        progress=False,
    )
    joints = make_baxter_data(seed=2, **kw)
    pose = make_baxter_data(seed=2, robot_space="pose", **kw)
    assert pose.train.robot.shape == (3, 60, 6)
    assert pose.train.robot_names[:3] == ["gripper_x", "gripper_y", "gripper_z"]
    p_j, r_j = robot_poses(joints.train.robot, "joints")
    p_p, r_p = robot_poses(pose.train.robot, "pose")
    # resampling in joint space vs in pose space: an interpolation difference, not rounding.
    # FK of interpolated angles leaves the chord of the FK'd raw frames by at most |D2 p| / 8
    # (D2: the raw frames' second difference; 1.2 mm here); the bounds are of that order, in
    # m and in rotation entries (measured 0.1 mm and 1.4e-4)
    assert float((p_j - p_p).norm(dim=-1).max()) < 2e-3
    assert float((r_j - r_p).abs().max()) < 1e-2
    assert torch.equal(pose.train.human, joints.train.human)


def test_eaip_peak_follows_the_height_and_beats_ip(small_results):
    summary = {(r["model"], r["object"]): r for r in small_results.summary()}
    heights = [0.75, 0.80, 0.90, 1.00]
    names = ["stool", "chair", "cabinet", "raised_cabinet"]
    eaip_peaks = [summary[("eaip", n)]["peak_height"] for n in names]
    # the EaIP's predicted peak rises with the object, the novel 1.00 m object included
    assert all(b > a for a, b in itertools.pairwise(eaip_peaks)), eaip_peaks
    for h, p in zip(heights, eaip_peaks):
        assert h + 0.02 < p < h + 0.25
    ip_novel = summary[("ip", "raised_cabinet")]["success"]
    eaip_novel = summary[("eaip", "raised_cabinet")]["success"]
    assert eaip_novel >= ip_novel
    assert eaip_novel == 1.0
    # and the EaIP is closer to the held-out demonstrations overall
    loo = {r["model"]: r for r in small_results.summary() if r["object"] == "all"}
    assert summary[("eaip", "stool")]["position_rmse"] < summary[("ip", "stool")]["position_rmse"]
    assert loo["eaip"]["split"] in ("loo", "novel")


def test_rows_hold_every_metric(small_results):
    rows = small_results.rows
    assert len(rows) == 2 * (9 + 2)
    for r in rows:
        for k in (
            "position_rmse",
            "orientation_error",
            "peak_height",
            "min_clearance",
            "max_velocity_ratio",
        ):
            assert math.isfinite(r[k]), k
        assert isinstance(r["success"], bool)
        # measured, over the 22 rows: position RMSE 0.040 ... 0.168 m (held-out demos up to
        # 0.141, the novel object up to 0.168), orientation error 0.007 ... 0.074
        assert r["position_rmse"] < 0.25
        assert r["orientation_error"] < 0.12
    loo = [r["position_rmse"] for r in rows if r["split"] == "loo"]
    assert sum(loo) / len(loo) < 0.1  # measured 0.068 m


def test_end_to_end_train_evaluate_and_write(tmp_path):
    data = baxter_experiment_data(
        seed=3, n_per_object=2, length=80, n_novel_per_object=1, n_test_per_object=1, progress=False
    )
    assert data.observed_dofs == [0, 1, 2, 3, 4, 5]
    assert data.train.demos.shape == (6, 80, 13)
    assert data.test.demos.shape == (3, 80, 13)
    assert data.extras["clean_test"].shape == (3, 80, 13)
    model = ep.EnvironmentAdaptiveIP(observed_dofs=data.observed_dofs)
    model.fit(data.train.demos, data.train.env, lengths=data.train.lengths)
    rows = evaluate(model, data, [25, 50], split="test")
    assert [r["observed"] for r in rows] == [25, 50]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = run_baxter_task(model, data, tmp_path, leave_one_out=False)
    assert {r["split"] for r in res.rows} == {"novel"}
    for name in (
        "task_rows.csv",
        "task_summary.json",
        "peak_table.txt",
        "fig6_training_data.png",
        "fig7_predictions.png",
    ):
        assert (tmp_path / name).stat().st_size > 0, name
    assert "raised_cabinet *" in (tmp_path / "peak_table.txt").read_text()


def test_pose_space_evaluation_runs_ik(tmp_path):
    data = make_baxter_data(
        seed=4, n_per_object=2, length=60, n_novel_per_object=1, robot_space="pose", progress=False
    )
    model = ep.EnvironmentAdaptiveIP(observed_dofs=list(range(6)), n_basis=12)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = evaluate_task(model, data, leave_one_out=False)
    assert len(res.rows) == 2
    # the predicted poses are solved by IK within the arm's reach (measured: both reachable,
    # position RMSE 0.119 m, orientation error 0.031)
    assert all(r["reachable"] is True for r in res.rows)
    assert all(r["position_rmse"] < 0.18 for r in res.rows)
    assert all(r["orientation_error"] < 0.05 for r in res.rows)


@pytest.mark.numeric
def test_pose_loss_is_differentiable(small):
    demos = small.train.demos()[:2]
    pred = demos + 0.01 * torch.randn(demos.shape, generator=torch.Generator().manual_seed(0))
    pred = pred.requires_grad_(True)
    loss = robot_pose_loss(pred, demos)
    loss.backward()
    assert loss.item() > 0
    assert torch.isfinite(pred.grad).all()
    assert float(pred.grad[..., 6:].abs().sum()) > 0
    assert float(pred.grad[..., :6].abs().sum()) == 0  # the hands do not enter the loss
    zero = robot_pose_loss(demos, demos)
    # |p - p|^2 is 0 and 3 - tr(R^T R) rounds by 3 eps (2 x 80 + 9): FK's ~20 products of 4 x 4
    # matrices, as in test_kinematics, times the weight 0.01 (measured 2.3e-18)
    assert zero.item() == pytest.approx(0.0, abs=0.01 * 3 * tol(size=2 * 80 + 9))
    per = robot_pose_loss(pred.detach(), demos, reduction="none")
    assert per.shape == (2,)


def test_limit_violations_are_flagged_and_clamped(small):
    model = ep.InteractionPrimitive(observed_dofs=list(range(6)))
    data = make_baxter_data(seed=0, n_per_object=2, length=60, n_novel_per_object=1, progress=False)
    # push the demonstrations' shoulder joint s1 beyond its upper limit (1.047 rad)
    data.train.robot[..., 1] += 1.5
    data.novel.robot[..., 1] += 1.5
    with pytest.warns(UserWarning, match="violates the arm's limits"):
        flagged = evaluate_task(model, data, models=("ip",), leave_one_out=False)
    assert flagged.rows[0]["position_limit_violation"]
    assert not flagged.rows[0]["clamped"]
    with pytest.warns(UserWarning, match="clamped"):
        clamped = evaluate_task(model, data, models=("ip",), leave_one_out=False, clamp=True)
    assert clamped.rows[0]["clamped"]


@pytest.mark.numeric
def test_covering_success_definition(small):
    geom = small.objects["cabinet"]
    near, far = geom.y_range
    top = geom.top_z
    y = torch.linspace(near - 0.2, far + 0.15, 50)

    def path(z):
        return torch.stack([torch.full_like(y, 0.7), y, z], -1)

    high = torch.where((y > near - 0.05) & (y < far + 0.05), top + 0.10, top - 0.08)
    assert covering_success(path(high), geom).success
    low = high.clone()
    low[(y > near + 0.1) & (y < near + 0.15)] = top + 0.01  # dips within 2 cm of the top
    res = covering_success(path(low), geom)
    assert not res.success and not res.clears and res.ends_past
    # the path is float32: top + 0.01 rounded there, and the height above the top once more
    # (measured 4.5e-10 against 9.5e-7)
    clear_tol = tol(torch.float32, size=2) * (abs(top) + 0.01)
    assert res.min_clearance == pytest.approx(0.01, abs=clear_tol)
    short = path(high)[:30]  # stops over the object
    assert not covering_success(short, geom).ends_past
    stays_high = high.clone()
    stays_high[-5:] = top + 0.10
    assert not covering_success(path(stays_high), geom).ends_low


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"n_per_object": 0}, "n_per_object"),
        ({"n_per_object": 1.5}, "n_per_object"),
        ({"objects": {"tower": 3.0}}, "objects"),
        ({"objects": {}}, "objects"),
        ({"novel": {"stool": 0.75}}, "novel"),
        ({"length": 5}, "length"),
        ({"noise_std": -0.01}, "noise_std"),
        ({"noise_std": float("nan")}, "noise_std"),
        ({"robot_space": "quaternion"}, "robot_space"),
        ({"duration": (6.0, 4.0)}, "duration"),
        ({"n_novel_per_object": -1}, "n_novel_per_object"),
    ],
)
def test_bad_config_raises_value_error_naming_it(kwargs, name):
    with pytest.raises(ValueError, match=name):
        make_baxter_data(progress=False, **kwargs)


def test_bad_evaluation_arguments(small):
    model = ep.EnvironmentAdaptiveIP(observed_dofs=list(range(6)))
    with pytest.raises(ValueError, match="n_observed"):
        evaluate_task(model, small, n_observed=500)
    with pytest.raises(ValueError, match="models"):
        evaluate_task(model, small, models=("dmp",))
    with pytest.raises(ValueError, match="min_clearance"):
        covering_success(torch.zeros(5, 3), small.objects["stool"], min_clearance=-1.0)
    with pytest.raises(ValueError, match="robot_space"):
        robot_poses(torch.zeros(3, 7), "euler")


def test_paired_models_share_settings():
    model = ep.EnvironmentAdaptiveIP(observed_dofs=[0, 1], n_basis=11, env_ridge=0.5)
    pair = paired_models(model)
    assert type(pair["ip"]) is ep.InteractionPrimitive
    assert pair["ip"].config["n_basis"] == 11
    assert pair["eaip"].config["env_likelihood"]["ridge"] == 0.5


def test_hydra_configs_compose_and_instantiate():
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    conf = Path(__file__).resolve().parents[1] / "eaip_torch" / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(
            config_name="config",
            overrides=[
                "data=baxter",
                "experiment=paper_baxter",
                "data.n_per_object=1",
                "data.length=40",
                "data.n_novel_per_object=0",
                "data.n_test_per_object=0",
                "data.progress=false",
            ],
        )
    assert cfg.task._target_ == "eaip_torch.baxter.task.run_baxter_task"
    data = instantiate(cfg.data)
    assert data.name == "baxter"
    assert data.train.demos.shape == (3, 40, 13)
    assert data.extras["test_is_train"]


def test_experiment_data_in_pose_space_has_a_peak_dof():
    data = to_experiment_data(
        make_baxter_data(
            seed=5,
            n_per_object=1,
            length=40,
            n_novel_per_object=0,
            robot_space="pose",
            progress=False,
        )
    )
    assert data.dof_names[data.peak_dof] == "gripper_z"
