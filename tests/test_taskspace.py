"""Task-space (gripper) via-points on Baxter: eaip_torch.kinematics.gripper_via_points and the
Baxter task's gripper_via (issue 11 part 3). One EaIP of the paper's size (15 demonstrations of
T = 200 steps) is fitted once for the module."""

import math
import warnings

import pytest
import torch
from conftest import fd_tol, tol

import eaip_torch as ep
from eaip_torch.baxter.task import (
    GripperVia,
    covering_success,
    fig_gripper_via,
    gripper_via_table,
    run_baxter_task,
)
from eaip_torch.data.baxter import make_baxter_data
from eaip_torch.evidence import information
from eaip_torch.kinematics import BaxterLeftArm, gripper_via_points

ARM = BaxterLeftArm()
ROBOT = list(range(6, 13))


@pytest.fixture(scope="module")
def small():
    return make_baxter_data(seed=0, n_novel_per_object=1, progress=False)


@pytest.fixture(scope="module")
def model(small):
    # noise_var given: the results below depend on it
    m = ep.EnvironmentAdaptiveIP(observed_dofs=list(range(6)), noise_var=1e-2)
    return m.fit(small.train.demos(), small.train.env, lengths=small.lengths_train)


@pytest.fixture(scope="module")
def pred(small, model):
    return model.predict(small.raw_novel[0][:50, :6], env=torch.tensor([1.0], dtype=torch.float64))


def gripper(prediction, step):
    return ARM.forward_kinematics(prediction.mean[..., step, 6:]).position


def test_position_jacobian_matches_central_differences():
    q = ARM.sample_configurations((2, 3), generator=torch.Generator().manual_seed(0))
    p, jac = ARM.position_jacobian(q)
    assert p.dtype == jac.dtype == torch.float64
    assert p.shape == (2, 3, 3) and jac.shape == (2, 3, 3, 7)
    # the same chain of 7 joints' transforms (measured 0)
    atol = tol(torch.float64, size=7) * float(p.abs().max())
    torch.testing.assert_close(p, ARM.forward_kinematics(q).position, rtol=0, atol=atol)
    h = 1e-6
    eye = torch.eye(7, dtype=torch.float64) * h
    plus = ARM.forward_kinematics(q[..., None, :] + eye).position  # (2, 3, 7, 3)
    minus = ARM.forward_kinematics(q[..., None, :] - eye).position
    numeric = ((plus - minus) / (2 * h)).transpose(-1, -2)
    # central differences: the position's rounding (7 links' terms, eps 7 |p|) over the
    # step; the h^2 truncation (~1e-12 m) is far below (measured 1.9e-10: margin > 1e3)
    atol = fd_tol(h, 7 * float(p.abs().max()), 1.0)
    torch.testing.assert_close(jac, numeric, rtol=0, atol=atol)


def _next_step(original, result, step, target, noise_std):
    """The joint angles' move (7,) at ``step`` of one more Gauss-Newton step on the MAP
    objective 1/2 |z - m0|^2_C0 + 1/2 |target - FK(q(z))|^2 / noise^2 (m0, C0 the original
    prediction's latent posterior) from the result's latent mean z: the original conditioned
    on FK linearised at z (the arm's own position Jacobian), whose mean is z - H^-1 g, g the
    objective's gradient at z and H = C0 + J^T J / noise^2."""
    offset, rows = original.positions_affine([step])
    z = result.prediction.latent_mean[0]
    rows_q = rows[0, 0, 6:]
    q = offset[0, 0, 6:] + rows_q @ z
    _, jac = ARM.position_jacobian(q)
    jac_z = jac @ rows_q  # (3, r)
    # the linearised term's data: FK(q(z')) ~ FK(q(z)) + J (z' - z)
    resid = target - ARM.forward_kinematics(q).position + jac_z @ z
    noise = torch.tensor(noise_std**2, dtype=torch.float64)
    info = information(jac_z.unsqueeze(0), resid.unsqueeze(0), noise)
    return rows_q @ (original.condition_on(info).latent_mean[0] - z)


