"""Tests for eaip_torch/data/recordings.py: the Recording schema, its NPZ, CSV and ROS bag files."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import tol
from hypothesis import given, settings
from hypothesis import strategies as st

from eaip_torch.data import (
    HUMAN_NAMES,
    ROBOT_NAMES,
    Recording,
    load_csv,
    load_npz,
    read_rosbag,
    save_csv,
    save_npz,
    write_rosbag,
)

S, T, DT = 3, 40, 0.05
HEIGHTS = [[0.75], [0.80], [0.85]]
START_NS = 1_700_000_000 * 1_000_000_000
# Linear interpolation of a*sin(pi t) sampled every h seconds errs by at most a*pi^2*h^2/8: with
# a = 0.5 that is 1.6e-3 at h = 0.05 s, and the bag readers interpolate twice (grid, then length).
BAG_ATOL = 5e-3
# times read back from text (str(float) is exact) or from integer nanosecond stamps, and their
# spans and means: a few roundings, relative
TIME_REL = tol(size=4)
# a bag's stamps are integer nanoseconds: a span between two of them is exact to 1 ns, and to
# another nanosecond where the writer rounded the times it was given to stamps
STAMP_ABS = 2e-9
# baxter_like_bag's stamps are START_NS plus the times in float64, which rounds them to half its
# spacing there (256 ns): a span between two of them is exact to one spacing and a nanosecond
BAXTER_STAMP_ABS = float(np.spacing(float(START_NS))) * 1e-9 + 1e-9


def interp_bound(y: np.ndarray) -> np.ndarray:
    """The largest error (D,) of linear interpolation between the samples y (N, D), h apart:
    |y''| h^2 / 8, with |y''| h^2 read off the samples' second differences; twice that, as
    the samples read |y''| up to h/2 from its peak (the bound itself is attained: a midpoint
    at the peak of the curvature)."""
    return 2 * np.abs(np.diff(y, 2, axis=0)).max(0) / 8


def hands(t: np.ndarray, s: int) -> np.ndarray:
    """Analytic hand positions (N, 6) of demonstration s at times t (N,) in seconds."""
    return np.stack([0.3 * np.sin(np.pi * t + 0.4 * j + s) + 0.1 * j for j in range(6)], axis=-1)


def joints(t: np.ndarray, s: int) -> np.ndarray:
    """Analytic joint angles (N, 7) of demonstration s at times t (N,) in seconds."""
    return np.stack([0.5 * np.cos(np.pi * t + 0.3 * j - s) - 0.2 * j for j in range(7)], axis=-1)


def make_recording(durations: bool = True) -> Recording:
    t = np.arange(T) * DT
    return Recording(
        human=np.stack([hands(t, s) for s in range(S)]),
        robot=np.stack([joints(t, s) for s in range(S)]),
        env=HEIGHTS,
        dt=DT,
        human_names=list(HUMAN_NAMES),
        robot_names=list(ROBOT_NAMES),
        env_names=["object_height"],
        durations=[DT * (T - 1)] * S if durations else None,
    )


def npz_arrays(rec: Recording) -> dict:
    return {
        "human": rec.human.numpy(),
        "robot": rec.robot.numpy(),
        "env": rec.env.numpy(),
        "dt": np.float64(rec.dt),
        "human_names": np.array(rec.human_names),
        "robot_names": np.array(rec.robot_names),
        "env_names": np.array(rec.env_names),
    }


# ------------------------------------------------------------------------------------------------
# Recording


def test_recording_demos_puts_human_first():
    rec = make_recording()
    demos = rec.demos()
    assert demos.shape == (S, T, 13) and demos.dtype == torch.float64
    assert rec.n_human == 6 and rec.n_robot == 7
    assert torch.equal(demos[..., :6], rec.human) and torch.equal(demos[..., 6:], rec.robot)
    assert "S=3, T=40" in repr(rec)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"human": np.zeros((S, T))}, r"human must have shape \(S, T, n_h\).*got shape \(3, 40\)"),
        ({"robot": np.zeros((S, T - 1, 7))}, r"robot has shape \(3, 39, 7\).*\(S=3, T=40, n_r\)"),
        ({"env": np.zeros((2, 1))}, r"env has shape \(2, 1\).*\(S=3, k\)"),
        ({"human_names": list(HUMAN_NAMES[:5])}, r"human_names has 5 names.*expected 6"),
        ({"robot_names": ["left_hand_x", *ROBOT_NAMES[1:]]}, r"unique.*'left_hand_x'"),
        ({"dt": 0.0}, r"dt must be a finite number > 0"),
        ({"durations": [1.0, 2.0]}, r"durations has shape \(2,\).*expected shape \(3,\)"),
        ({"durations": [1.0, -2.0, 1.0]}, r"durations must all be > 0"),
        ({"human": np.full((S, T, 6), np.nan)}, r"human contains 720 NaN"),
        ({"human": np.zeros((S, 1, 6)), "robot": np.zeros((S, 1, 7))}, r"at least 2 frames"),
    ],
)
def test_recording_rejects_inconsistent_fields(change, match):
    fields = {**make_recording().__dict__, **change}
    with pytest.raises(ValueError, match=match):
        Recording(**fields)


def test_recording_rejects_a_bare_string_as_names():
    fields = {**make_recording().__dict__, "env_names": "object_height"}
    with pytest.raises(TypeError, match="env_names must be a list of str"):
        Recording(**fields)


# ------------------------------------------------------------------------------------------------
# NPZ


@pytest.mark.parametrize("durations", [True, False])
def test_npz_round_trip_is_exact(tmp_path, durations):
    rec = make_recording(durations)
    path = save_npz(rec, tmp_path / "rec.npz")
    back = load_npz(path)
    assert torch.equal(back.demos(), rec.demos()) and torch.equal(back.env, rec.env)
    assert back.dt == rec.dt
    assert (back.human_names, back.robot_names, back.env_names) == (
        rec.human_names,
        rec.robot_names,
        rec.env_names,
    )
    if durations:
        assert torch.equal(back.durations, rec.durations)
    else:
        assert back.durations is None


def test_npz_refuses_object_arrays_without_unpickling(tmp_path):
    arrays = npz_arrays(make_recording())
    arrays["human_names"] = np.array(list(HUMAN_NAMES), dtype=object)
    np.savez(tmp_path / "obj.npz", **arrays)  # savez pickles object arrays by default
    with pytest.raises(ValueError, match=r"obj\.npz: key 'human_names' holds an object array"):
        load_npz(tmp_path / "obj.npz")


def test_npz_refuses_a_pickled_file(tmp_path):
    np.save(tmp_path / "pickled.npy", np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match=r"pickled\.npy: not an NPZ archive"):
        load_npz(tmp_path / "pickled.npy")


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"env": None}, r"missing key\(s\) \['env'\]; the archive has keys"),
        ({"human": np.zeros((S, T))}, r"bad\.npz: human must have shape \(S, T, n_h\)"),
        ({"robot": np.zeros((S, T - 1, 7))}, r"bad\.npz: robot has shape \(3, 39, 7\)"),
        ({"dt": np.array([0.05, 0.05])}, r"'dt' must be a scalar, got shape \(2,\)"),
        ({"env_names": np.array([b"object_height"])}, r"'env_names' must be a 1-D unicode"),
        ({"human": np.array(["a"] * 6).reshape(1, 1, 6)}, r"'human' must hold numbers"),
    ],
)
def test_npz_bad_files_name_the_file_and_key(tmp_path, change, match):
    arrays = npz_arrays(make_recording())
    for key, value in change.items():
        if value is None:
            del arrays[key]
        else:
            arrays[key] = value
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(ValueError, match=match):
        load_npz(tmp_path / "bad.npz")


def test_npz_nan_names_the_file(tmp_path):
    arrays = npz_arrays(make_recording())
    arrays["robot"][1, 5, 2] = np.nan
    np.savez(tmp_path / "nan.npz", **arrays)
    with pytest.raises(ValueError, match=r"nan\.npz: robot contains 1 NaN"):
        load_npz(tmp_path / "nan.npz")


@settings(max_examples=15, deadline=None)
@given(
    s=st.integers(1, 3),
    t=st.integers(2, 6),
    n_h=st.integers(0, 3),
    n_r=st.integers(1, 3),
    k=st.integers(0, 2),
    seed=st.integers(0, 2**31),
)
def test_npz_and_csv_round_trip_any_shape(s, t, n_h, n_r, k, seed):
    rng = np.random.default_rng(seed)
    rec = Recording(
        human=rng.normal(size=(s, t, n_h)),
        robot=rng.normal(size=(s, t, n_r)),
        env=rng.normal(size=(s, k)),
        dt=0.1,
        human_names=[f"h{i}" for i in range(n_h)],
        robot_names=[f"r{i}" for i in range(n_r)],
        env_names=[f"e{i}" for i in range(k)],
    )
    with tempfile.TemporaryDirectory() as tmp:
        for back in (
            load_npz(save_npz(rec, Path(tmp) / "r.npz")),
            load_csv(save_csv(rec, Path(tmp) / "csv"), length=t),
        ):
            assert torch.equal(back.demos(), rec.demos()), back
            assert torch.equal(back.env, rec.env)


# ------------------------------------------------------------------------------------------------
# CSV folder


def write_csv_folder(folder: Path, lengths, dt=DT, env=HEIGHTS, edit=None) -> list[float]:
    """A hand-made CSV folder with demos of the given numbers of rows; returns their spans."""
    folder.mkdir()
    demos = []
    for s, n in enumerate(lengths):
        t = np.arange(n) * dt
        rows = np.concatenate([t[:, None], hands(t, s), joints(t, s)], axis=-1).tolist()
        if edit is not None:
            rows = edit(s, rows)
        with open(folder / f"demo_{s:03d}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["t", *HUMAN_NAMES, *ROBOT_NAMES])
            w.writerows(rows)
        demos.append({"file": f"demo_{s:03d}.csv", "env": env[s]})
    meta = {
        "dt": dt,
        "human_names": list(HUMAN_NAMES),
        "robot_names": list(ROBOT_NAMES),
        "env_names": ["object_height"],
        "demos": demos,
    }
    (folder / "meta.json").write_text(json.dumps(meta))
    return [(n - 1) * dt for n in lengths]


def test_csv_round_trip_is_exact(tmp_path):
    rec = make_recording()
    back = load_csv(save_csv(rec, tmp_path / "rec"))
    assert sorted(p.name for p in (tmp_path / "rec").iterdir()) == [
        "demo_000.csv",
        "demo_001.csv",
        "demo_002.csv",
        "meta.json",
    ]
    assert torch.equal(back.demos(), rec.demos()) and torch.equal(back.env, rec.env)
    assert back.dt == pytest.approx(rec.dt, rel=TIME_REL, abs=0)
    assert torch.equal(back.durations, rec.durations)
    assert back.human_names == rec.human_names and back.robot_names == rec.robot_names


def test_csv_files_with_a_byte_order_mark_read_as_without(tmp_path):
    """Excel's "CSV UTF-8" and Notepad write a byte-order mark: each file of the folder read
    with one reads as it does without it."""
    rec = make_recording()
    folder = save_csv(rec, tmp_path / "rec")
    for f in folder.iterdir():
        f.write_bytes(b"\xef\xbb\xbf" + f.read_bytes())
    back = load_csv(folder)
    assert torch.equal(back.demos(), rec.demos()) and back.human_names == rec.human_names


def test_names_that_would_not_read_back_from_a_csv_header_are_refused(tmp_path):
    """A CSV header's cells are read stripped: a name with white space at either end would
    save and then fail to load, so a Recording refuses it; a folder where a demonstration
    file should be, and an NPZ path that is a folder, are named as folders."""
    fields = dict(make_recording().__dict__)
    fields["human_names"] = [" " + fields["human_names"][0], *fields["human_names"][1:]]
    with pytest.raises(ValueError, match=r"^human_names must not begin or end with white space"):
        Recording(**fields)
    folder = save_csv(make_recording(), tmp_path / "rec")
    (folder / "demo_001.csv").unlink()
    (folder / "demo_001.csv").mkdir()
    with pytest.raises(ValueError, match=r"demo_001.csv is listed in meta.json .* is a folder"):
        load_csv(folder)
    with pytest.raises(ValueError, match=r"is a folder, not a file"):
        load_npz(folder)


@pytest.mark.parametrize(("length", "expected"), [(None, 41), (25, 25)])
def test_csv_demos_of_different_lengths_become_uniform(tmp_path, length, expected):
    lengths = [30, 41, 50]
    spans = write_csv_folder(tmp_path / "rec", lengths=lengths)
    rec = load_csv(tmp_path / "rec", length=length)
    assert rec.human.shape == (3, expected, 6) and rec.robot.shape == (3, expected, 7)
    assert rec.durations.tolist() == pytest.approx(spans, rel=TIME_REL, abs=0)
    assert rec.dt == pytest.approx(np.mean(spans) / (expected - 1), rel=TIME_REL, abs=0)
    assert rec.env.tolist() == HEIGHTS
    for s, span in enumerate(spans):
        t = np.linspace(0, span, expected)
        # time scaling interpolates linearly between the rows, DT apart (measured up to 0.50
        # of interp_bound)
        rows = np.arange(lengths[s]) * DT
        assert (np.abs(rec.human[s].numpy() - hands(t, s)) <= interp_bound(hands(rows, s))).all()
        assert (np.abs(rec.robot[s].numpy() - joints(t, s)) <= interp_bound(joints(rows, s))).all()
        # time scaling keeps the first and last recorded frame, to a rounding of the times
        # (measured 0)
        ends = joints(np.array([0, span]), s)
        atol = tol(size=4) * np.abs(ends).max()
        assert np.allclose(rec.robot[s, [0, -1]], ends, rtol=0, atol=atol)


def _nan_at_line_5(s, rows):
    if s == 1:
        rows[3][7] = float("nan")  # data row 4 = line 5, column 7 = left_s0
    return rows


def _short_row(s, rows):
    if s == 2:
        rows[2] = rows[2][:-1]
    return rows


def _dropped_frame(s, rows):
    if s == 1:
        del rows[6]  # line 8 goes missing, so line 8 is 2 dt after line 7
    return rows


def _backwards_time(s, rows):
    if s == 0:
        rows[5][0] = rows[3][0]
    return rows


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (
            _nan_at_line_5,
            r"demo_001\.csv: 1 NaN or inf value\(s\), the first in column 'left_s0' at line 5",
        ),
        (_short_row, r"demo_002\.csv: line 4 has 13 fields, expected 14"),
        (_dropped_frame, r"demo_001\.csv: rows must be evenly spaced, but line 8 comes 0\.1 s"),
        (_backwards_time, r"demo_000\.csv: column 't' must be strictly increasing.*line 7"),
    ],
)
def test_csv_bad_rows_name_the_file_and_line(tmp_path, edit, match):
    write_csv_folder(tmp_path / "rec", lengths=[20, 20, 20], edit=edit)
    with pytest.raises(ValueError, match=match):
        load_csv(tmp_path / "rec")


def test_csv_bad_meta_and_header(tmp_path):
    write_csv_folder(tmp_path / "rec", lengths=[20, 20, 20])
    meta_path = tmp_path / "rec" / "meta.json"
    meta = json.loads(meta_path.read_text())

    meta_path.write_text(json.dumps({**meta, "dt": 0.1}))
    with pytest.raises(ValueError, match=r"rows are 0\.05 s apart .* meta\.json gives dt = 0\.1"):
        load_csv(tmp_path / "rec")

    meta_path.write_text(json.dumps({k: v for k, v in meta.items() if k != "robot_names"}))
    with pytest.raises(ValueError, match=r"meta\.json: missing key\(s\) \['robot_names'\]"):
        load_csv(tmp_path / "rec")

    meta_path.write_text(json.dumps({**meta, "robot_names": list(ROBOT_NAMES[::-1])}))
    with pytest.raises(ValueError, match=r"demo_000\.csv: header must be t,left_hand_x"):
        load_csv(tmp_path / "rec")

    demos = [dict(d) for d in meta["demos"]]
    demos[1]["env"] = [0.8, 0.1]
    meta_path.write_text(json.dumps({**meta, "demos": demos}))
    with pytest.raises(ValueError, match=r"demos\[1\]\.env must list one value per env name"):
        load_csv(tmp_path / "rec")


def _set_meta(folder: Path, edit) -> None:
    meta_path = folder / "meta.json"
    meta = json.loads(meta_path.read_text())
    edit(meta)
    meta_path.write_text(json.dumps(meta))


def test_csv_cut_short_at_a_row_boundary_is_refused_not_stretched(tmp_path):
    """36 rows (1.75 s) with meta.json's duration 2.95 s: refused, where it was read as 2.95 s."""
    write_csv_folder(tmp_path / "rec", lengths=[60, 60, 36])

    def durations(meta):
        for d in meta["demos"]:
            d["duration"] = 2.95

    _set_meta(tmp_path / "rec", durations)
    with pytest.raises(
        ValueError, match=r"demo_002\.csv: its 36 rows span 1\.75 s .*duration = 2\.95 s"
    ):
        load_csv(tmp_path / "rec")


