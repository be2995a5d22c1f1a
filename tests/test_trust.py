"""Trust (issue 12): files from others run no code, bad files and inputs are refused by name,
no state or answer is silently non-finite."""

from __future__ import annotations

import io
import json
import math
import sys
import warnings

import numpy as np
import pytest
import torch
from conftest import tol

import eaip_torch as ep
from eaip_torch.environment import resolve_likelihood


@pytest.fixture(scope="module")
def fitted(small_toy):
    d = small_toy
    m = ep.EnvironmentAdaptiveIP([0]).fit(d.train, d.train_env)
    return m, d


def _payload(path):
    return torch.load(path, weights_only=True)


def _write(payload, path):
    buf = io.BytesIO()
    torch.save(payload, buf)
    path.write_bytes(buf.getvalue())
    return path


# --- finding 2: a checkpoint names no code to run ---------------------------------------------
EVIL = """
from pathlib import Path
Path({marker!r}).write_text("ran")
from eaip_torch.environment import LinearEnvironmentLikelihood
class Evil(LinearEnvironmentLikelihood):
    pass
"""


def test_unknown_likelihood_name_is_refused_before_any_import(fitted, tmp_path, monkeypatch):
    m, _ = fitted
    marker = tmp_path / "marker"
    (tmp_path / "model_utils.py").write_text(EVIL.format(marker=str(marker)))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(sys.modules, "model_utils", raising=False)
    m.save(tmp_path / "model.pt")
    payload = _payload(tmp_path / "model.pt")
    payload["config"]["env_likelihood"]["_target_"] = "model_utils.Evil"
    _write(payload, tmp_path / "model.pt")
    with pytest.raises(ValueError, match="not registered"):
        ep.EnvironmentAdaptiveIP.load(tmp_path / "model.pt")
    assert not marker.exists() and "model_utils" not in sys.modules


def test_registered_user_likelihood_round_trips(fitted, tmp_path):
    _m, d = fitted

    @ep.register_likelihood
    class Scaled(ep.LinearEnvironmentLikelihood):
        pass

    model = ep.EnvironmentAdaptiveIP([0], env_likelihood=Scaled()).fit(d.train, d.train_env)
    model.save(tmp_path / "m.pt")
    back = ep.EnvironmentAdaptiveIP.load(tmp_path / "m.pt")
    assert type(back.env_likelihood) is Scaled
    obs = d.test[:2, :30, :1]
    a = model.predict(obs, env=d.test_env[:2]).mean
    assert torch.equal(back.predict(obs, env=d.test_env[:2]).mean, a)
    with pytest.raises(TypeError, match="EnvironmentLikelihood subclass"):
        ep.register_likelihood(int)


# --- finding 10 (checkpoints), finding 7 (non-finite state) -------------------------------------
@pytest.mark.parametrize("kind", ["empty", "truncated", "text", "zeros"])
def test_broken_checkpoint_files_are_value_errors_naming_the_file(fitted, tmp_path, kind):
    m, _ = fitted
    m.save(tmp_path / "good.pt")
    raw = (tmp_path / "good.pt").read_bytes()
    data = {
        "empty": b"",
        "truncated": raw[: len(raw) // 2],
        "text": b"this is a text file\n" * 10,
        "zeros": bytes(len(raw)),
    }[kind]
    path = tmp_path / f"{kind}.pt"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=f"{kind}.pt"):
        ep.InteractionPrimitive.load(path)


def _tampered(m, tmp_path, edit):
    m.save(tmp_path / "m.pt")
    payload = _payload(tmp_path / "m.pt")
    edit(payload)
    return _write(payload, tmp_path / "t.pt")


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda p: p["state_dict"]["theta_mean"].__setitem__(0, math.nan), "theta_mean.*NaN"),
        (lambda p: p["state_dict"]["scale"].zero_(), "scale.*> 0"),
        (lambda p: p["state_dict"].__setitem__("theta_mean", torch.zeros(7)), "inconsistent"),
        (
            lambda p: p["state_dict"].__setitem__(
                "theta_factor", p["state_dict"]["theta_factor"][:-3]
            ),
            "theta_factor.*inconsistent",
        ),
        (lambda p: p["config"].__setitem__("observed_dofs", [5]), "observed_dofs"),
        (lambda p: p["config"].__setitem__("n_basis", 7), "n_basis"),
        (lambda p: p["config"].__setitem__("bogus", 1), "config"),
        (lambda p: p["state_dict"].pop("reference"), "reference"),
        (
            lambda p: p["state_dict"].__setitem__("env_likelihood.weight", torch.zeros(3, 2)),
            "env_likelihood",
        ),
        (lambda p: p["state_dict"]["env_likelihood.noise_var"].fill_(-1.0), "noise_var"),
        (lambda p: p.__setitem__("state_dict", [1, 2]), "state_dict"),
    ],
)
def test_tampered_checkpoints_are_refused_by_name(fitted, tmp_path, edit, message):
    m, _ = fitted
    path = _tampered(m, tmp_path, edit)
    with pytest.raises(ValueError, match=message) as err:
        ep.EnvironmentAdaptiveIP.load(path)
    assert "t.pt" in str(err.value)


def test_a_model_with_non_finite_state_is_not_saved(small_toy, tmp_path):
    d = small_toy
    m = ep.InteractionPrimitive([0]).fit(d.train, d.train_env)
    m.theta_mean[0] = math.inf
    with pytest.raises(ValueError, match=r"theta_mean.*NaN or inf"):
        m.save(tmp_path / "m.pt")
    assert not (tmp_path / "m.pt").exists()


