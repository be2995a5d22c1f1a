"""Fuzz the boundaries (issue 12): random bytes and random structured corruptions of checkpoints,
NPZ files, CSV folders and ROS bags are refused with a ValueError (never run code, never hang);
random shapes and values given to fit, predict and conditioning give a correct answer or a
ValueError/TypeError.

Derandomized, so CI sees the same examples every run; each property is bounded by
``max_examples`` and a per-example deadline (a hang detector); the whole file takes a few tens
of seconds. ``make fuzz`` runs the same properties as a campaign: more examples, from a
random seed.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import eq14_tol
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

import eaip_torch as ep
from eaip_torch.data import (
    Recording,
    load_csv,
    load_npz,
    read_rosbag,
    save_csv,
    save_npz,
    write_rosbag,
)

# `make fuzz` sets EAIP_FUZZ_EXAMPLES: a campaign of that many examples per test (a third of it
# for the SMALL tests) from a random seed, which pytest's --hypothesis-seed repeats. The suite
# itself runs a fixed, derandomised 40 (15).
CAMPAIGN = int(os.environ.get("EAIP_FUZZ_EXAMPLES", "0") or 0)
FUZZ = settings(
    derandomize=CAMPAIGN <= 0,
    max_examples=CAMPAIGN if CAMPAIGN > 0 else 40,
    # ms: a reader that hangs on a corruption fails here. A hang is unbounded, so the limit is
    # set far above an example's time (about 0.1-1 s, 4 s on two cores at a load of 12), not near
    # it: a speed limit would fail on a slow or busy machine and prove nothing of correctness
    deadline=60_000,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    database=None,
)
SMALL = settings(FUZZ, max_examples=max(15, CAMPAIGN // 3))

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-10, 10**6) | st.floats() | st.text(max_size=8),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4)
    ),
    max_leaves=12,
)


def _recording(s=3, t=20) -> Recording:
    g = np.random.default_rng(0)
    return Recording(
        human=g.normal(size=(s, t, 6)),
        robot=g.normal(size=(s, t, 7)),
        env=g.uniform(0.5, 1.0, size=(s, 1)),
        dt=0.05,
        human_names=[f"h{i}" for i in range(6)],
        robot_names=[f"r{i}" for i in range(7)],
        env_names=["height"],
        durations=[0.95] * s,
    )


def _corrupt(raw: bytes, data) -> bytes:
    """A truncation, a run of overwritten bytes, or both, chosen by hypothesis."""
    raw = bytearray(raw)
    kind = data.draw(st.sampled_from(["truncate", "overwrite", "both"]))
    if kind in ("overwrite", "both") and raw:
        at = data.draw(st.integers(0, len(raw) - 1))
        junk = data.draw(st.binary(min_size=1, max_size=64))
        raw[at : at + len(junk)] = junk
    if kind in ("truncate", "both"):
        raw = raw[: data.draw(st.integers(0, max(len(raw) - 1, 0)))]
    return bytes(raw)


class _NoNewModules:
    """Asserts that nothing was imported while reading a file (no code named by it ran)."""

    def __enter__(self):
        self.before = set(sys.modules)
        return self

    def __exit__(self, *exc):
        new = set(sys.modules) - self.before
        assert not new, f"reading the file imported {sorted(new)}"
        return False


# names of the package's own variables, never of the caller's arguments: a message that names
# one where the caller's argument was the cause sends the reader into the source (the words of a
# path or a quoted state key, preceded by a letter, a dot, a quote or a slash, are not these)
INTERNAL = re.compile(r"(?<![\w.'\"/-])(lam|info|chol|eta|_[A-Za-z]\w*)\b")


def _internal_names(message: str, *paths) -> list[str]:
    """The internal names in an error message (the files named in it left out)."""
    for path in paths:
        message = message.replace(str(path), "<file>")
    return INTERNAL.findall(message)


# --- checkpoints ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def saved_model():
    from eaip_torch.data.toy import make_toy_data

    d = make_toy_data(n_train_per_object=3, n_test_per_object=1, length=60, seed=1)
    m = ep.EnvironmentAdaptiveIP([0], n_basis=8).fit(d.train, d.train_env)
    buf = io.BytesIO()
    m.save(path := Path(tempfile.mkdtemp()) / "m.pt")
    buf.write(path.read_bytes())
    # warm every import a load may need, so that a new module during a fuzzed load is a finding
    ep.EnvironmentAdaptiveIP.load(path).predict(d.test[:1, :20, :1], env=d.test_env[:1])
    return buf.getvalue(), d


def _load_or_refuse(path: Path, d) -> None:
    """A load either refuses with a ValueError or gives a model whose answers are finite (or
    refused with a ValueError)."""
    with _NoNewModules():
        try:
            model = ep.InteractionPrimitive.load(path)
        except ValueError:
            event("load refused")
            return
    event("loaded")
    env = d.test_env[:1] if model.uses_env else None
    try:
        pred = model.predict(d.test[:1, :20, list(model.observed_dofs)], env=env)
    except ValueError:
        return
    assert bool(torch.isfinite(pred.mean).all()) and bool(torch.isfinite(pred.std).all())


@FUZZ
@given(raw=st.binary(max_size=2048))
def test_random_bytes_are_not_a_checkpoint(saved_model, tmp_path, raw):
    path = tmp_path / "x.pt"
    path.write_bytes(raw)
    with _NoNewModules(), pytest.raises(ValueError, match=r"x\.pt"):
        ep.InteractionPrimitive.load(path)


@FUZZ
@given(data=st.data())
def test_corrupted_checkpoint_bytes_are_refused_or_load_finite(saved_model, tmp_path, data):
    raw, d = saved_model
    path = tmp_path / "c.pt"
    path.write_bytes(_corrupt(raw, data))
    _load_or_refuse(path, d)


@FUZZ
@given(data=st.data())
def test_tampered_checkpoint_payloads_are_refused_or_load_finite(saved_model, tmp_path, data):
    raw, d = saved_model
    payload = torch.load(io.BytesIO(raw), weights_only=True)
    where = data.draw(st.sampled_from(["config", "state", "top"]))
    if where == "config":
        key = data.draw(st.sampled_from([*sorted(payload["config"]), "extra"]))
        payload["config"][key] = data.draw(JSON)
    elif where == "state":
        key = data.draw(st.sampled_from(sorted(payload["state_dict"])))
        shape = data.draw(st.lists(st.integers(0, 5), max_size=3))
        fill = data.draw(st.sampled_from([0.0, 1.0, -1.0, math.nan, math.inf, 1e300]))
        payload["state_dict"][key] = torch.full(shape, fill, dtype=torch.float64)
    else:
        key = data.draw(st.sampled_from(["format", "class", "config", "state_dict"]))
        payload[key] = data.draw(JSON)
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = tmp_path / "t.pt"
    path.write_bytes(buf.getvalue())
    _load_or_refuse(path, d)


@pytest.mark.parametrize("shape", [(2, 1), (0, 1), (1, 1)])
def test_a_likelihood_state_that_broadcasts_to_another_shape_is_refused(
    saved_model, tmp_path, shape
):
    """A linear likelihood's bias (1,) replaced by one of shape (2, 1), (0, 1) or (1, 1)
    broadcasts h(theta) to that shape. Such a checkpoint used to load, and its first prediction
    raised a RuntimeError (or an IndexError) from deep in the phase search. Its load is refused
    with a ValueError that names the file and the shapes linearize must return."""
    raw, _ = saved_model
    payload = torch.load(io.BytesIO(raw), weights_only=True)
    assert tuple(payload["state_dict"]["env_likelihood.bias"].shape) == (1,)
    payload["state_dict"]["env_likelihood.bias"] = torch.zeros(shape, dtype=torch.float64)
    path = tmp_path / "t.pt"
    torch.save(payload, path)
    with pytest.raises(ValueError, match=r"t\.pt: .*linearize must return h0 \(1,\) and J \(1, "):
        ep.InteractionPrimitive.load(path)


@pytest.mark.parametrize(
    ("key", "value", "match"),
    [
        # the band is formed in squared units: a spread whose square overflows gave an inf std
        ("scale", [1e300, 1e300], r"'scale' must have a finite square"),
        # a phase prior no lengths of >= 3 frames give: exp of its bounds overflowed in the
        # phase search (OverflowError), or its spread is not a spread
        ("rate_prior", [1e300, 1e300], r"'rate_prior' .* must have a mean in"),
        ("rate_prior", [0.5, 1e300], r"'rate_prior' .* a spread in \(0, "),
        ("rate_prior", [0.5, 0.0], r"'rate_prior' .* a spread in \(0, "),
        ("rate_prior", [-50.0, 0.1], r"'rate_prior' .* must have a mean in"),
        ("rate_prior", [0.1, 0.2, 0.3], r"'rate_prior' must be empty or \(2,\)"),
        # an e* noise whose precision float64 cannot factor beside I: a LinAlgError in predict
        (
            "env_likelihood.noise_var",
            [1e-300],
            r"env_likelihood.noise_var \[1e-300\] .* must be at least",
        ),
    ],
)
def test_state_values_no_fit_gives_are_refused_at_load(saved_model, tmp_path, key, value, match):
    """Values of the fitted state that no fit produces, each of which a load used to accept
    and the first prediction then met as an inf band, an OverflowError or a failed Cholesky
    factorisation: refused at load, naming the file and the entry."""
    raw, _ = saved_model
    payload = torch.load(io.BytesIO(raw), weights_only=True)
    payload["state_dict"][key] = torch.tensor(value, dtype=torch.float64)
    path = tmp_path / "t.pt"
    torch.save(payload, path)
    with pytest.raises(ValueError, match=r"t\.pt: (state )?" + match):
        ep.InteractionPrimitive.load(path)


def test_the_phase_prior_of_a_fit_with_lengths_loads(tmp_path):
    """The bounds on a loaded phase prior hold for what fit makes of very unequal lengths
    (3 frames to 10^5): such a model saves and loads, with its prior unchanged."""
    from eaip_torch.data.toy import make_toy_data

    d = make_toy_data(n_train_per_object=2, n_test_per_object=1, length=40, seed=2)
    s = d.train.shape[0]
    lengths = torch.tensor([3.0, 1e5] + [40.0] * (s - 2), dtype=torch.float64)
    m = ep.InteractionPrimitive([0], n_basis=6, noise_var=0.01).fit(d.train, lengths=lengths)
    m.save(tmp_path / "m.pt")
    back = ep.InteractionPrimitive.load(tmp_path / "m.pt")
    assert torch.equal(back.prior.rate_prior, m.prior.rate_prior)


def test_a_phase_prior_as_wide_as_a_load_allows_predicts():
    """A spread of log rates up to sqrt(S + 1) times their range is what some lengths give
    (and what a load accepts): exp(mean + 4 spread) of the admissible range overflowed a float
    at a spread of 400. The range is then every frame, and the prediction is finite."""
    from eaip_torch.data.toy import make_toy_data

    d = make_toy_data(n_train_per_object=2, n_test_per_object=1, length=40, seed=2)
    lengths = torch.full((d.train.shape[0],), 40.0, dtype=torch.float64)
    m = ep.InteractionPrimitive([0], n_basis=6, noise_var=0.01).fit(d.train, lengths=lengths)
    wide = m.prior.replace(rate_prior=torch.tensor([1.0, 400.0], dtype=torch.float64))
    assert wide.admissible_range(20) == (2, 40)
    pred = ep.Prediction.from_prior(wide, d.test[0, :20, :1])
    assert bool(torch.isfinite(pred.mean).all()) and bool(torch.isfinite(pred.std).all())


# --- NPZ --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def npz_bytes():
    path = Path(tempfile.mkdtemp()) / "r.npz"
    save_npz(_recording(), path)
    return path.read_bytes()


@FUZZ
@given(raw=st.binary(max_size=2048))
def test_random_bytes_are_not_an_npz(tmp_path, raw):
    path = tmp_path / "x.npz"
    path.write_bytes(raw)
    with _NoNewModules(), pytest.raises(ValueError, match=r"x\.npz"):
        load_npz(path)


@FUZZ
@given(data=st.data())
def test_corrupted_npz_is_refused_or_read_whole(npz_bytes, tmp_path, data):
    path = tmp_path / "c.npz"
    path.write_bytes(_corrupt(npz_bytes, data))
    try:
        rec = load_npz(path)
    except ValueError as err:
        assert "c.npz" in str(err)
        return
    assert rec.human.shape[:2] == rec.robot.shape[:2] and bool(torch.isfinite(rec.human).all())


ARRAYS = st.one_of(
    st.builds(
        lambda shape, fill: np.full(shape, fill),
        st.lists(st.integers(0, 4), max_size=3),
        st.sampled_from([0.0, 1.5, math.nan, -math.inf, 3, True]),
    ),
    st.lists(st.text(max_size=4), max_size=3).map(np.array),
    st.just(np.array([{"a": 1}], dtype=object)),
)


@FUZZ
@given(data=st.data())
def test_npz_with_random_arrays_is_refused_or_read_whole(tmp_path, data):
    rec = _recording()
    arrays = {
        "human": rec.human.numpy(),
        "robot": rec.robot.numpy(),
        "env": rec.env.numpy(),
        "dt": np.float64(rec.dt),
        "human_names": np.array(rec.human_names),
        "robot_names": np.array(rec.robot_names),
        "env_names": np.array(rec.env_names),
    }
    key = data.draw(st.sampled_from([*sorted(arrays), "durations"]))
    if data.draw(st.booleans()) and key in arrays:
        del arrays[key]
    else:
        arrays[key] = data.draw(ARRAYS)
    path = tmp_path / "a.npz"
    np.savez(path, **arrays)  # object arrays are pickled in here; the reader never unpickles
    try:
        load_npz(path)
    except ValueError as err:
        assert "a.npz" in str(err)


# --- CSV folders ------------------------------------------------------------------------------
@FUZZ
@given(meta=st.binary(max_size=512) | JSON.map(lambda v: json.dumps(v).encode()))
def test_random_meta_json_is_refused(tmp_path, meta):
    folder = Path(tempfile.mkdtemp(dir=tmp_path))
    (folder / "meta.json").write_bytes(meta)
    with pytest.raises(ValueError, match=r"meta\.json"):
        load_csv(folder)


@FUZZ
@given(data=st.data())
def test_corrupted_csv_folders_are_refused_or_read_whole(tmp_path_factory, data):
    folder = save_csv(_recording(), tmp_path_factory.mktemp("csv") / "rec")
    target = data.draw(st.sampled_from(["meta.json", "demo_000.csv", "demo_002.csv", "meta-key"]))
    if target == "meta-key":
        meta = json.loads((folder / "meta.json").read_text())
        entry = data.draw(st.sampled_from(["dt", "human_names", "env_names", "demos", "demo0"]))
        if entry == "demo0":
            field = data.draw(st.sampled_from(["file", "env", "duration"]))
            meta["demos"][0][field] = data.draw(JSON)
        else:
            meta[entry] = data.draw(JSON)
        (folder / "meta.json").write_text(json.dumps(meta))
    else:
        path = folder / target
        path.write_bytes(_corrupt(path.read_bytes(), data))
    try:
        rec = load_csv(folder)
    except ValueError:
        return
    assert rec.human.shape[0] == 3 and bool(torch.isfinite(rec.demos()).all())


# --- ROS bags ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def bags():
    root = Path(tempfile.mkdtemp())
    rec = _recording(s=1, t=10)
    rec = Recording(
        human=rec.human,
        robot=rec.robot,
        env=rec.env,
        dt=rec.dt,
        human_names=list(ep.data.HUMAN_NAMES),
        robot_names=list(ep.data.ROBOT_NAMES),
        env_names=["object_height"],
        durations=[0.45],
    )
    ros1 = write_rosbag(rec, root / "ros1", ros_version=1)[0]
    ros2 = write_rosbag(rec, root / "ros2", ros_version=2)[0]
    read_rosbag(ros1), read_rosbag(ros2)  # warm the imports
    files = {"ros1": ros1.read_bytes()}
    files |= {f"ros2/{p.name}": p.read_bytes() for p in ros2.iterdir()}
    return files


def _write_bag(root: Path, files: dict[str, bytes]) -> Path:
    for name, raw in files.items():
        path = root / ("demo.bag" if name == "ros1" else name.replace("ros2/", "demo/"))
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(raw)
    return root / ("demo.bag" if "ros1" in files else "demo")


@SMALL
@given(raw=st.binary(max_size=1024), kind=st.sampled_from(["ros1", "metadata", "storage"]))
def test_random_bytes_are_not_a_rosbag(bags, tmp_path_factory, raw, kind):
    root = tmp_path_factory.mktemp("bag")
    if kind == "ros1":
        path = _write_bag(root, {"ros1": raw})
    else:
        name = "metadata.yaml" if kind == "metadata" else "demo_0.db3"
        other = "demo_0.db3" if kind == "metadata" else "metadata.yaml"
        path = _write_bag(root, {f"ros2/{name}": raw, f"ros2/{other}": b""})
    with _NoNewModules(), pytest.raises(ValueError, match="demo"):
        read_rosbag(path, env=[[1.0]])


@SMALL
@given(data=st.data())
def test_corrupted_rosbags_are_refused_or_read_whole(bags, tmp_path_factory, data):
    kind = data.draw(st.sampled_from(["ros1", "ros2"]))
    files = {k: v for k, v in bags.items() if k.startswith(kind)}
    name = data.draw(st.sampled_from(sorted(files)))
    files[name] = _corrupt(files[name], data)
    path = _write_bag(tmp_path_factory.mktemp("bag"), files)
    try:
        rec = read_rosbag(path)
    except ValueError:
        return
    assert rec.human.shape[0] == 1 and bool(torch.isfinite(rec.demos()).all())


# --- fit, predict, condition --------------------------------------------------------------------
VALUES = st.sampled_from([0.0, 1.0, -3.0, 1e-300, 1e150, math.nan, math.inf])


@FUZZ
@given(
    s=st.integers(2, 5) | st.integers(0, 5),
    t=st.integers(10, 40) | st.integers(0, 40),
    n=st.integers(1, 3) | st.integers(0, 3),
    dofs=st.sampled_from([[0], [0, 1], [1]]) | st.lists(st.integers(-1, 3), max_size=3),
    n_basis=st.integers(4, 15) | st.integers(-1, 30),
    spoil=st.none() | st.none() | VALUES,
    seed=st.integers(0, 3),
    with_env=st.booleans(),
)
def test_fit_gives_a_finite_model_or_a_clear_error(s, t, n, dofs, n_basis, spoil, seed, with_env):
    g = torch.Generator().manual_seed(seed)
    demos = torch.randn(s, t, n, dtype=torch.float64, generator=g).cumsum(1)
    env = torch.randn(s, 1, dtype=torch.float64, generator=g)
    if spoil is not None and demos.numel():
        demos.view(-1)[0] = spoil
    try:
        cls = ep.EnvironmentAdaptiveIP if with_env else ep.InteractionPrimitive
        model = cls(dofs, n_basis=n_basis)
        model.fit(demos, env)
    except (ValueError, TypeError) as err:
        event(f"refused: {type(err).__name__}")
        return
    event("fitted")
    assert all(bool(torch.isfinite(b).all()) for b in model.buffers())
    obs = demos[:, :5, list(model.observed_dofs)]
    pred = model.predict(obs, env=env if with_env else None)
    assert pred.mean.shape == (s, t, n) and bool(torch.isfinite(pred.mean).all())


@pytest.fixture(scope="module")
def toy_model():
    from eaip_torch.data.toy import make_toy_data

    d = make_toy_data(n_train_per_object=3, n_test_per_object=1, length=60, seed=2)
    return ep.EnvironmentAdaptiveIP([0]).fit(d.train, d.train_env), d


@FUZZ
@given(
    shape=st.tuples(st.integers(1, 4), st.integers(3, 30), st.just(1)).map(list)
    | st.tuples(st.integers(3, 30), st.just(1)).map(list)
    | st.lists(st.integers(0, 30), min_size=0, max_size=4),
    scale=st.sampled_from([1.0, 1.0, 1e-6, 1e3, 1e200]),
    spoil=st.none() | st.none() | VALUES,
    env_shape=st.sampled_from([[1], [1, 1]]) | st.lists(st.integers(0, 3), max_size=2),
    start=st.none() | st.none() | st.lists(st.integers(0, 3), max_size=2),
    as_list=st.booleans(),
)
def test_predict_gives_a_finite_answer_or_a_clear_error(
    toy_model, shape, scale, spoil, env_shape, start, as_list
):
    model, d = toy_model
    obs = d.test[0, :, :1].mean() + scale * torch.randn(shape, dtype=torch.float64)
    if spoil is not None and obs.numel():
        obs.view(-1)[0] = spoil
    env = torch.full(env_shape, 200.0, dtype=torch.float64)
    st_ = None if start is None else torch.zeros(start, dtype=torch.float64)
    try:
        pred = model.predict(obs.tolist() if as_list else obs, env=env, start=st_)
    except (ValueError, TypeError) as err:
        event(f"refused: {type(err).__name__}")
        return
    event("predicted")
    assert bool(torch.isfinite(pred.mean).all()) and bool(torch.isfinite(pred.std).all())
    assert pred.mean.shape[-2:] == (model.length, model.n_dofs)


@FUZZ
@given(
    d=st.integers(0, 4),
    m=st.integers(0, 4),
    batch=st.lists(st.integers(0, 2), max_size=2),
    noise=st.sampled_from([1.0, 0.0, -1.0, 1e-12, math.nan]),
    seed=st.integers(0, 3),
    shape_error=st.booleans(),
)
def test_conditioning_gives_a_psd_posterior_or_a_clear_error(d, m, batch, noise, seed, shape_error):
    g = torch.Generator().manual_seed(seed)
    f = torch.randn(*batch, d, max(d - 1, 1), dtype=torch.float64, generator=g)
    cov = f @ f.transpose(-1, -2)
    mean = torch.randn(*batch, d, dtype=torch.float64, generator=g)
    h = torch.randn(*batch, m + int(shape_error), d, dtype=torch.float64, generator=g)
    y = torch.randn(*batch, m, dtype=torch.float64, generator=g)
    try:
        post = ep.condition_gaussian(mean, cov, h, y, noise)
    except (ValueError, TypeError) as err:
        event(f"refused: {type(err).__name__}")
        return
    event("conditioned")
    assert bool(torch.isfinite(post.mean).all()) and bool(torch.isfinite(post.covariance).all())
    c = post.covariance.numpy()
    assert np.array_equal(c, np.swapaxes(c, -1, -2))  # symmetrised: exactly, by construction
    if c.size and m:  # PSD within eq 14's rounding: eps (d + m) cond(A) of the prior's scale
        bound = eq14_tol(cov, h, noise) * max(1.0, float(np.abs(cov.numpy()).max()))
        assert np.linalg.eigvalsh(c).min() > -bound


# --- hostile inputs at run time and in checkpoints (issue 23's probes) --------------------------
# what the robot is given, at every scale a wrong unit or a corrupted message gives, each named
# by its argument in the warning or the error; each probe is (input, how it is given)
PROBES = ("observed", "start", "robot", "predict robot", "values", "standing values", "frame")
SCALES = st.sampled_from([1.0, 1e3, 1e6, 1e50, 1e200, -1e6])


def _probe(model, d, probe: str, scale: float):
    obs = d.test[0, :20, :1]
    y = d.test[0, :, 1]
    if probe == "observed":
        return model.predict(obs * scale, env=d.test_env[0])
    if probe == "start":
        return model.predict(obs, env=d.test_env[0], start=[float(obs[0, 0]), 50.0 * scale])
    if probe == "values":
        return model.predict(obs, env=d.test_env[0]).condition([30], [[float(y[30]) * scale]])
    if probe == "predict robot":
        return model.predict(obs, env=d.test_env[0], robot=y[19:20] * scale)
    stream = ep.StreamingPredictor(model, env=d.test_env[0])
    if probe == "standing values":
        stream.add_via(30, [float(y[30]) * scale])
    for k, f in enumerate(obs):
        robot = y[k : k + 1] * scale if probe == "robot" else None
        stream.observe(f * scale if probe == "frame" else f, robot=robot)
    return stream.predict()


@SMALL
@given(probe=st.sampled_from(PROBES), scale=SCALES, strict=st.booleans())
# a via value of 1e200 was once blamed on `observed`: each way of giving one, always tried
@example(probe="values", scale=1e200, strict=False)
@example(probe="standing values", scale=1e200, strict=False)
# predict's robot= once passed unchecked (a joint in the wrong units gave a 1e6 mean)
@example(probe="predict robot", scale=1e6, strict=False)
@example(probe="predict robot", scale=1e6, strict=True)
def test_implausible_inputs_warn_or_are_refused_by_their_name(toy_model, probe, scale, strict):
    import warnings

    model, d = toy_model
    model = ep.EnvironmentAdaptiveIP.load(_saved(model))  # a fresh model: warnings once each
    model.strict_inputs = strict
    name = {"standing values": "values", "predict robot": "robot"}.get(probe, probe)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        try:
            pred = _probe(model, d, probe, scale)
        except ValueError as err:
            event(f"refused {probe}")
            assert str(err).startswith(name), str(err)
            assert not _internal_names(str(err)), str(err)
            return
    event(f"predicted {probe}")
    assert bool(torch.isfinite(pred.mean).all()) and bool(torch.isfinite(pred.std).all())
    ours = [str(w.message) for w in seen if "demonstrations' range" in str(w.message)]
    assert all(m.startswith(f"{name}: DoF") for m in ours), ours
    if scale in (1e3, 1e6, -1e6):  # far beyond one width of the toy's 0-360 px: said
        assert ours and not strict


_SAVED = {}


def _saved(model) -> Path:
    if id(model) not in _SAVED:
        path = Path(tempfile.mkdtemp()) / "m.pt"
        model.save(path)
        _SAVED[id(model)] = path
    return _SAVED[id(model)]


@SMALL
@given(data=st.data())
def test_scaled_checkpoint_values_and_config_sizes_are_refused_or_load_finite(
    saved_model, tmp_path, data
):
    """A state tensor scaled (its shape kept) or a config size made huge: refused with a
    ValueError naming the file, or loaded whole and predicting finitely."""
    raw, d = saved_model
    payload = torch.load(io.BytesIO(raw), weights_only=True)
    if data.draw(st.booleans()):
        key = data.draw(
            st.sampled_from(
                sorted(
                    k
                    for k, v in payload["state_dict"].items()
                    if v.is_floating_point() and v.numel()
                )
            )
        )
        factor = data.draw(st.sampled_from([1e150, 1e-300, -1.0, 0.0, 1e6]))
        payload["state_dict"][key] = payload["state_dict"][key] * factor
    else:
        key = data.draw(
            st.sampled_from(
                ["n_basis", "phase_candidates", "savgol_window", "max_rank", "alpha_y", "tau"]
            )
        )
        # (sizes past the cap whose allocation would still be harmless were the cap lost: the
        # 10**9 of a crafted file is test_trust's, with the allocation guarded)
        payload["config"][key] = data.draw(st.sampled_from([10**5, 5000, 3, 50.0]))
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = tmp_path / "s.pt"
    path.write_bytes(buf.getvalue())
    try:
        model = ep.InteractionPrimitive.load(path)
    except ValueError as err:
        event("load refused")
        assert "s.pt" in str(err)
        return
    event("loaded")
    pred = model.predict(d.test[:1, :20, :1], env=d.test_env[:1])
    assert bool(torch.isfinite(pred.mean).all()) and bool(torch.isfinite(pred.std).all())


# --- recordings that meta.json or the bag layout do not describe ---------------------------------
@pytest.mark.parametrize("edit", ["cut short", "not listed", "entry taken out"])
@settings(SMALL, max_examples=8)
@given(data=st.data())
def test_csv_rows_or_files_that_meta_json_does_not_describe_are_read_whole_or_refused_by_name(
    tmp_path_factory, edit, data
):
    """A file cut short at a row boundary, a CSV that meta.json does not list (a new file, or
    an entry taken out): refused naming the file, or read whole: every CSV a demonstration,
    each over the span of its own rows (never stretched to meta.json's duration)."""
    folder = save_csv(_recording(), tmp_path_factory.mktemp("csv") / "rec")
    rows = {f"demo_{i:03d}.csv": 20 for i in range(3)}  # the file's rows, by file
    if edit == "cut short":
        named = data.draw(st.sampled_from(sorted(rows)))
        # one row less is within the frame a duration to the end of the last frame adds
        keep = data.draw(st.sampled_from([19, 18]) | st.integers(1, 19))
        lines = (folder / named).read_text().splitlines(keepends=True)
        (folder / named).write_text("".join(lines[: 1 + keep]))  # the header and `keep` rows
        rows[named] = keep
    elif edit == "not listed":
        named = data.draw(st.sampled_from(["demo_003.csv", "extra.CSV", "Demo_000.csv"]))
        (folder / named).write_text((folder / "demo_000.csv").read_text())
        rows[named] = 20
    else:
        meta = json.loads((folder / "meta.json").read_text())
        named = meta["demos"].pop(data.draw(st.integers(0, 2)))["file"]
        (folder / "meta.json").write_text(json.dumps(meta))
    event(edit)
    try:
        rec = load_csv(folder)
    except ValueError as err:
        event(f"{edit}: refused")
        assert named in str(err), str(err)
        assert not _internal_names(str(err), folder), str(err)
        return
    event(f"{edit}: read")
    assert rec.human.shape[0] == len(rows)  # no file left out
    # 20 rows 0.05 s apart span 0.95 s; a duration measured to the end of the last frame is one
    # interval more. A stretched file is off by at least one more whole interval; 1e-9 of a
    # second covers the rounding of a few products of dt
    for duration, n in zip(rec.durations.tolist(), (rows[k] for k in sorted(rows)), strict=True):
        assert duration <= n * 0.05 + 1e-9, (duration, n)


ODD_BAGS = [
    *((f"storage {name} without metadata.yaml", name) for name in ("db3", "mcap")),
    *((f"storage {name} without metadata.yaml", name) for name in ("db3.zstd", "mcap.zstd")),
    *(("ROS 1 bag", name) for name in ("odd.BAG", "odd.Bag", "odd.bag")),
    ("ROS 1 bag one level down", "sub/odd.bag"),
    ("ROS 2 bag one level down", "sub/odd"),
]


@pytest.mark.parametrize("odd", ODD_BAGS, ids=[f"{k}: {n}" for k, n in ODD_BAGS])
def test_rosbags_beside_a_good_one_are_read_or_refused_by_name(bags, tmp_path_factory, odd):
    """Beside a good ROS 1 bag: a ROS 2 bag without metadata.yaml (compressed or not), a
    ROS 1 bag whose extension is not lower case, a bag one folder deeper. Each is read (two
    demonstrations) or refused naming it, never skipped."""
    kind, name = odd
    root = tmp_path_factory.mktemp("bags")
    (root / "good.bag").write_bytes(bags["ros1"])
    storage = next(v for k, v in bags.items() if k.endswith(".db3"))
    if kind.startswith("storage"):
        (root / "odd").mkdir()
        (root / "odd" / f"odd_0.{name}").write_bytes(storage)  # (zstd or not: never read)
        named = "odd"
    elif kind == "ROS 2 bag one level down":
        for key, raw in bags.items():
            if key.startswith("ros2/"):
                path = root / name / key.removeprefix("ros2/")
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(raw)
        named = "sub"
    else:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(bags["ros1"])
        named = name.split("/")[0]
    try:
        rec = read_rosbag(root)
    except ValueError as err:
        assert named in str(err).replace(str(root), "<root>"), str(err)
        assert not _internal_names(str(err), root), str(err)
        return
    assert rec.human.shape[0] == 2 and bool(torch.isfinite(rec.demos()).all())


# --- checkpoint values outside the domain the maths needs ----------------------------------------
DOMAIN_EDITS = ["noise_selected", "dmp.widths", "alpha_y", "theta_factor", "theta_mean"]


def _domain_edit(payload: dict, kind: str, data) -> None:
    """One value ``kind`` of a checkpoint moved out of its domain (or to its edge)."""
    sd, cfg = payload["state_dict"], payload["config"]
    if kind == "noise_selected":
        v = data.draw(st.sampled_from([0.0, -0.5, -1e-300, 1e-300, math.nan, math.inf, "empty"]))
        sd[kind] = torch.empty(0) if v == "empty" else torch.full((), v, dtype=torch.float64)
    elif kind == "dmp.widths":
        v = data.draw(st.sampled_from([0.0, -1.0, 1e-300, math.nan, 1.001, 1 + 1e-12]))
        if data.draw(st.booleans()):  # every width, or one
            sd[kind] = sd[kind] * v
        else:
            sd[kind][data.draw(st.integers(0, sd[kind].numel() - 1))] *= v
    elif kind == "alpha_y":
        cfg[kind] = cfg[kind] * data.draw(st.sampled_from([0.5, 2.0, 1.001, 1 + 1e-12]))
    elif kind == "theta_factor":
        v = data.draw(st.sampled_from([1e150, 1e100, 1e-150, math.inf]))
        sd[kind] = sd[kind] * v
    else:
        v = data.draw(st.sampled_from([math.nan, math.inf, 1e200]))
        if data.draw(st.booleans()):
            sd[kind] = torch.full_like(sd[kind], v)
        else:
            sd[kind][data.draw(st.integers(0, sd[kind].numel() - 1))] = v


@pytest.mark.parametrize("kind", DOMAIN_EDITS)
@settings(SMALL, max_examples=8)
@given(data=st.data())
def test_checkpoint_values_outside_their_domain_are_refused_at_load_or_load_finite(
    saved_model, tmp_path, kind, data
):
    """Noise <= 0 or missing, widths <= 0, a config's alpha_y that is not the fit's, a factor
    x 1e150, a NaN in the prior mean: refused at load with a ValueError naming the file (and
    no internal name), or loaded whole, summarised and predicting finitely (not refused at
    predict, nor blamed on the observation)."""
    raw, d = saved_model
    payload = torch.load(io.BytesIO(raw), weights_only=True)
    _domain_edit(payload, kind, data)
    path = tmp_path / "v.pt"
    buf = io.BytesIO()
    torch.save(payload, buf)
    path.write_bytes(buf.getvalue())
    try:
        model = ep.InteractionPrimitive.load(path)
    except ValueError as err:
        event(f"{kind}: load refused")
        assert str(err).startswith(str(path)), str(err)
        assert not _internal_names(str(err), path), str(err)
        return
    event(f"{kind}: loaded")
    model.summary()
    obs, env = d.test[:1, :20, :1], d.test_env[:1]
    pred = model.predict(obs, env=env)
    assert bool(torch.isfinite(pred.mean).all()) and bool(torch.isfinite(pred.std).all())
    if kind in ("dmp.widths", "alpha_y"):
        # the config's basis and gains are the fit's: a file whose widths or alpha_y differ
        # from them (0 or below gave 341-6,140 px, a config alpha_y 2,000 px) loads only where
        # they differ by rounding (here 1e-12 of themselves), and predicts as the file's fit
        # did: to 1e-6 of the trajectory's size, 1e6 times over the first-order effect of a
        # 1e-12 change and 1e5 times below the error of a wrong basis
        path.write_bytes(raw)
        want = ep.InteractionPrimitive.load(path).predict(obs, env=env).mean
        assert float((pred.mean - want).abs().max()) <= 1e-6 * float(want.abs().max())


# --- errors of what is given at run time name the argument that caused them -------------------
NOISES = st.sampled_from(
    [1e-300, 1e-30, 1e-16, 0.0, -1.0, math.nan, math.inf, 1e-12, 1e-6, 1.0, 1e300, "1e-6", None]
)


@pytest.mark.parametrize("where", ["condition", "within_limits", "add_via", "robot"])
@settings(SMALL, max_examples=13)  # each level once
@given(noise=NOISES)
@example(noise=1e-300)  # once "lam must be symmetric PSD"
def test_noise_levels_are_refused_by_their_name_or_condition_finitely(toy_model, where, noise):
    model, d = toy_model
    obs, env, y = d.test[0, :20, :1], d.test_env[0], d.test[0, :, 1]
    name = "robot_noise_var" if where == "robot" else "noise_var"
    try:
        if where == "condition":
            pred = model.predict(obs, env=env).condition([30], [[float(y[30])]], noise_var=noise)
        elif where == "within_limits":
            pred, _ = model.predict(obs, env=env).within_limits([-1e9], [150.0], noise_var=noise)
        else:
            kw = {"robot_noise_var": noise} if where == "robot" else {}
            stream = ep.StreamingPredictor(model, env=env, **kw)
            if where == "add_via":
                stream.add_via(30, [float(y[30])], noise_var=noise)
            for k, f in enumerate(obs):
                stream.observe(f, robot=y[k : k + 1] if where == "robot" else None)
            pred = stream.predict()
    except (ValueError, TypeError) as err:
        event(f"{where}: refused")
        assert str(err).startswith(name), str(err)
        assert not _internal_names(str(err)), str(err)
        return
    event(f"{where}: conditioned")
    assert bool(torch.isfinite(pred.mean).all()) and bool(torch.isfinite(pred.std).all())


@pytest.fixture(scope="module")
def arm_prediction():
    """An IP of Baxter's arm: a partner's 6 observed DoFs, then the 7 joints."""
    from eaip_torch.kinematics import BaxterLeftArm

    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0, 1, 60, dtype=torch.float64)
    amp = torch.rand(8, 13, generator=g, dtype=torch.float64)
    pose = torch.tensor([0.0] * 6 + [0.0, -0.5, 0.0, 1.0, 0.0, 0.5, 0.0], dtype=torch.float64)
    demos = pose + 0.3 * amp[:, None, :] * torch.sin(math.pi * t)[None, :, None]
    model = ep.InteractionPrimitive(list(range(6)), noise_var=1e-2).fit(demos)
    pred = model.predict(demos[0, :20, :6])
    reach = BaxterLeftArm().forward_kinematics(pred.mean[-1, 6:]).position
    return pred, reach