@pytest.mark.parametrize(
    ("frames_off", "ok"), [(-1.0, True), (1.0, True), (-2.0, False), (2, False)]
)
def test_csv_duration_must_match_the_rows_to_a_frame(tmp_path, frames_off, ok):
    """1.5 frame intervals: a duration measured to the end of the last frame (one interval more)
    is read; two rows missing (or two beyond the duration) are not."""
    spans = write_csv_folder(tmp_path / "rec", lengths=[40, 40, 40])

    def durations(meta):
        meta["demos"][1]["duration"] = spans[1] + frames_off * DT

    _set_meta(tmp_path / "rec", durations)
    if ok:
        rec = load_csv(tmp_path / "rec")
        want = spans[1] + frames_off * DT
        assert rec.durations[1] == pytest.approx(want, rel=TIME_REL, abs=0)
    else:
        with pytest.raises(ValueError, match=r"demo_001\.csv: its 40 rows span 1\.95 s"):
            load_csv(tmp_path / "rec")


def test_csv_round_trip_of_demonstrations_of_different_durations(tmp_path):
    """Time-scaled frames of demonstrations of 1, 1.5 and 2.5 s: each file's rows span its own
    duration (its entry gives its dt), so the reader's check holds and nothing is stretched."""
    base = make_recording()
    rec = Recording(**{**base.__dict__, "durations": [1.0, 1.5, 2.5], "dt": 5.0 / 3 / (T - 1)})
    folder = save_csv(rec, tmp_path / "rec")
    back = load_csv(folder)
    assert torch.equal(back.demos(), rec.demos())
    assert back.durations.tolist() == pytest.approx([1.0, 1.5, 2.5], rel=TIME_REL, abs=0)
    assert back.dt == pytest.approx(rec.dt, rel=TIME_REL, abs=0)
    with open(folder / "demo_002.csv") as f:
        last = list(csv.reader(f))[-1]
    assert float(last[0]) == pytest.approx(2.5, rel=TIME_REL, abs=0)