def test_float32_model_saves_and_loads(fitted, tmp_path):
    m, d = fitted
    m32 = ep.EnvironmentAdaptiveIP.load(_tampered(m, tmp_path, lambda p: None)).float()
    m32.save(tmp_path / "m32.pt")
    back = ep.EnvironmentAdaptiveIP.load(tmp_path / "m32.pt")
    assert back.theta_mean.dtype == torch.float64
    obs = d.test[:2, :30, :1]
    want = m.predict(obs, env=d.test_env[:2])
    ref = want.mean
    # the state rounded to float32 once (eps32), moved by cond(C) through the solve with
    # C = I + Lambda; the maths run in float64 again (measured 7.9e-8 of the largest value)
    rel = tol(torch.float32, cond=float(want.precision_condition.max()))
    atol = rel * float(ref.abs().max())
    torch.testing.assert_close(back.predict(obs, env=d.test_env[:2]).mean, ref, rtol=0, atol=atol)


def test_zero_ridge_with_more_basis_functions_than_frames_names_ridge(small_toy):
    y = ep.resample(small_toy.train, 15)
    with pytest.raises(ValueError, match=r"n_basis=25.*ridge=0"):
        ep.InteractionPrimitive([0], n_basis=25, dmp_ridge=0).fit(y)


# --- findings 3, 9, 10: every reader reads all or refuses, naming the file --------------------
def _recording(s=4):
    from test_recordings import make_recording

    rec = make_recording()
    if s == rec.env.shape[0]:
        return rec
    from eaip_torch.data import Recording

    idx = [i % rec.env.shape[0] for i in range(s)]
    return Recording(
        human=rec.human[idx],
        robot=rec.robot[idx],
        env=rec.env[idx],
        dt=rec.dt,
        human_names=rec.human_names,
        robot_names=rec.robot_names,
        env_names=rec.env_names,
        durations=rec.durations[idx],
    )


def test_a_ros2_bag_without_metadata_is_an_error_naming_it(tmp_path):
    from eaip_torch.data import read_rosbag, write_rosbag

    paths = write_rosbag(_recording(4), tmp_path / "bags", ros_version=2)
    (paths[2] / "metadata.yaml").unlink()  # what an interrupted `ros2 bag record` leaves
    with pytest.raises(ValueError, match=r"demo_002.*metadata\.yaml"):
        read_rosbag(tmp_path / "bags")
    with pytest.raises(ValueError, match="demo_002"):
        read_rosbag(paths)
    with pytest.raises(ValueError, match="demo_002"):
        read_rosbag(paths[2], env=[[1.0]])
    with pytest.warns(UserWarning, match=r"skipped 1 incomplete bag.*demo_002"):
        rec = read_rosbag(tmp_path / "bags", skip_incomplete=True)
    assert rec.human.shape[0] == 3


def _csv_folder(tmp_path):
    from eaip_torch.data import save_csv

    return save_csv(_recording(3), tmp_path / "csv")


def _edit_meta(folder, edit):
    meta = json.loads((folder / "meta.json").read_text())
    edit(meta)
    (folder / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("where", ["parent", "absolute", "link"])
def test_csv_meta_paths_stay_inside_the_folder(tmp_path, where):
    from eaip_torch.data import load_csv

    folder = _csv_folder(tmp_path)
    secret = tmp_path / "secret.csv"
    secret.write_text("SECRET-FIRST-LINE\n1,2\n")
    name = {"parent": "../secret.csv", "absolute": str(secret), "link": "inner.csv"}[where]
    if where == "link":
        (folder / "inner.csv").symlink_to(secret)
    _edit_meta(folder, lambda m: m["demos"][1].update(file=name))
    with pytest.raises(ValueError, match=r"demos\[1\]\.file") as err:
        load_csv(folder)
    assert "SECRET" not in str(err.value)


@pytest.mark.parametrize("value", [True, "1.0", -1.0, 0.0, None])
def test_csv_duration_must_be_a_positive_number(tmp_path, value):
    from eaip_torch.data import load_csv

    folder = _csv_folder(tmp_path)
    _edit_meta(folder, lambda m: m["demos"][0].update(duration=value))
    with pytest.raises(ValueError, match=r"demos\[0\]\.duration"):
        load_csv(folder)


def test_csv_env_values_must_be_numbers(tmp_path):
    from eaip_torch.data import load_csv

    folder = _csv_folder(tmp_path)
    _edit_meta(folder, lambda m: m["demos"][0].update(env=[True]))
    with pytest.raises(ValueError, match=r"demos\[0\]\.env"):
        load_csv(folder)


def test_csv_listed_file_missing_or_binary_is_a_value_error_naming_it(tmp_path):
    from eaip_torch.data import load_csv

    folder = _csv_folder(tmp_path)
    (folder / "demo_001.csv").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match=r"demo_001\.csv"):
        load_csv(folder)
    (folder / "demo_001.csv").unlink()
    with pytest.raises(ValueError, match=r"demo_001\.csv"):
        load_csv(folder)