def test_cartesian_via_point_is_hit_within_1cm(pred):
    step = 140
    target = gripper(pred, step) + torch.tensor([0.0, 0.03, 0.02], dtype=torch.float64)
    before = pred.mean.clone()
    res = gripper_via_points(pred, step, target)
    hit = (gripper(res.prediction, step) - target).norm()
    assert bool(res.converged) and bool(res.settled)
    # within gripper_via_points' documented default tolerance, 0.01 m (measured 1e-6 m in 4
    # rounds)
    assert float(hit) < 0.01
    # distances between positions of ~1 m: eps 7 of the positions' size
    atol = tol(torch.float64, size=7) * float(target.abs().max())
    assert float(res.error[0]) == pytest.approx(float(hit), abs=atol)
    assert float(res.error_before[0]) == pytest.approx(math.hypot(0.03, 0.02), abs=atol)
    assert 1 < int(res.iterations) < 20
    # the fixed point is the MAP estimate: one more Gauss-Newton step from it moves no joint
    # by more than the iteration's settled criterion, step_tolerance (1e-6 rad by default;
    # measured 2.7e-10 rad; from the first linearisation's point it is 3.1e-3)
    assert float(_next_step(pred, res, step, target, 1e-5).abs().max()) <= 1e-6
    # the original prediction is left as it was
    assert torch.equal(pred.mean, before)


def test_several_targets_and_a_batch_equal_single_calls(small, model, pred):
    steps = [80, -1]
    targets = torch.stack([gripper(pred, s) for s in steps]) + torch.tensor(
        [[0.0, 0.0, 0.02], [0.0, 0.02, 0.0]], dtype=torch.float64
    )
    res = gripper_via_points(pred, steps, targets, tolerance=0.005)
    assert res.error.shape == (2,) and bool(res.converged)
    assert float(res.error.max()) < 0.005
    env = torch.tensor([[1.0], [0.8]], dtype=torch.float64)
    obs = torch.stack([small.raw_novel[0][:50, :6], small.raw_train[3][:50, :6]])
    batch = model.predict(obs, env=env)
    tb = torch.stack([targets, targets - torch.tensor([0.0, 0.01, 0.0], dtype=torch.float64)])
    rb = gripper_via_points(batch, steps, tb)
    assert rb.error.shape == (2, 2) and rb.converged.shape == (2,)
    for i in range(2):
        one = model.predict(obs[i], env=env[i])
        ri = gripper_via_points(one, steps, tb[i])
        # the same Gauss-Newton steps alone or in a batch, each solved with C = I + Lambda
        # (measured 1.9e-12 of the largest value)
        want = ri.prediction.mean
        n = want.shape[-2] * want.shape[-1]
        rel = tol(torch.float64, size=n, cond=float(ri.prediction.precision_condition.max()))
        torch.testing.assert_close(
            rb.prediction.mean[i], want, rtol=0, atol=rel * float(want.abs().max())
        )
        torch.testing.assert_close(rb.error[i], ri.error, rtol=0, atol=rel * float(tb.abs().max()))
        assert int(rb.iterations[i]) == int(ri.iterations)


