"""StreamingPredictor: standing via-points and the robot's own measured state (issue 11)."""

import copy

import pytest
import torch
from conftest import tol

import eaip_torch as ep
from eaip_torch.bench.problems import synthetic_problem
from eaip_torch.streaming import StreamingPredictor


@pytest.fixture(scope="module")
def arm():
    """A small arm problem: 3 partner DoFs, 4 robot DoFs, an environment value."""
    prob = synthetic_problem(s=10, t=120, n_human=3, n_robot=4, n_test=2, seed=4)
    m = ep.EnvironmentAdaptiveIP(list(range(3)), n_basis=10, noise_var=1e-3)
    m.fit(
        torch.as_tensor(prob["demos"]),
        torch.as_tensor(prob["env"]),
        lengths=torch.as_tensor(prob["lengths"]),
    )
    test = torch.as_tensor(prob["test"][0])  # (180, 7): a slower partner, and its robot
    return m, test, torch.as_tensor(prob["test_env"][0])


def _close(a, b):
    """Two routes to one conditioned prediction: eps T N cond(C) (b's C = I + Lambda) with
    the margin, of the values' size."""
    n = b.mean.shape[-2] * b.mean.shape[-1]
    rel = tol(torch.float64, size=n, cond=float(b.precision_condition.max()))
    torch.testing.assert_close(a.mean, b.mean, rtol=0, atol=rel * float(b.mean.abs().max()))
    torch.testing.assert_close(a.std, b.std, rtol=0, atol=rel * float(b.std.max()))


def test_standing_via_equals_conditioning_the_stream_prediction(arm):
    m, test, env = arm
    steps, vals = [60, -1], test[[90, -1], 3:5]  # two robot DoFs at two steps
    with_via = StreamingPredictor(m, env=env)
    h = with_via.add_via(steps, vals, dofs=[3, 4])
    plain = StreamingPredictor(m, env=env)
    for f in test[:40, :3]:
        with_via.observe(f)
        plain.observe(f)
    _close(with_via.predict(), plain.predict().condition(steps, vals, dofs=[3, 4]))
    assert list(with_via.via_points) == [h]
    torch.testing.assert_close(with_via.via_points[h][2], vals)


def test_vias_added_and_removed_between_frames(arm):
    m, test, env = arm
    sp, plain = StreamingPredictor(m, env=env), StreamingPredictor(m, env=env)
    h = None
    for k, f in enumerate(test[:30, :3]):
        if k == 5:
            h = sp.add_via(50, test[75, 3:])
        if k == 12:
            before = sp.predict()
            sp.remove_via(h)
            after = sp.predict()
            assert not torch.equal(before.mean, after.mean)
        sp.observe(f)
        plain.observe(f)
        if k == 8:  # standing: the prediction passes through it whatever frames arrive
            p = sp.predict()
            assert (p.mean[50, 3:] - test[75, 3:]).abs().max() < 1e-3 * m.scale[3:].max()
    _close(sp.predict(), plain.predict())
    sp.add_via(50, test[75, 3:])
    sp.clear_vias()
    _close(sp.predict(), plain.predict())


@pytest.mark.parametrize("kappa", [None, 5.0])
def test_robot_state_is_the_executed_prefix(arm, kappa):
    """The measured state sets the robot's start at frame 0 and is position evidence at each
    later frame's placement: the same as conditioning a stream without it, started there,
    up to the last frame's placement (from there on the robot's future continues from its
    last measured joints, whatever from_present says: test_present.py). Also with the
    frames' residual AR(1) (``kappa``), whose whitening pairs each frame with the previous
    one: the robot's rows are apart from it."""
    m, test, env = arm
    m = copy.deepcopy(m)
    m.from_present = False  # the observed DoFs' rollout from the start: evidence alone
    if kappa is not None:
        m.frame_correlation = kappa
    rd = [3, 4, 5, 6]
    sp = StreamingPredictor(m, env=env)
    assert sp.robot_dofs == rd
    placed, states = [], []
    for f in test[:45]:
        sp.observe(f[:3], robot=f[3:])
        placed.append(sp.last_placement)
        states.append(f[3:])
    start = test[0].clone()  # observed DoFs at their first frame, the robot where it was
    ref = StreamingPredictor(m, env=env, start=start)
    for f in test[:45]:
        ref.observe(f[:3])
    assert [placed[0]] == [0]
    keep = [k for k in range(1, 45) if placed[k] > 0]
    steps = [placed[k] for k in keep]
    vals = torch.stack([states[k] for k in keep])
    # several frames may sit at one step: one row each, as in the stream
    manual = ref.predict()
    for s_, v in zip(steps, vals, strict=True):
        manual = manual.condition(s_, v, noise_var=m.noise_var)
    got, last = sp.predict(), placed[-1]
    assert last > 30  # the evidence is compared over most of what was observed
    n = last * manual.mean.shape[-1]
    rel = tol(torch.float64, size=n, cond=float(manual.precision_condition.max()))
    for a, b in ((got.mean, manual.mean), (got.std, manual.std)):
        torch.testing.assert_close(a[:last], b[:last], rtol=0, atol=rel * float(b.abs().max()))
    # and the prediction starts where the robot was (to the start state's few operations)
    atol = tol(torch.float64, size=4) * float(test[0, 3:].abs().max())
    torch.testing.assert_close(sp.predict().mean[0, 3:], test[0, 3:], rtol=0, atol=atol)