@pytest.mark.parametrize("kind", ["empty", "truncated", "corrupt", "text"])
def test_broken_npz_files_are_value_errors_naming_the_file(tmp_path, kind):
    from eaip_torch.data import load_npz, save_npz

    good = save_npz(_recording(3), tmp_path / "good.npz")
    raw = bytearray(good.read_bytes())
    if kind == "corrupt":  # flip bytes inside the first member's compressed/stored data
        raw[100:400] = bytes(300)
    data = {
        "empty": b"",
        "truncated": bytes(raw[: len(raw) // 2]),
        "corrupt": bytes(raw),
        "text": b"human,robot\n1,2\n",
    }[kind]
    path = tmp_path / f"{kind}.npz"
    path.write_bytes(data)
    with pytest.raises(ValueError, match=f"{kind}.npz"):
        load_npz(path)


# --- findings 7, 8, 10: finite answers, clear errors at predict and dtw_distance ----------------
def _obs(d, b=3, n=30):
    return d.test[:b, :n, :1]


def test_bad_batches_and_starts_name_the_argument(fitted):
    m, d = fitted
    obs = _obs(d)
    with pytest.raises(ValueError, match=r"observed must hold at least one sequence.*\(0, 30, 1\)"):
        m.predict(obs[:0], env=d.test_env[:0])
    ragged = [obs[0].tolist(), obs[1, :20].tolist()]
    with pytest.raises(ValueError, match="observed must be a rectangular array"):
        m.predict(ragged, env=d.test_env[:2])
    with pytest.raises(ValueError, match=r"start must have shape \(2,\) or \(3, 2\).*\(2, 2\)"):
        m.predict(obs, env=d.test_env[:3], start=torch.zeros(2, 2))
    pred = m.predict(obs, env=d.test_env[:3], start=d.test[0, 0])  # (N,) for every item
    assert pred.mean.shape == (3, d.test.shape[1], 2)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_observations_far_outside_the_demonstrations_raise_instead_of_nan(fitted):
    m, d = fitted
    with pytest.raises(ValueError, match="observed lies far outside the demonstrations"):
        m.predict(_obs(d) * 1e200, env=d.test_env[:3])
    stream = ep.StreamingPredictor(m, env=d.test_env[0])  # refused at the frame, by its name
    with pytest.raises(ValueError, match="frame lies far outside the demonstrations: DoF 0"):
        stream.observe(_obs(d, 1)[0, 0] * 1e200)
    assert stream.n_frames == 0
    # an e* as far out is refused by its name too, not blamed on the model's fitted state
    for env in (d.test_env[:3] * 1e100, 1e150):
        with pytest.raises(ValueError, match=r"^env lies far outside the training environments"):
            m.predict(_obs(d), env=env)
    with pytest.raises(ValueError, match=r"^env lies far outside the training environments"):
        ep.StreamingPredictor(m, env=1e150)
    ok = m.predict(_obs(d), env=d.test_env[:3])  # the same model still answers finitely
    assert bool(torch.isfinite(ok.mean).all()) and bool(torch.isfinite(ok.std).all())


def test_dtw_distance_refuses_overflow_empty_and_mismatched_input(fitted):
    _, d = fitted
    a = d.test[:3, :40]
    with pytest.raises(ValueError, match="dtw_distance overflowed"):
        ep.dtw_distance(a * 1e200, a)
    with pytest.raises(ValueError, match="at least one frame"):
        ep.dtw_distance(a[0, :0], a[0])
    with pytest.raises(ValueError, match=r"batch shapes of a \(3,\) and b \(2,\)"):
        ep.dtw_distance(a, a[:2])
    assert ep.dtw_distance(a, a[:1]).shape == (3,)  # broadcasting stays allowed


def test_env_far_outside_the_training_range_warns_once_saying_by_how_much(small_toy):
    d = small_toy
    m = ep.EnvironmentAdaptiveIP([0]).fit(d.train, d.train_env)
    obs = _obs(d, 1)
    lo, hi = float(d.train_env.min()), float(d.train_env.max())
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # inside, and half a width beyond (novel object E): quiet
        m.predict(obs, env=[[hi + 0.5 * (hi - lo)]])
    with pytest.warns(UserWarning, match=r"above the training range .* by 9\.00 times its width"):
        m.predict(obs, env=[[hi + 9 * (hi - lo)]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per model
        m.predict(obs, env=[[hi + 9 * (hi - lo)]])


def test_env_warning_when_every_demonstration_shares_one_env(small_toy):
    d = small_toy
    m = ep.EnvironmentAdaptiveIP([0]).fit(d.train, torch.full_like(d.train_env, 200.0))
    with pytest.warns(UserWarning, match=r"one value 200 every training demonstration has, by 5"):
        m.predict(_obs(d, 1), env=[[205.0]])


# === issue 23: plausible inputs, values that stay put, checkpoints checked before use ========
def _quiet():
    """A context in which any warning fails the test."""
    ctx = warnings.catch_warnings()
    ctx.__enter__()
    warnings.simplefilter("error")
    return ctx


@pytest.fixture
def ip(small_toy):
    """A fresh IP per test (the plausibility warnings are once per model)."""
    return ep.InteractionPrimitive([0], noise_var=1e-2).fit(small_toy.train)


def _frames(d, n=30):
    return d.test[0, :n, :1]


# --- 1. plausibility of what the robot is given -----------------------------------------------
def test_observations_far_outside_the_demonstrations_warn_once_naming_the_dof(ip, small_toy):
    d = small_toy
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the test movement: inside the range, quiet
        ip.predict(_frames(d))
        ip.predict(d.test[:, :30, :1])
    with pytest.warns(
        UserWarning,
        match=r"observed: DoF 0 = .* lies above the demonstrations' "
        r"range \[.*\] by .* times its width \(more than plausible_range=1\)",
    ):
        ip.predict(_frames(d) * 1000)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per model and input
        ip.predict(_frames(d) * 1000)
    with pytest.warns(UserWarning, match=r"start: DoF 1 = -5e\+04 lies below"):
        ip.predict(_frames(d), start=[float(d.test[0, 0, 0]), -5e4])


def test_strict_inputs_refuses_what_would_warn_and_can_be_set_on_a_fitted_model(
    small_toy, tmp_path
):
    d = small_toy
    m = ep.InteractionPrimitive([0], noise_var=1e-2, strict_inputs=True).fit(d.train)
    with pytest.raises(ValueError, match=r"observed: DoF 0 .*refused because strict_inputs=True"):
        m.predict(_frames(d) * 1000)
    with pytest.raises(ValueError, match=r"observed: DoF 0"):  # every time, not once
        m.predict(_frames(d) * 1000)
    m.save(tmp_path / "m.pt")
    back = ep.InteractionPrimitive.load(tmp_path / "m.pt")
    assert back.strict_inputs is True and back.config["strict_inputs"] is True
    with pytest.raises(ValueError, match="strict_inputs=True"):
        back.predict(_frames(d) * 1000)
    back.strict_inputs = False
    back.plausible_range = 2000.0  # 1000x the toy's positions lies within 2000 widths
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back.predict(_frames(d) * 1000)
    back.plausible_range = None  # no check at all
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        back.predict(_frames(d) * 1e6)
    with pytest.raises(ValueError, match="plausible_range must be a finite number >= 0"):
        back.plausible_range = -1.0
    with pytest.raises(TypeError, match="strict_inputs must be a bool"):
        ep.InteractionPrimitive([0], strict_inputs="yes")


def test_the_robots_measured_state_and_a_streams_start_are_checked(ip, small_toy):
    d = small_toy
    y = d.test[0, :, 1]
    stream = ep.StreamingPredictor(ip)
    stream.observe(d.test[0, 0, :1], robot=y[:1])
    with pytest.warns(UserWarning, match=r"robot: DoF 1 = 1e\+06 lies above"):
        stream.observe(d.test[0, 1, :1], robot=y[1:2] + 1e6)
    ip.strict_inputs = True
    strict = ep.StreamingPredictor(ip)
    strict.observe(d.test[0, 0, :1], robot=y[:1])
    with pytest.raises(ValueError, match=r"robot: DoF 1 .*strict_inputs=True"):
        strict.observe(d.test[0, 1, :1], robot=y[1:2] + 1e6)
    assert strict.n_frames == 1  # the refused frame left the state as it was
    with pytest.raises(ValueError, match=r"frame: DoF 0"):
        strict.observe(d.test[0, 1, :1] * 1000)
    with pytest.raises(ValueError, match=r"start: DoF 1"):
        ep.StreamingPredictor(ip, start=[float(d.test[0, 0, 0]), 1e6])


def test_via_points_and_standing_via_points_far_outside_warn_or_are_refused(ip, small_toy):
    d = small_toy
    pred = ip.predict(_frames(d))
    with pytest.warns(UserWarning, match=r"values: DoF 1 = 4e\+04 lies above"):
        pred.condition([60], [[4e4]])
    ip.strict_inputs = True
    pred = ip.predict(_frames(d))
    with pytest.raises(ValueError, match=r"values: DoF 1 .*strict_inputs=True"):
        pred.condition([60], [[4e4]])
    with pytest.raises(ValueError, match=r"values: DoF 1 .*strict_inputs=True"):
        ep.StreamingPredictor(ip).add_via(60, [4e4])


@pytest.mark.numeric
def test_contradictory_via_points_at_one_step_are_refused(ip, small_toy):
    d = small_toy
    pred = ip.predict(_frames(d))
    with pytest.raises(ValueError, match=r"step 100 of DoF 1 contradict each other: \[0\.0, 300"):
        pred.condition([100, 100], [[0.0], [300.0]])
    with pytest.raises(ValueError, match=r"step 100 of DoF 1 \(item 1\) contradict"):
        ip.predict(d.test[:2, :30, :1]).condition([100, -20], [[[5.0], [5.0]], [[5.0], [9.0]]])
    # the same point said twice is one point: conditioning on it equals conditioning once
    # on it with half its noise (two rows of the same value)
    twice = pred.condition([100, 100], [[200.0], [200.0]], noise_var=1e-4)
    once = pred.condition([100], [[200.0]], noise_var=0.5e-4)
    # one latent solve two ways: eps T N cond(C) of the mean's size (measured 0; a via-point
    # at the unhalved noise errs by 1.6e-2 of it, 5e7 times the tolerance)
    rel = tol(size=once.mean.numel(), cond=float(once.precision_condition.max()))
    torch.testing.assert_close(
        twice.mean, once.mean, rtol=0, atol=rel * float(once.mean.abs().max())
    )
    stream = ep.StreamingPredictor(ip)
    h = stream.add_via(100, [0.0])
    with pytest.raises(ValueError, match=rf"contradicts standing via-point {h}.*remove_via"):
        stream.add_via([50, 100], [[10.0], [300.0]])
    stream.add_via(100, [0.0])  # agrees: allowed
    assert len(stream.via_points) == 2


# --- 2. values that stay put ------------------------------------------------------------------
def _stream_mean(m, d, **kw):
    s = ep.StreamingPredictor(m, **kw)
    for f in d.test[0, :20, :1]:
        s.observe(f)
    return s.predict().mean.clone()


def test_a_stream_copies_its_via_points_start_and_env(small_toy):
    d = small_toy
    m = ep.EnvironmentAdaptiveIP([0], noise_var=1e-2, env_noise_var=0.05).fit(d.train, d.train_env)
    env = d.test_env[0].clone()
    start = d.test[0, 0].clone()
    v = torch.tensor([179.5], dtype=torch.float64)
    ref = ep.StreamingPredictor(m, env=env.clone(), start=start.clone())
    ref.add_via(100, v.clone())
    s = ep.StreamingPredictor(m, env=env, start=start)
    s.add_via(100, v)
    v.fill_(-1e4)
    start.fill_(1e4)
    env.fill_(-1e4)
    s.reset()
    ref.reset()
    for f in d.test[0, :20, :1]:
        s.observe(f)
        ref.observe(f)
    assert torch.equal(s.predict().mean, ref.predict().mean)
    assert float(s.via_points[0][2][0, 0]) == 179.5


def test_conditioning_works_from_the_predictions_own_copy(ip, small_toy):
    d = small_toy
    pred = ip.predict(d.test[:2, :30, :1])
    want = pred.condition([100], [[[200.0]], [[220.0]]])
    limits = pred.within_limits([-1e9], [150.0])
    pred.mean.add_(1000)
    pred.latent_mean.add_(5.0)  # a copy: the prediction keeps its own
    got = pred.condition([100], [[[200.0]], [[220.0]]])
    assert torch.equal(got.mean, want.mean)
    # at the via-points, not 1000 px off: the promise of Prediction.condition's docstring
    # (noise_var 1e-6 puts the mean within about 1e-3 of the DoF's spread), ten times for its
    # "about"; not rounding (measured 6.4e-4; unconditioned, the mean is 1.8 spreads off)
    at = torch.tensor([200.0, 220.0], dtype=torch.float64)
    assert float((got.mean[:, 100, 1] - at).abs().max()) < 1e-2 * float(ip.scale[1])
    again, report = pred.within_limits([-1e9], [150.0])
    assert torch.equal(again.mean, limits[0].mean) and report == limits[1]
    # a conditioned prediction shares no tensor the caller can edit with the original
    got.t_star.add_(7)
    assert not torch.equal(got.t_star, pred.t_star)


def test_in_place_edits_of_fitted_buffers_are_what_predicts_and_what_is_saved(small_toy, tmp_path):
    d = small_toy
    m = ep.InteractionPrimitive([0], noise_var=1e-2).fit(d.train)
    before = m.predict(_frames(d))
    post = before.posterior.mean.clone()
    m.theta_mean.add_(0.5)
    edited = m.predict(_frames(d))
    assert float((edited.mean - before.mean).abs().max()) > 1.0  # the edit is taken up
    assert torch.equal(before.posterior.mean, post)  # a prediction made before keeps its state
    m.save(tmp_path / "m.pt")
    back = ep.InteractionPrimitive.load(tmp_path / "m.pt")
    assert torch.equal(back.predict(_frames(d)).mean, edited.mean)
    m.scale = torch.zeros_like(m.scale)  # an assignment too, checked as a load checks it
    with pytest.raises(ValueError, match=r"\['scale'\] changed in place.*'scale' must be > 0"):
        m.predict(_frames(d))
    with pytest.raises(ValueError, match="'scale' must be > 0"):
        m.save(tmp_path / "bad.pt")
    assert not (tmp_path / "bad.pt").exists()


# --- 3. checkpoints checked before use --------------------------------------------------------
def _sd(p):
    return p["state_dict"]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda p: _sd(p)["noise_selected"].fill_(-0.5), r"'noise_selected'.* must be > 0"),
        (
            lambda p: _sd(p)["noise_selected"].fill_(1e-300),
            r"\(1e-300: noise_var, or noise_selected .*\) is below",
        ),
        (
            lambda p: _sd(p).__setitem__("noise_selected", torch.empty(0)),
            r"noise_var='auto' but state 'noise_selected' is empty",
        ),
        (lambda p: _sd(p)["dmp.widths"].zero_(), r"'dmp\.widths'.*differs from the basis"),
        (lambda p: _sd(p)["dmp.widths"].fill_(-1.0), r"'dmp\.widths'.*widths must be > 0"),
        (lambda p: p["config"].__setitem__("alpha_y", 50.0), r"alpha_y=50.0.*differ from"),
        (lambda p: p["config"].__setitem__("tau", 2.0), r"'dmp\.centres'.*tau=2\.0"),
        (lambda p: _sd(p)["theta_factor"].mul_(1e150), r"theta_factor put the prior spread"),
        (lambda p: _sd(p)["theta_mean"].fill_(1e200), r"theta_mean.* non-finite|prior mean"),
        (lambda p: _sd(p)["start_vel_mean"].fill_(1e200), r"start_vel_mean"),
        (lambda p: _sd(p)["rate"].fill_(1e300), r"'rate' must lie in \(0, T/3\]"),
        (lambda p: _sd(p)["forcing_scale"].fill_(1e-300), r"'forcing_scale' must be > 0"),
        (lambda p: _sd(p)["scale"].fill_(1e-300), r"'scale' must be > 0"),
        (lambda p: _sd(p)["n_sample"].fill_(0), r"'n_sample' must be a whole number"),
        (lambda p: _sd(p)["n_sample"].fill_(100), r"'n_sample' must be a whole number"),
        (lambda p: _sd(p)["dropped_variance"].fill_(2.0), r"'dropped_variance'"),
        (lambda p: p["config"].__setitem__("cov_reg", "auto"), r"cov_reg='auto'.*empty"),
        (lambda p: p["config"].__setitem__("max_rank", 2), r"max_rank=2"),
        (
            lambda p: _sd(p).__setitem__("demo_range", _sd(p)["demo_range"].flip(0)),
            r"'demo_range'.*low <= high",
        ),
        (
            lambda p: _sd(p).__setitem__("demo_still_reach", _sd(p)["demo_still_reach"].flip(0)),
            r"'demo_still_reach'.*start at 0 and never decrease",
        ),
        (
            lambda p: _sd(p).__setitem__("demo_still_reach", _sd(p)["demo_still_reach"][:-1]),
            r"'demo_still_reach' must be empty or \(\d+,\) finite",
        ),
    ],
)
def test_values_the_maths_needs_are_checked_at_load(fitted, tmp_path, edit, message):
    m, _ = fitted
    path = _tampered(m, tmp_path, edit)
    with pytest.raises(ValueError, match=message) as err:
        ep.EnvironmentAdaptiveIP.load(path)
    assert str(err.value).startswith(str(path))
    assert "_LinAlgError" not in str(err.value) and "observed lies" not in str(err.value)


def test_a_huge_config_size_is_refused_before_anything_is_allocated(fitted, tmp_path, monkeypatch):
    m, _ = fitted
    built = []
    real = ep.dmp.DMP.__init__

    def spy(self, n_basis=20, *args, **kwargs):
        built.append(n_basis)
        if n_basis > 10**6:
            raise AssertionError(f"a DMP of n_basis={n_basis} was built (8 GB of basis)")
        real(self, n_basis, *args, **kwargs)

    monkeypatch.setattr(ep.dmp.DMP, "__init__", spy)
    for key in ("n_basis", "phase_candidates", "savgol_window"):
        path = _tampered(m, tmp_path, lambda p, k=key: p["config"].__setitem__(k, 10**9))
        assert path.stat().st_size < 100_000
        with pytest.raises(ValueError, match=rf"{key}=1000000000 exceeds the \d+ values the file"):
            ep.EnvironmentAdaptiveIP.load(path)
    assert all(n <= 10**6 for n in built)


def test_a_stored_view_larger_than_its_data_is_refused(fitted, tmp_path):
    m, _ = fitted
    path = _tampered(
        m,
        tmp_path,
        lambda p: _sd(p).__setitem__(
            "demo_theta", torch.zeros(1, dtype=torch.float64).expand(10**5, 42)
        ),
    )
    with pytest.raises(ValueError, match=r"'demo_theta' of shape \(100000, 42\) is a view"):
        ep.EnvironmentAdaptiveIP.load(path)


def test_load_state_dict_checks_the_state_and_names_the_buffer(fitted):
    m, d = fitted
    sd = m.state_dict()
    sd["theta_mean"] = torch.full_like(sd["theta_mean"], math.nan)
    cfg = m.config  # an unfitted model of m's config (its likelihood rebuilt as load does)
    lik = resolve_likelihood(cfg.pop("env_likelihood"))
    fresh = ep.EnvironmentAdaptiveIP(env_likelihood=lik, **cfg)
    with pytest.raises(ValueError, match=r"load_state_dict: state 'theta_mean' holds \d+ NaN"):
        fresh.load_state_dict(sd)
    assert not fresh.is_fitted
    fresh.load_state_dict(m.state_dict())
    obs = _obs(d, 1)
    want = fresh.predict(obs, env=d.test_env[:1]).mean
    sd = m.state_dict()
    sd["theta_factor"] = sd["theta_factor"] * 1e150
    with pytest.raises(ValueError, match="load_state_dict: theta_factor put the prior spread"):
        fresh.load_state_dict(sd)
    # nothing half-loaded: the model is as it was before the load
    assert torch.equal(fresh.predict(obs, env=d.test_env[:1]).mean, want)
    assert torch.equal(fresh.theta_factor, m.theta_factor)
    # nor after torch's own refusals (an unexpected key, or the likelihood's weight missing),
    # which torch raises only after it has copied every tensor: here of another model's state
    other = ep.EnvironmentAdaptiveIP([0]).fit(d.train[::2], d.train_env[::2])
    unexpected = {**other.state_dict(), "typo_key": torch.zeros(1)}
    missing = {k: v for k, v in other.state_dict().items() if k != "env_likelihood.weight"}
    for sd, says in ((unexpected, "Unexpected key"), (missing, "Missing key")):
        with pytest.raises(RuntimeError, match=says):
            fresh.load_state_dict(sd)
        assert torch.equal(fresh.predict(obs, env=d.test_env[:1]).mean, want)
        assert fresh.summary()["n_demos"] == m.summary()["n_demos"]


def test_a_file_without_the_recorded_range_and_gains_loads_and_is_still_checked(fitted, tmp_path):
    """Files of versions before the demonstrations' range and the DMP gains were recorded:
    the range comes back from the demonstrations' parameters, the gains are not checked."""
    m, d = fitted

    def old(p):
        del _sd(p)["demo_range"], _sd(p)["dmp_gains"]

    back = ep.EnvironmentAdaptiveIP.load(_tampered(m, tmp_path, old))
    assert back.dmp_gains.numel() == 0
    # the rebuilt range is the rollouts' (from the mean start) and the mean demonstration's:
    # per DoF within the start's spread about its mean, which the rollouts do not see, plus
    # the DMP's fit of a smooth demonstration, 1% of the DoF's spread (the accuracy test_dmp
    # asks of it, as an RMSE). Not rounding: measured 17.1 and 1.7 against 26.8 and 9.5
    y = d.train
    spread = y.amax((0, 1)) - y.amin((0, 1))
    bound = (y[:, 0] - y[:, 0].mean(0)).abs().amax(0) + 0.01 * spread
    assert bool(((back.demo_range - m.demo_range).abs() <= bound).all())
    obs = _obs(d, 1)
    assert torch.equal(
        back.predict(obs, env=d.test_env[:1]).mean, m.predict(obs, env=d.test_env[:1]).mean
    )
    with pytest.warns(UserWarning, match="observed: DoF 0"):
        back.predict(obs * 1000, env=d.test_env[:1])


# --- 4. the "auto" fallback with too few demonstrations ---------------------------------------
def test_auto_noise_with_two_demonstrations_warns_and_says_so_in_the_summary(
    fitted, small_toy, tmp_path
):
    d = small_toy
    with pytest.warns(
        UserWarning,
        match=r"'auto' needs at least 3 .* got S=2: it fell back to "
        r"noise_var=0\.01, env_noise_var=",
    ):
        m = ep.EnvironmentAdaptiveIP([0]).fit(d.train[:2], d.train_env[:2])
    why = m.summary()["noise_selection"]["fallback"]
    assert "S=2" in why and "noise_var=0.01" in why
    m.save(tmp_path / "m.pt")
    back = ep.EnvironmentAdaptiveIP.load(tmp_path / "m.pt")
    assert back.summary()["noise_selection"]["fallback"] == why
    assert fitted[0].summary()["noise_selection"]["fallback"] is None  # S=12: chosen


# --- 5. clear errors, named by the argument ---------------------------------------------------
def test_errors_name_the_argument_that_caused_them(ip, small_toy):
    d = small_toy
    pred = ip.predict(_frames(d))
    with pytest.raises(ValueError, match=r"^values lies far outside the demonstrations: DoF 1"):
        pred.condition([60], [[1e200]])
    with pytest.raises(ValueError, match=r"^values lies far outside"):
        ep.StreamingPredictor(ip).add_via(60, [1e200])
    with pytest.raises(ValueError, match=r"noise_var=1e-300 is below .*use noise_var >=") as err:
        pred.condition([60], [[200.0]], noise_var=1e-300)
    assert "lam" not in str(err.value)
    with pytest.raises(ValueError, match=r"noise_var=1e-300 is below"):
        pred.within_limits([-1e9], [150.0], noise_var=1e-300)
    with pytest.raises(ValueError, match=r"robot_noise_var=1e-300 is below"):
        ep.StreamingPredictor(ip, robot_noise_var=1e-300)
    pred.condition([60], [[200.0]], noise_var=1e-12)  # small, but above the floor: exact


def test_a_broken_state_is_not_blamed_on_the_observation(small_toy):
    """A likelihood broken after the fit (its bias edited in place to NaN: the likelihood is
    checked at fit and load, not on every call) gives a NaN posterior mean from a moderate
    observation; the message blames the fitted state, not the input, kept or per call."""
    d = small_toy
    m = ep.EnvironmentAdaptiveIP([0]).fit(d.train, d.train_env)
    with torch.no_grad():
        m.env_likelihood.bias.fill_(math.nan)
    obs = _obs(d, 1)[0]
    far = float(((obs - m.loc[0]) / m.scale[0]).abs().max())  # the observation, standardised
    for keep in (True, False):
        m.keep_tables = keep
        with pytest.raises(
            ValueError,
            match=rf"^the posterior mean is not finite although observed lies within "
            rf"{far:.3g} standard deviations .*fitted state",
        ):
            m.predict(obs, env=d.test_env[0])


def test_a_likelihood_weight_broken_after_the_fit_is_named_not_a_linalg_error(small_toy):
    """A likelihood whose weight is edited to NaN after the fit makes e*'s rows, and so the
    posterior precision, NaN: predict says that the information is not finite and what to
    do, kept or per call, never torch's bare LinAlgError."""
    d = small_toy
    m = ep.EnvironmentAdaptiveIP([0]).fit(d.train, d.train_env)
    with torch.no_grad():
        m.env_likelihood.weight.fill_(math.nan)
    for keep in (True, False):
        m.keep_tables = keep
        with pytest.raises(ValueError, match=r"holds NaN or inf.*fit or load the model again"):
            m.predict(_obs(d, 1)[0], env=d.test_env[0])


def test_numpy_scalars_and_small_ints_are_numbers_and_meta_tensors_are_named(fitted, small_toy):
    """A numpy scalar of any real dtype is a number where a number is taken (env=np.float32(e)
    was refused, np.float64 taken, as it subclasses float); uint8 / int8 values are numbers
    (refused as not "real numeric"); bool and complex are refused; a tensor on the meta
    device is refused by name, not with torch's .item() error."""
    m, d = fitted
    obs = _obs(d, 1)[0]
    e = float(d.test_env[0, 0])
    want = m.predict(obs, env=e).mean
    for scalar in (np.float32(e), np.float64(e), np.int64(round(e))):
        got = m.predict(obs, env=scalar).mean
        if isinstance(scalar, np.int64):
            assert torch.equal(got, m.predict(obs, env=float(round(e))).mean)
        else:  # e rounded to float32 (6e-8 of itself): the mean moves by about that times
            # its sensitivity to e, which 1e-4 of the mean's scale bounds with a wide margin
            assert torch.allclose(got, want, rtol=0, atol=1e-4 * float(want.abs().max()))
    small = torch.as_tensor(obs).round().clamp(0, 255)
    as_int = m.predict(small.to(torch.uint8), env=e).mean
    assert torch.equal(as_int, m.predict(small, env=e).mean)
    with pytest.raises(TypeError, match="observed must hold real numbers"):
        m.predict(torch.as_tensor(obs) > 0, env=e)
    with pytest.raises(ValueError, match="observed is a tensor on the meta device"):
        m.predict(torch.as_tensor(obs).to("meta"), env=e)
    # a long double array is its float64 values; a sparse tensor is refused by name, as is a
    # masked array with masked entries (numpy would hand over the values under the mask)
    long = np.asarray(torch.as_tensor(obs).numpy(), dtype=np.longdouble)
    assert torch.equal(m.predict(long, env=e).mean, want)
    with pytest.raises(TypeError, match=r"^observed must be a dense tensor, got layout"):
        m.predict(torch.as_tensor(obs).to_sparse(), env=e)
    masked = np.ma.masked_array(torch.as_tensor(obs).numpy(), mask=False)
    assert torch.equal(m.predict(masked, env=e).mean, want)  # nothing masked: its values
    masked[3, 0] = np.ma.masked
    with pytest.raises(ValueError, match=r"^observed is a numpy masked array with 1 masked"):
        m.predict(masked, env=e)


def test_a_float32_model_names_a_finite_input_beyond_float32_not_as_nan(fitted):
    """A float32 model casts its inputs to float32: a finite value beyond its range is refused
    by its name and size, not reported as the NaN or inf the cast would make of it."""
    m, d = fitted
    m32 = ep.EnvironmentAdaptiveIP.from_config(m.config)
    m32.load_state_dict(m.state_dict())
    m32.float()
    obs, e = _obs(d, 1)[0], d.test_env[0]
    assert m32.predict(obs, env=e).mean.dtype == torch.float32
    for kw, name in (({"start": [1e39, 1.0]}, "start"), ({"robot": [1e100]}, "robot")):
        with pytest.raises(ValueError, match=rf"^{name} holds values up to 1e\+(39|100), beyond"):
            m32.predict(obs, env=e, **kw)
    with pytest.raises(ValueError, match=r"^observed holds values up to 1e\+60, beyond"):
        m32.predict(torch.full_like(torch.as_tensor(obs), 1e60), env=e)


# --- 6. a scalar env; a stream's missing env ----------------------------------------------------
def test_a_scalar_env_is_accepted_and_a_streams_missing_env_is_named(fitted, small_toy):
    m, d = fitted
    e = float(d.test_env[0, 0])
    obs = _obs(d, 1)[0]
    assert torch.equal(m.predict(obs, env=e).mean, m.predict(obs, env=[e]).mean)
    a, b = ep.StreamingPredictor(m, env=e), ep.StreamingPredictor(m, env=[e])
    for f in obs:
        a.observe(f)
        b.observe(f)
    assert torch.equal(a.predict().mean, b.predict().mean)
    # one robot DoF: its measured state may be a number too, in predict and in the stream
    q = float(d.test[0, obs.shape[0] - 1, 1])
    assert torch.equal(m.predict(obs, env=e, robot=q).mean, m.predict(obs, env=e, robot=[q]).mean)
    a, b = ep.StreamingPredictor(m, env=e), ep.StreamingPredictor(m, env=e)
    for f in obs:
        a.observe(f, robot=q)
        b.observe(f, robot=[q])
    assert torch.equal(a.predict().mean, b.predict().mean)
    with pytest.raises(ValueError, match=r"env \(e\*\) is required by StreamingPredictor"):
        ep.StreamingPredictor(m)


# --- gripper targets (Baxter's arm: 6 observed DoFs, then the 7 joints) -------------------------
@pytest.fixture(scope="module")
def arm_pred():
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 1, 60, dtype=torch.float64)
    amp = torch.rand(8, 13, generator=g, dtype=torch.float64)
    pose = torch.tensor([0.0] * 6 + [0.0, -0.5, 0.0, 1.0, 0.0, 0.5, 0.0], dtype=torch.float64)
    demos = pose + 0.3 * amp[:, None, :] * torch.sin(math.pi * t)[None, :, None]
    m = ep.InteractionPrimitive(list(range(6)), noise_var=1e-2).fit(demos)
    return m, demos


