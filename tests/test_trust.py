"""Trust (issue 12): files from others run no code, bad files and inputs are refused by name,
no state or answer is silently non-finite."""

from __future__ import annotations

import io
import json
import math
import sys
import warnings

import pytest
import torch
from conftest import condition_number, tol

import eaip_torch as ep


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
    rel = tol(torch.float32, cond=condition_number(want._chol) ** 2)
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
    stream = ep.StreamingPredictor(m, env=d.test_env[0])
    for frame in _obs(d, 1)[0] * 1e200:
        stream.observe(frame)
    with pytest.raises(ValueError, match="observed lies far outside"):
        stream.predict()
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