@pytest.mark.parametrize("name", ["demo_003.csv", "extra.CSV"])
def test_csv_file_that_meta_does_not_list_is_refused_with_its_name(tmp_path, name):
    """A file without an entry has no env row: it is named, never left out of the recording."""
    write_csv_folder(tmp_path / "rec", lengths=[20, 20, 20])
    (tmp_path / "rec" / name).write_text((tmp_path / "rec" / "demo_000.csv").read_text())
    (tmp_path / "rec" / ".demo_000.csv.swp").write_text("an editor's, hidden: not a demo")
    (tmp_path / "rec" / "notes.txt").write_text("not a CSV")
    with pytest.raises(ValueError, match=rf"\['{name}'\] are not listed in meta\.json"):
        load_csv(tmp_path / "rec")
    (tmp_path / "rec" / name).unlink()
    assert load_csv(tmp_path / "rec").human.shape[0] == 3


# ------------------------------------------------------------------------------------------------
# ROS bags

BAG_KINDS = [(2, "sqlite3"), (2, "mcap"), (1, "sqlite3")]


@pytest.mark.parametrize(("ros_version", "storage"), BAG_KINDS)
def test_rosbag_round_trip(tmp_path, ros_version, storage):
    rec = make_recording()
    paths = write_rosbag(rec, tmp_path / "bags", ros_version=ros_version, storage=storage)
    suffix = ".bag" if ros_version == 1 else ""
    assert [p.name for p in paths] == [f"demo_{s:03d}{suffix}" for s in range(S)]

    back = read_rosbag(tmp_path / "bags", length=T)  # env comes from /env/object_height
    assert back.human.shape == rec.human.shape and back.robot.shape == rec.robot.shape
    assert (back.demos() - rec.demos()).abs().max() < BAG_ATOL
    # the first and last frames are samples, not interpolations: to a rounding of the times
    # (measured 0)
    ends = rec.demos()[:, [0, -1]]
    atol = tol(size=4) * float(ends.abs().max())
    assert torch.allclose(back.demos()[:, [0, -1]], ends, rtol=0, atol=atol)
    assert torch.allclose(back.env, rec.env, atol=0)
    assert back.durations.tolist() == pytest.approx(rec.durations.tolist(), rel=0, abs=STAMP_ABS)
    assert back.dt == pytest.approx(DT, rel=0, abs=STAMP_ABS / (T - 1))  # a span over T - 1
    assert back.human_names == list(HUMAN_NAMES) and back.robot_names == list(ROBOT_NAMES)
    assert back.env_names == ["object_height"]

    # by default the demos keep the 30 Hz grid: round(1.95 s * 30) + 1 frames
    default = read_rosbag(paths, env=[[1.0], [2.0], [3.0]])
    assert default.human.shape == (S, 59, 6)
    assert default.env.tolist() == [[1.0], [2.0], [3.0]]