def test_gripper_targets_are_checked_and_the_partners_dofs_are_not_joints(arm_pred):
    from eaip_torch.kinematics import BaxterLeftArm, gripper_via_points

    m, demos = arm_pred
    pred = m.predict(demos[0, :20, :6])
    reach = BaxterLeftArm().forward_kinematics(pred.mean[-1, 6:]).position
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gripper_via_points(pred, -1, reach, max_iterations=2)  # where it goes anyway: quiet
    with pytest.warns(UserWarning, match=r"targets: coordinate x = 30 lies above"):
        gripper_via_points(pred, -1, [30.0, 0.0, 0.0], max_iterations=2)
    with pytest.raises(ValueError, match=r"^targets lies far outside .* m from the base frame"):
        gripper_via_points(pred, -1, [1e200, 0.0, 0.0], max_iterations=2)
    with pytest.raises(
        ValueError, match=r"joint_dofs must be the robot arm's DoFs.*\[0, 1, 2, 3, 4, 5\]"
    ):
        gripper_via_points(pred, -1, reach, joint_dofs=range(7))
    m.strict_inputs = True
    with pytest.raises(ValueError, match=r"targets: coordinate x .*strict_inputs=True"):
        gripper_via_points(m.predict(demos[0, :20, :6]), -1, [30.0, 0.0, 0.0], max_iterations=2)
    m.strict_inputs = False