def test_robot_state_improves_the_robot_prediction(arm):
    m, test, env = arm
    with_q, without = StreamingPredictor(m, env=env), StreamingPredictor(m, env=env)
    for f in test[:60]:
        with_q.observe(f[:3], robot=f[3:])
        without.observe(f[:3])
    truth = ep.resample(test, m.length)[:, 3:]  # the robot's movement on the model's time
    err_q = (with_q.predict().mean[:, 3:] - truth).abs().mean()
    err = (without.predict().mean[:, 3:] - truth).abs().mean()
    assert float(err_q) < float(err)


def test_bad_robot_states_and_vias_leave_the_state_unchanged(arm):
    m, test, env = arm
    sp = StreamingPredictor(m, env=env)
    sp.observe(test[0, :3], robot=test[0, 3:])
    before = sp.predict()
    with pytest.raises(ValueError, match=r"robot must have shape \(4,\)"):
        sp.observe(test[1, :3], robot=test[1, 3:5])
    with pytest.raises(ValueError, match="robot contains NaN or inf"):
        sp.observe(test[1, :3], robot=torch.full((4,), float("nan")))
    assert sp.n_frames == 1 and sp.predict() is before
    # the next good frame continues from the state before the refused ones: the stream that
    # never met them gives the same numbers, bit for bit
    clean = StreamingPredictor(m, env=env)
    clean.observe(test[0, :3], robot=test[0, 3:])
    for stream in (sp, clean):
        stream.observe(test[1, :3], robot=test[1, 3:])
    assert torch.equal(sp.predict().latent_mean, clean.predict().latent_mean)
    assert torch.equal(sp.predict().std, clean.predict().std)
    with pytest.raises(ValueError, match="steps must lie in"):
        sp.add_via([500], torch.zeros(1, 4))
    with pytest.raises(ValueError, match=r"values must have shape \(1, 2\)"):
        sp.add_via([10], torch.zeros(1, 4), dofs=[3, 4])
    with pytest.raises(ValueError, match="handle 7 names no standing via-point"):
        sp.remove_via(7)
    assert sp.via_points == {}
    with pytest.raises(ValueError, match=r"robot_dofs must lie in 0 \.\.\. 6"):
        StreamingPredictor(m, env=env, robot_dofs=[9])
    with pytest.raises(ValueError, match=r"robot_dofs must not include observed DoFs.*\[1\]"):
        StreamingPredictor(m, env=env, robot_dofs=[1, 4])
    with pytest.raises(ValueError, match="robot_noise_var must be a finite number > 0"):
        StreamingPredictor(m, env=env, robot_noise_var=0.0)


def test_the_via_benchmark_runs_and_reports(arm):
    """The benchmark's streaming-with-via-points section on a small problem (no timing is
    asserted: the figures are printed by ``python -m eaip_torch.bench.via``)."""
    from eaip_torch.bench import via

    m, _, _ = arm
    prob = synthetic_problem(s=10, t=120, n_human=3, n_robot=4, n_test=2, seed=4)
    res = via.streaming(m, prob, reps=2)
    assert {"observe", "observe_robot", "via_change_observe_robot_predict_mean"} <= set(res)
    rows = via.target_rows({"streaming": {"via": res}})
    assert rows[0][1] == "≤ 0.3 ms" and rows[0][3] in (True, False)
    assert via.target_rows({"streaming": {}}) == []


def test_standing_via_points_keep_their_steps_from_the_end_across_a_refit(small_toy):
    """add_via(-1, goal) pins the goal: after a refit to another length and reset it is the
    new last step (it stayed at the old one, a mid-movement step of a longer fit); a step
    given from the start stays that step; a fit too short for one is refused by name, and
    the stream keeps its via-points as they were."""
    import torch.nn.functional as F

    d = small_toy
    train = torch.as_tensor(d.train)
    m = ep.InteractionPrimitive(observed_dofs=[0], noise_var=0.01)
    m.fit(train, lengths=d.train_lengths)
    t0 = m.length
    y = torch.as_tensor(d.test[0])
    sp = StreamingPredictor(m)
    goal, mid = sp.add_via(-1, y[-1, 1:]), sp.add_via(t0 // 2, y[t0 // 2, 1:])

    def refit(length):
        demos = F.interpolate(train.transpose(1, 2), size=length, mode="linear", align_corners=True)
        m.fit(demos.transpose(1, 2).contiguous(), lengths=d.train_lengths)

    refit(t0 + 50)
    sp.reset()
    assert int(sp.via_points[goal][0]) == t0 + 49 and int(sp.via_points[mid][0]) == t0 // 2
    refit(t0 // 2)  # too short for the step given from the start
    with pytest.raises(ValueError, match=rf"via-point {mid} has steps \[{t0 // 2}\] beyond"):
        sp.reset()
    assert int(sp.via_points[goal][0]) == t0 + 49  # as it was
    sp.remove_via(mid)
    sp.reset()
    assert int(sp.via_points[goal][0]) == t0 // 2 - 1