@SMALL
@given(
    scale=st.sampled_from([1.0, 1.0, 1e3, 1e200, -1e200, math.nan]),
    coordinate=st.integers(0, 2),
    joint_dofs=st.none() | st.sampled_from([range(6, 13), range(7), [0, 7, 8], [5]]),
)
@example(scale=1e200, coordinate=0, joint_dofs=None)  # once blamed on `observed`
@example(scale=1.0, coordinate=0, joint_dofs=range(7))  # once converged on the partner's DoFs
def test_gripper_targets_and_joints_are_refused_by_their_name_or_reached(
    arm_prediction, scale, coordinate, joint_dofs
):
    import warnings

    from eaip_torch.kinematics import gripper_via_points

    pred, reach = arm_prediction
    target = reach.clone()
    target[coordinate] *= scale
    partners = joint_dofs is not None and bool(set(joint_dofs) & set(range(6)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a target far away warns (test_trust's)
        try:
            out = gripper_via_points(pred, -1, target, joint_dofs=joint_dofs, max_iterations=2)
        except ValueError as err:
            event("refused")
            name = "joint_dofs" if partners else "targets"
            assert str(err).startswith(name), str(err)
            assert not _internal_names(str(err)), str(err)
            return
    event("conditioned")
    assert not partners, "the partner's DoFs were conditioned as joints"
    assert bool(torch.isfinite(out.prediction.mean).all())


# --- values that stay put ----------------------------------------------------------------------
GIVEN = ["via values", "start", "env", "observed frame", "prediction mean", "latent mean"]


@pytest.mark.parametrize("given", GIVEN)
@settings(SMALL, max_examples=4)
@given(fill=st.sampled_from([-1e4, 0.0, 1e4, math.nan]))
def test_what_a_stream_or_a_prediction_was_given_is_its_own(toy_model, given, fill):
    """Whatever the caller does to a tensor after handing it over (or to a tensor a
    Prediction handed out) changes nothing the stream or the prediction answers."""
    model, d = toy_model
    obs, y = d.test[0, :20, :1], d.test[0, :, 1]

    def answer(spoil: bool):
        env = d.test_env[0].clone()
        start = d.test[0, 0].clone()
        via = y[30:31].clone()
        stream = ep.StreamingPredictor(model, env=env, start=start)
        stream.add_via(30, via)
        frames = [f.clone() for f in obs]
        for f in frames:
            stream.observe(f)
        pred = model.predict(obs, env=d.test_env[0])
        if spoil:
            kept = {"via values": via, "start": start, "env": env, "observed frame": frames[-1]}
            kept |= {"prediction mean": pred.mean, "latent mean": pred.latent_mean}
            kept[given].fill_(fill)
        stream.reset()  # the env and start the stream was given, again
        for f in obs:
            stream.observe(f)
        return stream.predict().mean, pred.condition([45], [[float(y[45])]]).mean

    for got, want in zip(answer(True), answer(False), strict=True):
        assert torch.equal(got, want)


@settings(SMALL, max_examples=8)
@given(data=st.data())
def test_an_in_place_edit_of_a_fitted_buffer_is_what_predicts_and_what_is_saved(
    toy_model, tmp_path, data
):
    """A fitted buffer edited in place: predict refuses it naming the buffer (the value
    outside its domain) or predicts from it, as the model saved and loaded again does."""
    base, d = toy_model
    model = ep.EnvironmentAdaptiveIP.load(_saved(base))  # its own buffers to edit
    name = data.draw(st.sampled_from(["theta_mean", "theta_factor", "loc", "scale", "rate"]))
    buf = getattr(model, name)
    factor = data.draw(st.sampled_from([1.5, 0.0, -1.0, 1e6]))
    if buf.dim() and data.draw(st.booleans()):
        buf.view(-1)[data.draw(st.integers(0, buf.numel() - 1))] *= factor
    else:
        buf.mul_(factor)
    obs, env = d.test[:1, :20, :1], d.test_env[:1]
    try:
        pred = model.predict(obs, env=env)
    except ValueError as err:
        event(f"{name}: refused")
        assert name in str(err) and "changed in place" in str(err), str(err)
        return
    event(f"{name}: taken up")
    model.save(tmp_path / "e.pt")
    back = ep.EnvironmentAdaptiveIP.load(tmp_path / "e.pt").predict(obs, env=env)
    assert torch.equal(back.mean, pred.mean) and torch.equal(back.std, pred.std)