def test_unreachable_target_is_reported_not_accepted(pred):
    # 3 m from the base: outside the arm's ~1.1 m reach
    far = torch.tensor([3.0, 0.5, 0.0], dtype=torch.float64)
    res = gripper_via_points(pred, -1, far, max_iterations=10)
    assert not bool(res.converged)
    assert float(res.error[0]) > 1.5  # measured 1.92 m, from 2.38 m
    assert math.isfinite(float(res.error[0]))
    # the result is the point the line search accepted, whose objective is never above the
    # prediction's own: its target error never grows (the last Gauss-Newton step, which the
    # search may have refused, came back instead: 2.41 m before and 2.85 m after on one fit,
    # and 30 cm off growing to 1.57 m over 50 iterations)
    off = gripper(pred, -1) + torch.tensor([0.0, 0.3, 0.0], dtype=torch.float64)
    for target in (far, off):
        for it in (1, 3, 10, 30):
            res = gripper_via_points(pred, -1, target, max_iterations=it)
            assert float(res.error[0]) <= float(res.error_before[0])
    # two targets 10 cm apart at one step cannot both be hit (their distances add up to at
    # least 10 cm): the iteration settles on a compromise between them and says so
    p = gripper(pred, 120)
    two = torch.stack([p, p + torch.tensor([0.0, 0.1, 0.0], dtype=torch.float64)])
    res = gripper_via_points(pred, [120, 120], two, noise_std=1e-3)
    assert bool(res.settled) and not bool(res.converged)
    assert float(res.error.min()) > 0.03  # measured 4.85 and 5.15 cm
    assert float(res.error.sum()) < 0.105


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(steps=200), r"steps must lie in -200 \.\.\. 199"),
        (dict(steps=0), r"steps includes step 0"),
        (dict(steps=[]), r"steps must name at least one step"),
        (dict(targets=[0.1, 0.2]), r"targets must have shape \(1, 3\) or \(3,\)"),
        (dict(steps=[10, 20]), r"targets must have shape \(2, 3\)"),
        (dict(targets=[0.1, float("nan"), 0.2]), r"targets contains 1 NaN"),
        (dict(targets=[[[0.1, 0.2, 0.3]]]), r"targets must have shape .*unbatched prediction"),
        (dict(joint_dofs=[6, 7, 8]), r"joint_dofs must be 7 distinct DoF indices in \[0, 13\)"),
        (dict(joint_dofs=list(range(7, 14))), r"joint_dofs must be 7 distinct"),
        (dict(joint_dofs=6), r"joint_dofs must be 7 distinct"),
        (dict(noise_std=0.0), r"noise_std"),
        (dict(tolerance=-1.0), r"tolerance"),
        (dict(max_iterations=0), r"max_iterations"),
    ],
)
def test_bad_inputs_name_the_argument(pred, kwargs, match):
    args = dict(steps=-1, targets=[0.6, 0.6, 0.0]) | kwargs
    with pytest.raises(ValueError, match=match):
        gripper_via_points(pred, args.pop("steps"), args.pop("targets"), **args)


def test_a_prediction_is_required(pred):
    with pytest.raises(TypeError, match="prediction must be an eaip_torch Prediction"):
        gripper_via_points(pred.mean, -1, [0.6, 0.6, 0.0])


def test_a_batched_prediction_needs_batched_targets(small, model):
    obs = torch.stack([small.raw_novel[0][:50, :6]] * 2)
    batch = model.predict(obs, env=torch.tensor([[1.0], [1.0]], dtype=torch.float64))
    with pytest.raises(ValueError, match=r"targets must have shape \(2, 1, 3\).*B=2"):
        gripper_via_points(batch, [-1], [[0.6, 0.6, 0.0]])