def write_bag(path: Path, ros_version: int, messages) -> None:
    """A bag from (topic, msgtype, record_ns, message factory(types, header)) tuples."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
    serialize = ts.serialize_ros1 if ros_version == 1 else ts.serialize_cdr
    types = ts.types

    def header(stamp_ns):
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        extra = {"seq": 0} if ros_version == 1 else {}
        stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
        return types["std_msgs/msg/Header"](**extra, stamp=stamp, frame_id="base")

    writer = Writer1(path) if ros_version == 1 else Writer2(path, version=9)
    with writer:
        connections = {}
        for topic, msgtype, record_ns, make in sorted(messages, key=lambda m: m[2]):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            msg = make(types, header)
            writer.write(connections[topic], int(record_ns), serialize(msg, msgtype))


def point_msgs(topic, stamps_ns, values, record_delay_ns=0):
    def factory(stamp, v):
        def make(types, header):
            x, y, z = map(float, v)
            point = types["geometry_msgs/msg/Point"](x=x, y=y, z=z)
            return types["geometry_msgs/msg/PointStamped"](header=header(stamp), point=point)

        return make

    return [
        (topic, "geometry_msgs/msg/PointStamped", stamp + record_delay_ns, factory(stamp, v))
        for stamp, v in zip(stamps_ns, values)
    ]


def joint_msgs(topic, stamps_ns, names, positions, record_delay_ns=0):
    def factory(stamp, p):
        def make(types, header):
            return types["sensor_msgs/msg/JointState"](
                header=header(stamp),
                name=list(names),
                position=np.asarray(p, dtype=np.float64),
                velocity=np.zeros(0),
                effort=np.zeros(0),
            )

        return make

    return [
        (topic, "sensor_msgs/msg/JointState", stamp + record_delay_ns, factory(stamp, p))
        for stamp, p in zip(stamps_ns, positions)
    ]


def baxter_like_bag(path, ros_version, s, hand_span, joint_span, hand_hz=100.0, joint_hz=37.0):
    """Hands at hand_hz and joints at joint_hz over different spans (s after START_NS).

    Like Baxter's /robot/joint_states the joint messages name more joints than the left arm, in
    another order, interleaved with gripper states, and are recorded 50 ms after their stamps.
    """
    t_h = np.arange(hand_span[0], hand_span[1] + 1e-9, 1 / hand_hz)
    t_j = np.arange(joint_span[0], joint_span[1] + 1e-9, 1 / joint_hz)
    # (START_NS + a float is a float64: these stamps are rounded to BAXTER_STAMP_ABS / 2)
    ns = lambda t: (START_NS + np.round(t * 1e9)).astype(np.int64)  # noqa: E731
    h = hands(t_h, s)
    names = ["head_pan", "right_s0", *ROBOT_NAMES[::-1]]
    positions = np.concatenate([np.zeros((len(t_j), 2)), joints(t_j, s)[:, ::-1]], axis=-1)
    messages = [
        *point_msgs("/human/left_hand", ns(t_h), h[:, :3]),
        *point_msgs("/human/right_hand", ns(t_h), h[:, 3:]),
        *joint_msgs("/robot/joint_states", ns(t_j), names, positions, 50_000_000),
        *joint_msgs("/robot/joint_states", ns(t_j[::3]) + 1, ["l_gripper"], [[0.01]] * 99),
    ]
    write_bag(path, ros_version, messages)


@pytest.mark.parametrize("ros_version", [2, 1])
def test_rosbag_synchronises_streams_on_header_stamps(tmp_path, ros_version):
    suffix = ".bag" if ros_version == 1 else ""
    paths = [tmp_path / f"d{s}{suffix}" for s in range(2)]
    for s, path in enumerate(paths):
        baxter_like_bag(path, ros_version, s, hand_span=(0.0, 2.0), joint_span=(0.13, 2.4 + s))
    rec = read_rosbag(paths, env=[[0.7], [0.8]])

    # overlap [0.13, 2.0] s -> round(1.87 * 30) + 1 = 57 grid frames
    assert rec.human.shape == (2, 57, 6) and rec.robot.shape == (2, 57, 7)
    assert rec.durations.tolist() == pytest.approx([1.87, 1.87], rel=0, abs=BAXTER_STAMP_ABS)
    assert rec.dt == pytest.approx(1.87 / 56, rel=0, abs=BAXTER_STAMP_ABS / 56)
    t = np.linspace(0.13, 2.0, 57)
    # each stream interpolated linearly onto the grid from its own samples, 1 / hand_hz and
    # 1 / joint_hz apart
    hand_t, joint_t = np.arange(0.0, 2.0, 0.01), np.arange(0.13, 2.4, 1 / 37.0)
    for s in range(2):
        hand_err = interp_bound(hands(hand_t, s))
        assert (np.abs(rec.human[s].numpy() - hands(t, s)) <= hand_err).all()
        joint_err = interp_bound(joints(joint_t, s))
        assert (np.abs(rec.robot[s].numpy() - joints(t, s)) <= joint_err).all()

    # the record times lag the joint stamps by 50 ms: synchronising on them misaligns the
    # joints by 50 ms times their speed, up to 0.5 pi rad/s: 0.079 rad, far above the
    # interpolation's bound (9e-4)
    lagged = read_rosbag(paths, env=[[0.7], [0.8]], use_header_stamps=False)
    assert lagged.durations[0] == pytest.approx(1.87 - 0.05, rel=0, abs=BAXTER_STAMP_ABS)
    t = np.linspace(0.13 + 0.05, 2.0, lagged.robot.shape[1])
    assert (np.abs(lagged.human[0].numpy() - hands(t, 0)) <= interp_bound(hands(hand_t, 0))).all()
    assert np.abs(lagged.robot[0].numpy() - joints(t, 0)).max() > 0.05


def test_rosbag_missing_topic_lists_the_topics_there(tmp_path):
    rec = make_recording()
    write_rosbag(rec, tmp_path / "bags", hand_topics=("/human/left_hand", "/human/rhand"))
    with pytest.raises(
        ValueError,
        match=r"demo_000: topic\(s\) \['/human/right_hand'\] not found; the bag has topics "
        r".*/human/rhand \(geometry_msgs/msg/PointStamped\)",
    ):
        read_rosbag(tmp_path / "bags")


def test_rosbag_missing_env_topic_unless_env_given(tmp_path):
    rec = make_recording()
    write_rosbag(rec, tmp_path / "bags", env_topics=["/env/table_height"])
    with pytest.raises(ValueError, match=r"\['/env/object_height'\] not found"):
        read_rosbag(tmp_path / "bags")
    back = read_rosbag(tmp_path / "bags", env=HEIGHTS)
    assert back.env.tolist() == HEIGHTS
    back = read_rosbag(tmp_path / "bags", env_topics=["/env/table_height"])
    assert back.env.tolist() == HEIGHTS and back.env_names == ["table_height"]


def test_rosbag_bad_arguments(tmp_path):
    rec = make_recording()
    write_rosbag(rec, tmp_path / "bags", ros_version=1)
    with pytest.raises(ValueError, match=r"env has 1 rows but 3 bags were given"):
        read_rosbag(tmp_path / "bags", env=[[0.7]])
    with pytest.raises(ValueError, match=r"env has 2 columns; pass env_names"):
        read_rosbag(tmp_path / "bags", env=np.ones((3, 2)))
    with pytest.raises(ValueError, match=r"missing \['left_w3'\]"):
        read_rosbag(tmp_path / "bags", joint_names=[*ROBOT_NAMES[:-1], "left_w3"])
    with pytest.raises(ValueError, match=r"has 6 human DoFs but 1 hand topics take 3"):
        write_rosbag(rec, tmp_path / "more", hand_topics=["/human/left_hand"])


def test_rosbag_without_overlap(tmp_path):
    baxter_like_bag(tmp_path / "d.bag", 1, 0, hand_span=(0.0, 1.0), joint_span=(1.5, 2.5))
    with pytest.raises(ValueError, match=r"d\.bag: the streams do not overlap in time"):
        read_rosbag([tmp_path / "d.bag"], env=[[0.7]])


def test_rosbag_nan_and_mismatched_joint_state(tmp_path):
    stamps = START_NS + np.arange(10) * 50_000_000
    points = np.ones((10, 3))
    points[4, 1] = np.nan
    arm = np.zeros((10, 7))
    write_bag(
        tmp_path / "nan",
        2,
        [
            *point_msgs("/human/left_hand", stamps, points),
            *point_msgs("/human/right_hand", stamps, np.ones((10, 3))),
            *joint_msgs("/robot/joint_states", stamps, ROBOT_NAMES, arm),
        ],
    )
    with pytest.raises(ValueError, match=r"nan: topic /human/left_hand has 1 NaN or inf"):
        read_rosbag([tmp_path / "nan"], env=[[0.7]])

    write_bag(
        tmp_path / "short",
        2,
        [
            *point_msgs("/human/left_hand", stamps, np.ones((10, 3))),
            *point_msgs("/human/right_hand", stamps, np.ones((10, 3))),
            *joint_msgs("/robot/joint_states", stamps, ROBOT_NAMES, arm[:, :6]),
        ],
    )
    with pytest.raises(ValueError, match=r"short: a /robot/joint_states message .* 7 names but 6"):
        read_rosbag([tmp_path / "short"], env=[[0.7]])


def test_rosbag_unreadable_file(tmp_path):
    (tmp_path / "bags").mkdir()
    (tmp_path / "bags" / "broken.bag").write_bytes(b"not a bag at all")
    with pytest.raises(ValueError, match=r"broken\.bag: not a readable ROS bag"):
        read_rosbag(tmp_path / "bags", env=[[0.7]])
    with pytest.raises(ValueError, match=r"holds folder\(s\) of ROS bags one level down.*bags"):
        read_rosbag(tmp_path)
    (tmp_path / "bags" / "broken.bag").unlink()
    with pytest.raises(ValueError, match=r"holds no ROS bags"):
        read_rosbag(tmp_path)


@pytest.mark.parametrize("storage", ["demo_003_0.db3.zstd", "demo_003_0.mcap.zstd"])
def test_rosbag_compressed_bag_without_metadata_is_refused_with_its_name(tmp_path, storage):
    """`ros2 bag record --compression-mode file` leaves *.db3.zstd (or *.mcap.zstd) files and,
    when interrupted, no metadata.yaml: that bag is an error naming it, never skipped."""
    write_rosbag(make_recording(), tmp_path / "bags", ros_version=2)
    broken = tmp_path / "bags" / "demo_003"
    broken.mkdir()
    (broken / storage).write_bytes(b"(zstd-compressed storage)")
    with pytest.raises(ValueError, match=r"incomplete ROS bag\(s\) .*demo_003.*metadata\.yaml"):
        read_rosbag(tmp_path / "bags")
    with pytest.raises(ValueError, match=r"demo_003"):
        read_rosbag(broken, env=[[0.7]])
    with pytest.warns(UserWarning, match=r"skipped 1 incomplete bag.*demo_003"):
        assert read_rosbag(tmp_path / "bags", skip_incomplete=True).human.shape[0] == S


def test_rosbag_ros1_bag_with_an_upper_case_extension_is_read(tmp_path):
    rec = make_recording()
    paths = write_rosbag(rec, tmp_path / "bags", ros_version=1)
    paths[1].rename(paths[1].with_suffix(".BAG"))
    back = read_rosbag(tmp_path / "bags", length=T)
    assert back.human.shape[0] == S
    assert (back.demos() - rec.demos()).abs().max() < BAG_ATOL
    one = read_rosbag([tmp_path / "bags" / "demo_001.BAG"], length=T)
    assert torch.equal(one.demos()[0], back.demos()[1])


def test_rosbag_folder_of_bags_one_level_down_is_refused_with_its_name(tmp_path):
    rec = make_recording()
    write_rosbag(rec, tmp_path / "bags", ros_version=1)
    write_rosbag(rec, tmp_path / "bags" / "session_2", ros_version=1)
    with pytest.raises(ValueError, match=r"bags one level down.*session_2"):
        read_rosbag(tmp_path / "bags")
    assert read_rosbag(tmp_path / "bags" / "session_2").human.shape[0] == S
    (tmp_path / "bags" / "plots").mkdir()  # a folder without bags is no demonstration
    (tmp_path / "bags" / "plots" / "fig.png").write_bytes(b"")
    (tmp_path / "bags" / "session_2").rename(tmp_path / "session_2")
    assert read_rosbag(tmp_path / "bags").human.shape[0] == S


def test_rosbags_is_optional(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "rosbags", None)
    with pytest.raises(ImportError, match=r"pip install 'eaip_torch\[ros\]'"):
        read_rosbag(tmp_path)
    with pytest.raises(ImportError, match=r"pip install 'eaip_torch\[ros\]'"):
        write_rosbag(make_recording(), tmp_path / "bags")


def test_importing_the_data_package_imports_no_optional_dependency():
    code = (
        "import sys, eaip_torch.data; "
        "bad = sorted({m.split('.')[0] for m in sys.modules} & {'rosbags', 'hydra', 'lightning'}); "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------------------------------------
# Atomic writes


def test_save_npz_failing_midway_leaves_no_file(tmp_path, monkeypatch):
    def half_write(f, **arrays):
        f.write(b"PK\x03\x04 half an archive")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", half_write)
    with pytest.raises(OSError, match="disk full"):
        save_npz(make_recording(), tmp_path / "rec.npz")
    assert list(tmp_path.iterdir()) == []


def test_save_npz_failing_overwrite_keeps_the_old_file(tmp_path, monkeypatch):
    rec = make_recording()
    save_npz(rec, tmp_path / "rec.npz")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        save_npz(rec, tmp_path / "rec.npz")
    monkeypatch.setattr(np, "savez", lambda f, **a: (_ for _ in ()).throw(OSError("disk full")))
    with pytest.raises(OSError, match="disk full"):
        save_npz(rec, tmp_path / "rec.npz", overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["rec.npz"]
    assert torch.equal(load_npz(tmp_path / "rec.npz").demos(), rec.demos())


def test_save_csv_failing_midway_leaves_no_folder(tmp_path, monkeypatch):
    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(json, "dump", fail)  # after every demo_XXX.csv is written
    with pytest.raises(OSError, match="disk full"):
        save_csv(make_recording(), tmp_path / "rec")
    assert list(tmp_path.iterdir()) == []


def test_save_csv_failing_overwrite_keeps_the_old_folder(tmp_path, monkeypatch):
    rec = make_recording()
    save_csv(rec, tmp_path / "rec")
    with pytest.raises(FileExistsError, match="not empty; pass overwrite=True"):
        save_csv(rec, tmp_path / "rec")
    monkeypatch.setattr(json, "dump", lambda *a, **k: (_ for _ in ()).throw(OSError("full")))
    with pytest.raises(OSError, match="full"):
        save_csv(rec, tmp_path / "rec", overwrite=True)
    monkeypatch.undo()
    assert [p.name for p in tmp_path.iterdir()] == ["rec"]
    assert torch.equal(load_csv(tmp_path / "rec").demos(), rec.demos())

    changed = Recording(**{**rec.__dict__, "env": torch.zeros(S, 1)})
    save_csv(changed, tmp_path / "rec", overwrite=True)
    assert [p.name for p in tmp_path.iterdir()] == ["rec"]
    assert load_csv(tmp_path / "rec").env.tolist() == [[0.0]] * S


@pytest.mark.parametrize(("ros_version", "storage"), BAG_KINDS)
def test_write_rosbag_failing_midway_leaves_no_folder(tmp_path, monkeypatch, ros_version, storage):
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import Writer as Writer2

    cls = Writer1 if ros_version == 1 else Writer2
    original, calls = cls.write, []

    def write_then_fail(self, *args):
        calls.append(1)
        if len(calls) > 200:  # inside the second bag
            raise OSError("disk full")
        original(self, *args)

    monkeypatch.setattr(cls, "write", write_then_fail)
    with pytest.raises(OSError, match="disk full"):
        write_rosbag(make_recording(), tmp_path / "bags", ros_version=ros_version, storage=storage)
    assert list(tmp_path.iterdir()) == []


def test_a_recording_as_experiment_data_checks_its_split_and_rate():
    """test_fraction and rate_hz are numbers (a str named them not), rate_hz a finite rate
    > 0 (a negative one was clamped to 3-frame demonstrations and blamed on the eval lengths);
    test_fraction=0 trains on every demonstration and says that its test split is in-sample."""
    import warnings

    from eaip_torch.experiment import recording_experiment_data

    rec = make_recording()
    for kw, err, match in (
        ({"test_fraction": "abc"}, TypeError, r"^test_fraction must be a number, got str"),
        ({"rate_hz": -1.0}, ValueError, r"^rate_hz must be a finite frame rate > 0"),
        ({"rate_hz": float("nan")}, ValueError, r"^rate_hz must be a finite frame rate > 0"),
        ({"rate_hz": True}, TypeError, r"^rate_hz must be a number"),
    ):
        with pytest.raises(err, match=match):
            recording_experiment_data(rec, **kw)
    with pytest.warns(UserWarning, match=r"test_fraction=0: .* its metrics are in-sample"):
        data = recording_experiment_data(rec, test_fraction=0.0)
    assert data.train.demos.shape[0] == S
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        recording_experiment_data(rec, test_fraction=0.34)  # one held out: no warning