def test_the_task_passes_the_point_and_still_covers(small, tmp_path):
    model = ep.EnvironmentAdaptiveIP(observed_dofs=list(range(6)), noise_var=1e-2)
    via = {"step": -1, "offset": [0.0, 0.05, 0.0]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # limit warnings: test_baxter
        res = run_baxter_task(
            model,
            small,
            tmp_path,
            models=["eaip"],
            leave_one_out=False,
            gripper_via=via,
            figures=False,  # Fig 6/7: test_baxter; the via figure is drawn below
        )
    (rec,) = res.records
    row = rec.row
    # within the documented default tolerance, 0.01 m (measured 5e-6 m)
    assert row["via_converged"] and row["via_error"] < 0.01
    # a distance between positions of ~1 m, off by the 0.05 m shift
    atol = tol(torch.float64, size=7) * float(rec.via_target.abs().max())
    assert row["via_error_before"] == pytest.approx(0.05, abs=atol)
    shift = torch.tensor([0.0, 0.05, 0.0], dtype=torch.float64)
    torch.testing.assert_close(rec.via_target, rec.gripper_pred[-1] + shift)
    dist = float((rec.gripper_via[-1] - rec.via_target).norm())
    assert dist == pytest.approx(row["via_error"], rel=0, abs=atol)  # as above
    cover = covering_success(rec.gripper_via, small.objects[rec.label])
    # still a covering motion: clears the top, ends past the far edge and low
    assert row["success"] and row["via_success"] and cover.success
    assert cover.min_clearance > 0.05 and cover.end_height < small.objects[rec.label].height
    table = (tmp_path / "gripper_via.txt").read_text()
    assert table.startswith(gripper_via_table(res).splitlines()[0])
    assert "raised_cabinet *" in table
    assert fig_gripper_via(res, small, tmp_path).stat().st_size > 0
    header = (tmp_path / "task_rows.csv").read_text().splitlines()[0].split(",")
    assert {"via_error", "via_converged", "via_iterations", "via_success"} <= set(header)


def test_gripper_via_config_is_checked():
    assert GripperVia.from_config(None) is None
    via = GripperVia.from_config({"step": 50, "position": [0.7, 0.6, -0.1]})
    assert via.position == (0.7, 0.6, -0.1) and via.offset == (0.0, 0.05, 0.0)
    with pytest.raises(ValueError, match=r"unknown keys \['stp'\]"):
        GripperVia.from_config({"stp": 3})
    with pytest.raises(ValueError, match=r"gripper_via.offset must be 3 finite numbers"):
        GripperVia.from_config({"offset": [0.0, 0.05]})
    with pytest.raises(ValueError, match=r"gripper_via.step must be an int"):
        GripperVia.from_config({"step": 0.5})


def test_hydra_experiment_holds_the_gripper_target(small, pred):
    from pathlib import Path

    from hydra import compose, initialize_config_dir

    conf = Path(__file__).resolve().parents[1] / "eaip_torch" / "conf"
    with initialize_config_dir(config_dir=str(conf), version_base="1.3"):
        cfg = compose(
            config_name="config",
            overrides=["data=baxter", "experiment=paper_baxter", "task.gripper_via.step=150"],
        )
    via = GripperVia.from_config(cfg.task.gripper_via)
    assert via == GripperVia(step=150)  # the config's other values are the defaults
    target, path, row = via.apply(pred, small.objects["raised_cabinet"], {})
    torch.testing.assert_close(target, gripper(pred, 150) + torch.tensor([0.0, 0.05, 0.0]).double())
    # hit within GripperVia's documented default tolerance, 0.01 m
    assert row["via_converged"] and float((path[150] - target).norm()) < 0.01


def test_in_pose_space_the_via_point_is_one_exact_conditioning():
    data = make_baxter_data(
        seed=4, n_per_object=2, length=60, n_novel_per_object=1, robot_space="pose", progress=False
    )
    m = ep.EnvironmentAdaptiveIP(observed_dofs=list(range(6)), n_basis=12, noise_var=1e-2)
    m.fit(data.train.demos(), data.train.env, lengths=data.lengths_train)
    pred = m.predict(data.raw_novel[0][:50, :6], env=torch.tensor([1.0], dtype=torch.float64))
    target, path, row = GripperVia().apply(pred, data.objects["raised_cabinet"], {}, "pose")
    torch.testing.assert_close(target, pred.mean[-1, 6:9] + torch.tensor([0.0, 0.05, 0.0]).double())
    assert row["via_converged"] and row["via_iterations"] == 1
    # the error the row reports, and within the module's documented promise
    # (kinematics.taskspace): each direction moves s^2 / (s^2 + noise_std^2) of the way, so a
    # spread s >= 0.1 mm leaves at most 1% of the 5 cm offset, 5e-4 m; twice that (measured
    # 1.5e-4 m). The distance: a norm of 3 differences of ~1 m
    atol = tol(torch.float64, size=3) * float(target.abs().max())
    assert float((path[-1] - target).norm()) == pytest.approx(row["via_error"], rel=0, abs=atol)
    assert row["via_error"] < 1e-3
    assert math.isnan(row["via_limit_excess"])
