"""Real demonstration recordings: the [`Recording`][eaip_torch.data.recordings.Recording] schema and
its NPZ, CSV and ROS bag files.

A recording holds S demonstrations of one human-robot task, each time-scaled to a common length of
T frames (the paper time-scales every demonstration this way before fitting, Section III-B):

=============  ============  ======================================================================
field          shape         meaning
=============  ============  ======================================================================
human          (S, T, n_h)   partner DoFs; default left-hand xyz then right-hand xyz (m, base frame)
robot          (S, T, n_r)   robot DoFs; default the 7 Baxter left-arm joint angles (rad): left_s0,
                             left_s1, left_e0, left_e1, left_w0, left_w1, left_w2
env            (S, k)        environment parameters e of each demonstration (e.g. object height, m)
dt             float         seconds per frame after time scaling
durations      (S,) or None  each demonstration's duration in seconds before time scaling (phase
                             estimation needs it)
human_names,   list of str   one name per column of human, robot and env
robot_names,
env_names
=============  ============  ======================================================================

When demonstrations of different durations are time-scaled to T frames their frame intervals
differ; ``dt`` is then the mean interval, ``mean(durations) / (T - 1)``.

File formats
------------
**NPZ** ([`load_npz`][eaip_torch.data.recordings.load_npz],
[`save_npz`][eaip_torch.data.recordings.save_npz]): one ``.npz`` archive holding the float64 arrays
``human`` (S, T, n_h), ``robot`` (S, T, n_r), ``env`` (S, k), ``dt`` (0-d), optional ``durations``
(S,), and the unicode string arrays ``human_names``, ``robot_names``, ``env_names``. It is read with
``allow_pickle=False``: an archive holding object arrays is refused, never unpickled. Other keys are
ignored.

**CSV folder** ([`load_csv`][eaip_torch.data.recordings.load_csv],
[`save_csv`][eaip_torch.data.recordings.save_csv])::

    folder/meta.json     {"format": "eaip_torch.csv", "version": 1, "dt": 0.05,
                          "human_names": [...], "robot_names": [...],
                          "env_names": ["object_height"],
                          "demos": [{"file": "demo_000.csv", "env": [0.75], "duration": 1.95},
                                    ...]}
    folder/demo_000.csv  header ``t,<human names...>,<robot names...>``, then one row per frame

Rows are evenly spaced frames: ``t`` (seconds) must increase, its median step must match ``dt``
to 1 % and no step may exceed 1.5 ``dt`` (a dropped frame). A demonstration's own ``dt`` (optional,
in its entry of ``demos``) replaces the folder's for its rows. ``duration`` is optional and defaults
to the span of ``t``; given, it must agree with that span to 1.5 frame intervals, so a file cut
short (or one with rows beyond its duration) is refused, never stretched to ``duration``.
Demonstrations may have different numbers of rows: the reader time-scales each one to ``length``
frames (default: the median number of rows, rounded) with [`resample`][eaip_torch.dmp.resample],
which keeps its first and last row. Every ``.csv`` file beside a listed one must be listed too: a
file that ``meta.json`` does not name has no ``env`` row, and it is refused with its name rather
than left out of the recording. [`save_csv`][eaip_torch.data.recordings.save_csv] writes each
demonstration's rows at its own interval ``duration / (T - 1)`` (with its ``dt`` in its entry when
that differs from the folder's).

**ROS bags** ([`read_rosbag`][eaip_torch.data.recordings.read_rosbag],
[`write_rosbag`][eaip_torch.data.recordings.write_rosbag]; needs ``pip install eaip_torch[ros]``):
one bag per demonstration, ROS 2 (sqlite3 or mcap folder) or ROS 1 (``.bag`` file, in any case:
``demo.BAG`` too), read with the pure-Python ``rosbags`` library; no ROS install is needed. A folder
of bags is read one level deep: a subfolder that is not itself a bag but holds bags is an error
naming it (pass it, or its bags, instead), and so is a bag folder without ``metadata.yaml``
(``.db3``, ``.mcap``, ``.db3.zstd`` or ``.mcap.zstd`` files only: an interrupted recording).

=============================  ==========================  ========================================
topic (default; configurable)  type                        gives
=============================  ==========================  ========================================
/human/left_hand               geometry_msgs/PointStamped  human columns left_hand_x, _y, _z
/human/right_hand              geometry_msgs/PointStamped  human columns right_hand_x, _y, _z
/robot/joint_states            sensor_msgs/JointState      robot columns, picked by ``msg.name`` in
                                                           the order of ``joint_names``; messages
                                                           lacking any of them (e.g. gripper
                                                           states) are skipped
/env/object_height (optional)  std_msgs/Float64 (or        env column object_height (the mean of
                               Float32)                    its messages), unless ``env`` is passed
=============================  ==========================  ========================================

The streams are synchronised on their header stamps: each one is linearly interpolated onto
``round(overlap * rate) + 1`` evenly spaced times (about ``1 / rate`` apart) spanning the interval
in which every stream has data; that interval's length is the demonstration's duration. The
demonstrations are then time-scaled to ``length`` frames (default: the median grid length) with
[`resample`][eaip_torch.dmp.resample].

Every reader raises a ValueError naming the file and the problem for a bad file: a missing key or
topic (listing those that are there), a wrong shape, mismatched lengths, NaN or inf, streams that
do not overlap in time. Every writer writes into a temporary file or folder beside the target and
renames it into place, so a failure leaves nothing half-written at the target.
"""

from __future__ import annotations

import csv
import json
import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._checks import as_tensor, check_finite, check_int, check_positive, check_rank
from ..atomic import atomic_dir, atomic_file
from ..dmp import resample

__all__ = [
    "ENV_TOPICS",
    "HAND_TOPICS",
    "HUMAN_NAMES",
    "JOINT_TOPIC",
    "ROBOT_NAMES",
    "Recording",
    "load_csv",
    "load_npz",
    "read_rosbag",
    "save_csv",
    "save_npz",
    "write_rosbag",
]

HUMAN_NAMES = (
    "left_hand_x",
    "left_hand_y",
    "left_hand_z",
    "right_hand_x",
    "right_hand_y",
    "right_hand_z",
)
ROBOT_NAMES = ("left_s0", "left_s1", "left_e0", "left_e1", "left_w0", "left_w1", "left_w2")
HAND_TOPICS = ("/human/left_hand", "/human/right_hand")
JOINT_TOPIC = "/robot/joint_states"
ENV_TOPICS = ("/env/object_height",)

_CSV_FORMAT = "eaip_torch.csv"
_CSV_VERSION = 1
_CSV_META = "meta.json"
_AXES = ("x", "y", "z")
_POINT_TYPE = "geometry_msgs/msg/PointStamped"
_JOINT_TYPE = "sensor_msgs/msg/JointState"
_ENV_TYPES = ("std_msgs/msg/Float64", "std_msgs/msg/Float32")
# Version 8 rather than the newest (9): older rosbag2 releases read it.
_ROSBAG2_VERSION = 8


@dataclass(eq=False)
class Recording:
    """S demonstrations of a human-robot task, time-scaled to T frames (schema in the module doc).

    Arrays are converted to float64 tensors; ``human`` (S, T, n_h), ``robot`` (S, T, n_r),
    ``env`` (S, k), ``durations`` (S,) or None.
    """

    human: torch.Tensor
    robot: torch.Tensor
    env: torch.Tensor
    dt: float
    human_names: list[str]
    robot_names: list[str]
    env_names: list[str]
    durations: torch.Tensor | None = None

    def __post_init__(self) -> None:
        self.human = _data_field(self.human, "human", 3, "(S, T, n_h)")
        self.robot = _data_field(self.robot, "robot", 3, "(S, T, n_r)")
        self.env = _data_field(self.env, "env", 2, "(S, k)")
        n_demos, length, _ = self.human.shape
        if n_demos < 1 or length < 2:
            raise ValueError(
                "human must hold at least 1 demonstration of at least 2 frames, "
                f"got shape {tuple(self.human.shape)}"
            )
        if tuple(self.robot.shape[:2]) != (n_demos, length):
            raise ValueError(
                f"robot has shape {tuple(self.robot.shape)} but human has shape "
                f"{tuple(self.human.shape)}; expected robot of shape (S={n_demos}, T={length}, n_r)"
            )
        if self.env.shape[0] != n_demos:
            raise ValueError(
                f"env has shape {tuple(self.env.shape)} but human holds {n_demos} demonstrations; "
                f"expected env of shape (S={n_demos}, k)"
            )
        self.dt = check_positive(self.dt, "dt")
        self.human_names = _names(self.human_names, "human_names", self.human, "human")
        self.robot_names = _names(self.robot_names, "robot_names", self.robot, "robot")
        self.env_names = _names(self.env_names, "env_names", self.env, "env")
        _check_unique(self.human_names + self.robot_names, "human_names + robot_names")
        _check_unique(self.env_names, "env_names")
        if self.durations is not None:
            durations = _data_field(self.durations, "durations", 1, "(S,)")
            if tuple(durations.shape) != (n_demos,):
                raise ValueError(
                    f"durations has shape {tuple(durations.shape)} but human holds {n_demos} "
                    f"demonstrations; expected shape ({n_demos},)"
                )
            if bool((durations <= 0).any()):
                raise ValueError(f"durations must all be > 0, got {durations.tolist()}")
            self.durations = durations

    @property
    def n_human(self) -> int:
        """Number of human DoFs n_h; they come first in
        [`demos`][eaip_torch.data.recordings.Recording.demos]."""
        return self.human.shape[-1]

    @property
    def n_robot(self) -> int:
        """Number of robot DoFs n_r."""
        return self.robot.shape[-1]

    def demos(self) -> torch.Tensor:
        """All DoFs of each demonstration, human first: (S, T, n_h + n_r)."""
        return torch.cat((self.human, self.robot), dim=-1)

    def __repr__(self) -> str:
        s, t, _ = self.human.shape
        durations = "None" if self.durations is None else f"({s},)"
        return (
            f"Recording(S={s}, T={t}, dt={self.dt:g}, human={self.human_names}, "
            f"robot={self.robot_names}, env={self.env_names}, durations={durations})"
        )


def _data_field(value, name: str, rank: int, layout: str) -> torch.Tensor:
    t = check_rank(as_tensor(value, name), name, (rank,), layout)
    return check_finite(t, name)


def _names(names, field: str, data: torch.Tensor, data_field: str) -> list[str]:
    if isinstance(names, str) or not isinstance(names, Sequence | np.ndarray):
        raise TypeError(f"{field} must be a list of str, got {type(names).__name__} {names!r}")
    names = list(names)
    bad = [n for n in names if not isinstance(n, str) or not n]
    if bad:
        raise TypeError(f"{field} must hold non-empty str, got {bad!r}")
    padded = [n for n in names if n != n.strip()]
    if padded:  # a CSV header's cells are read stripped: such a name would not read back
        raise ValueError(f"{field} must not begin or end with white space, got {padded!r}")
    if len(names) != data.shape[-1]:
        raise ValueError(
            f"{field} has {len(names)} names but {data_field} has shape {tuple(data.shape)}; "
            f"expected {data.shape[-1]} names"
        )
    return [str(n) for n in names]


def _check_unique(names: list[str], field: str) -> None:
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"{field} must be unique, got duplicates {dup}")


def _in_file(path: Path, err: Exception) -> ValueError:
    """Re-word a validation error so that it names the file it came from."""
    return ValueError(f"{path}: {err}")


# ------------------------------------------------------------------------------------------------
# Atomic writes


# The package's one atomic writer (fsyncs the files and their folder), see eaip_torch.atomic.
_atomic_file = atomic_file
_atomic_dir = atomic_dir


# ------------------------------------------------------------------------------------------------
# NPZ

_NPZ_REQUIRED = ("human", "robot", "env", "dt", "human_names", "robot_names", "env_names")


def save_npz(recording: Recording, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write ``recording`` to the NPZ archive ``path`` (exactly that name) atomically."""
    path = Path(path)
    arrays = {
        "human": recording.human.detach().cpu().numpy(),
        "robot": recording.robot.detach().cpu().numpy(),
        "env": recording.env.detach().cpu().numpy(),
        "dt": np.float64(recording.dt),
        "human_names": np.array(recording.human_names, dtype=np.str_),
        "robot_names": np.array(recording.robot_names, dtype=np.str_),
        "env_names": np.array(recording.env_names, dtype=np.str_),
    }
    if recording.durations is not None:
        arrays["durations"] = recording.durations.detach().cpu().numpy()
    with _atomic_file(path, overwrite) as f:
        np.savez(f, **arrays)
    return path


def load_npz(path: str | os.PathLike) -> Recording:
    """Read a [`Recording`][eaip_torch.data.recordings.Recording] from an NPZ archive written by
    [`save_npz`][eaip_torch.data.recordings.save_npz] (or by hand)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"NPZ file {path} is a folder, not a file")
    if not path.is_file():
        raise FileNotFoundError(f"NPZ file {path} does not exist")
    try:
        archive = np.load(path, allow_pickle=False)
    except Exception as err:  # pickled, truncated, empty or not an archive: all refused
        raise ValueError(
            f"{path}: not an NPZ archive of plain arrays ({type(err).__name__}: {err})"
        ) from err
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: expected an NPZ archive, got a single .npy array")
    with archive:
        missing = [k for k in _NPZ_REQUIRED if k not in archive.files]
        if missing:
            raise ValueError(
                f"{path}: missing key(s) {missing}; the archive has keys {sorted(archive.files)}"
            )
        keys = [*_NPZ_REQUIRED, *(["durations"] if "durations" in archive.files else [])]
        arrays = {}
        for key in keys:
            try:
                arrays[key] = archive[key]
            except ValueError as err:
                raise ValueError(
                    f"{path}: key {key!r} holds an object array, which is never unpickled; "
                    f"store numbers as float arrays and names as unicode string arrays ({err})"
                ) from err
            except Exception as err:  # a corrupt or truncated member of the archive
                raise ValueError(
                    f"{path}: key {key!r} cannot be read ({type(err).__name__}: {err})"
                ) from err
    for key in ("human_names", "robot_names", "env_names"):
        arr = arrays[key]
        if arr.dtype.kind != "U" or arr.ndim != 1:
            raise ValueError(
                f"{path}: key {key!r} must be a 1-D unicode string array, "
                f"got dtype {arr.dtype} and shape {arr.shape}"
            )
        arrays[key] = arr.tolist()
    for key in ("human", "robot", "env", "dt", "durations"):
        if key in arrays and arrays[key].dtype.kind not in "fiu":
            raise ValueError(
                f"{path}: key {key!r} must hold numbers, got dtype {arrays[key].dtype}"
            )
    if arrays["dt"].size != 1:
        raise ValueError(f"{path}: key 'dt' must be a scalar, got shape {arrays['dt'].shape}")
    arrays["dt"] = float(arrays["dt"].reshape(()))
    try:
        return Recording(**arrays)
    except (ValueError, TypeError) as err:
        raise _in_file(path, err) from err


# ------------------------------------------------------------------------------------------------
# CSV folder


def save_csv(recording: Recording, folder: str | os.PathLike, *, overwrite: bool = False) -> Path:
    """Write ``recording`` as a CSV folder (``meta.json`` + ``demo_XXX.csv``) atomically."""
    folder = Path(folder)
    columns = recording.human_names + recording.robot_names
    if "t" in columns:
        raise ValueError(f"a human or robot DoF may not be named 't' in a CSV folder: {columns}")
    data = recording.demos().detach().cpu().numpy()
    n_frames = data.shape[1]
    demos = []
    with _atomic_dir(folder, overwrite) as tmp:
        for s, demo in enumerate(data):
            name = f"demo_{s:03d}.csv"
            entry = {"file": name, "env": recording.env[s].tolist()}
            step = recording.dt
            if recording.durations is not None:
                entry["duration"] = float(recording.durations[s])
                # Rows span the demonstration's own duration, so that the reader's check of
                # rows against duration holds for demonstrations of different durations.
                step = entry["duration"] / (n_frames - 1)
                if not math.isclose(step, recording.dt, rel_tol=1e-12):
                    entry["dt"] = step
            times = np.arange(n_frames) * step
            # str(float) is the shortest repr that reads back to the same float64.
            with open(tmp / name, "w", newline="", encoding="utf-8") as f:
                writer = csv.writer(f)
                writer.writerow(["t", *columns])
                writer.writerows([float(t), *map(float, row)] for t, row in zip(times, demo))
            demos.append(entry)
        meta = {
            "format": _CSV_FORMAT,
            "version": _CSV_VERSION,
            "dt": recording.dt,
            "human_names": recording.human_names,
            "robot_names": recording.robot_names,
            "env_names": recording.env_names,
            "demos": demos,
        }
        with open(tmp / _CSV_META, "w", encoding="utf-8") as f:
            json.dump(meta, f, indent=2)
    return folder


def load_csv(folder: str | os.PathLike, *, length: int | None = None) -> Recording:
    """Read a CSV folder, time-scaling every demonstration to ``length`` frames.

    ``length=None`` takes the median number of rows of the demonstrations (rounded).
    """
    folder = Path(folder)
    meta_path = folder / _CSV_META
    if not meta_path.is_file():
        raise FileNotFoundError(f"{folder} has no {_CSV_META}; a CSV recording folder needs one")
    try:
        # utf-8-sig: a byte-order mark (Excel's "CSV UTF-8", Notepad) is read past
        meta = json.loads(meta_path.read_text(encoding="utf-8-sig"))
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as err:
        raise ValueError(f"{meta_path}: not valid JSON ({type(err).__name__}: {err})") from err
    if not isinstance(meta, dict):
        raise ValueError(f"{meta_path}: expected a JSON object, got {type(meta).__name__}")
    missing = [
        k for k in ("dt", "human_names", "robot_names", "env_names", "demos") if k not in meta
    ]
    if missing:
        raise ValueError(f"{meta_path}: missing key(s) {missing}; it has keys {sorted(meta)}")
    if meta.get("format", _CSV_FORMAT) != _CSV_FORMAT:
        raise ValueError(f"{meta_path}: format is {meta['format']!r}, expected {_CSV_FORMAT!r}")
    if not isinstance(meta["demos"], list) or not meta["demos"]:
        raise ValueError(f"{meta_path}: 'demos' must be a non-empty list, got {meta['demos']!r}")
    try:
        dt = check_positive(meta["dt"], "dt")
    except (TypeError, ValueError) as err:
        raise _in_file(meta_path, err) from err
    for key in ("human_names", "robot_names", "env_names"):
        if not isinstance(meta[key], list) or not all(isinstance(n, str) for n in meta[key]):
            raise ValueError(f"{meta_path}: {key!r} must be a list of str, got {meta[key]!r}")
    columns = ["t", *meta["human_names"], *meta["robot_names"]]

    times, values, env, durations, listed = [], [], [], [], []
    for i, entry in enumerate(meta["demos"]):
        if not isinstance(entry, dict) or "file" not in entry or "env" not in entry:
            raise ValueError(
                f"{meta_path}: demos[{i}] must be an object with keys 'file' and 'env', "
                f"got {entry!r}"
            )
        if not isinstance(entry["env"], list) or len(entry["env"]) != len(meta["env_names"]):
            raise ValueError(
                f"{meta_path}: demos[{i}].env must list one value per env name "
                f"{meta['env_names']}, got {entry['env']!r}"
            )
        bad_env = [v for v in entry["env"] if not _is_number(v)]
        if bad_env:
            raise ValueError(
                f"{meta_path}: demos[{i}].env must hold finite numbers, got {entry['env']!r}"
            )
        demo_dt = entry.get("dt", dt)
        if not _is_number(demo_dt) or demo_dt <= 0:
            raise ValueError(
                f"{meta_path}: demos[{i}].dt must be a finite number of seconds > 0, "
                f"got {demo_dt!r}"
            )
        path = _inside(folder, entry["file"], f"{meta_path}: demos[{i}].file")
        listed.append(path)
        t, y = _read_demo_csv(path, columns, float(demo_dt))
        times.append(t)
        values.append(y)
        env.append(entry["env"])
        span = float(t[-1] - t[0])
        duration = entry.get("duration", span)
        if not _is_number(duration) or duration <= 0:
            raise ValueError(
                f"{meta_path}: demos[{i}].duration must be a finite number of seconds > 0, "
                f"got {duration!r}"
            )
        # The rows are frames demo_dt apart, so they span the duration to within a frame: one
        # frame interval for a duration measured to the end of the last frame rather than its
        # start, and half of one for the clocks' jitter. A file cut short by 2 rows or more (or
        # one with 2 rows or more beyond its duration) is refused, never stretched to fit.
        if abs(duration - span) > 1.5 * demo_dt:
            raise ValueError(
                f"{path}: its {len(t)} rows span {span:g} s but {_CSV_META} gives demos[{i}]"
                f".duration = {duration:g} s (dt = {demo_dt:g} s); the file may be cut short. "
                f"Rows of time-scaled frames need their own demos[{i}].dt = duration / (rows - 1)"
            )
        durations.append(float(duration))
    _check_all_listed(folder, listed, meta_path)
    if length is None:
        length = round(float(np.median([len(t) for t in times])))
    length = check_int(length, "length", minimum=2)

    scaled = torch.stack([resample(torch.from_numpy(y), length) for y in values])
    n_h = len(meta["human_names"])
    spans = [t[-1] - t[0] for t in times]
    try:
        return Recording(
            human=scaled[..., :n_h],
            robot=scaled[..., n_h:],
            env=np.asarray(env, dtype=np.float64).reshape(len(times), len(meta["env_names"])),
            dt=float(np.mean(spans)) / (length - 1),
            human_names=meta["human_names"],
            robot_names=meta["robot_names"],
            env_names=meta["env_names"],
            durations=durations,
        )
    except (TypeError, ValueError) as err:
        raise _in_file(meta_path, err) from err


def _check_all_listed(folder: Path, listed: list[Path], meta_path: Path) -> None:
    """Every visible ``.csv`` file in a folder that holds a listed demonstration is listed: a
    file that meta.json does not name has no env row, so it can neither be read nor left out of
    the recording in silence."""
    names = {p.resolve() for p in listed}
    unlisted = []
    for where in sorted({p.parent for p in listed}):
        if not where.is_dir():
            continue
        unlisted += [
            p
            for p in sorted(where.iterdir())
            if p.suffix.lower() == ".csv"
            and not p.name.startswith(".")
            and p.is_file()
            and p.resolve() not in names
        ]
    if unlisted:
        shown = [str(p.relative_to(folder)) for p in unlisted]
        raise ValueError(
            f"{folder}: CSV file(s) {shown} are not listed in {_CSV_META}'s demos; list each "
            "one with its env (it would otherwise be left out of the recording), or move it "
            "out of the folder"
        )


def _is_number(v) -> bool:
    """A JSON number: int or float, not a bool (``true`` is not 1.0), finite."""
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _inside(folder: Path, name, where: str) -> Path:
    """``folder / name`` for a relative file name that stays inside ``folder`` (no ``..``, no
    absolute path, no link out of it): a meta.json from someone else reads nothing else."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"{where} must be a file name, got {name!r}")
    rel = Path(name)
    if rel.is_absolute() or ".." in rel.parts or rel.drive:
        raise ValueError(f"{where} must be a path inside the folder {folder}, got {name!r}")
    path = folder / rel
    root = folder.resolve()
    if path.exists() and not path.resolve().is_relative_to(root):
        raise ValueError(f"{where}: {name!r} leads outside the folder {folder}")
    return path


def _read_demo_csv(path: Path, columns: list[str], dt: float) -> tuple[np.ndarray, np.ndarray]:
    """One demonstration's times (N,) and DoF values (N, D), checked row by row."""
    if path.is_dir():
        raise ValueError(f"{path} is listed in {_CSV_META} as a demonstration but is a folder")
    if not path.is_file():
        raise ValueError(f"{path} is listed in {_CSV_META} but does not exist")
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:  # (a byte-order mark: past it)
            rows = list(csv.reader(f))
    except (UnicodeDecodeError, csv.Error) as err:
        raise ValueError(f"{path}: not a UTF-8 CSV file ({type(err).__name__}: {err})") from err
    header = [c.strip() for c in rows[0]] if rows else []
    if header != columns:
        raise ValueError(f"{path}: header must be {','.join(columns)}, got {','.join(header)!r}")
    numbers = []
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue  # a trailing blank line
        if len(row) != len(columns):
            raise ValueError(
                f"{path}: line {line} has {len(row)} fields, expected {len(columns)} ({columns})"
            )
        try:
            numbers.append([float(x) for x in row])
        except ValueError as err:
            raise ValueError(f"{path}: line {line}: {err}") from err
    data = np.asarray(numbers, dtype=np.float64).reshape(-1, len(columns))
    if len(data) < 2:
        raise ValueError(f"{path}: needs at least 2 rows of data, got {len(data)}")
    bad = ~np.isfinite(data)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(
            f"{path}: {int(bad.sum())} NaN or inf value(s), the first in column "
            f"{columns[col]!r} at line {row + 2}"
        )
    t = data[:, 0]
    steps = np.diff(t)
    if (steps <= 0).any():
        line = int(np.argmax(steps <= 0)) + 3
        raise ValueError(
            f"{path}: column 't' must be strictly increasing, it is not at line {line}"
        )
    if not math.isclose(float(np.median(steps)), dt, rel_tol=0.01):
        raise ValueError(
            f"{path}: rows are {float(np.median(steps)):g} s apart (median) but "
            f"{_CSV_META} gives dt = {dt:g} s"
        )
    if (steps > 1.5 * dt).any():
        # Time scaling treats rows as evenly spaced frames; a dropped frame would warp time.
        gap = int(np.argmax(steps > 1.5 * dt))
        raise ValueError(
            f"{path}: rows must be evenly spaced, but line {gap + 3} comes "
            f"{float(steps[gap]):g} s after the previous row (dt = {dt:g} s)"
        )
    return t, data[:, 1:]


def _interp(t: np.ndarray, y: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Linearly interpolate samples y (N, D) at increasing times t (N,) onto ``grid`` (M,)."""
    out = np.empty((len(grid), y.shape[1]))
    for j in range(y.shape[1]):
        out[:, j] = np.interp(grid, t, y[:, j])
    return out


# ------------------------------------------------------------------------------------------------
# ROS bags


def _require_rosbags() -> None:
    try:
        import rosbags  # noqa: F401
    except ImportError as err:
        raise ImportError(
            "reading or writing ROS bags needs the optional 'rosbags' package; "
            "install it with: pip install 'eaip_torch[ros]'"
        ) from err


def _topic_stem(topic: str) -> str:
    return topic.rstrip("/").rsplit("/", 1)[-1]


# The storage files of a ROS 2 bag folder, plain or compressed file by file (zstd).
_BAG_DATA = (".db3", ".mcap", ".db3.zstd", ".mcap.zstd")


def _is_ros1_bag(path: Path) -> bool:
    """A ROS 1 bag file, its extension in any case (``demo.bag``, ``demo.BAG``)."""
    return path.suffix.lower() == ".bag" and path.is_file()


def _is_ros2_bag(path: Path) -> bool:
    return (path / "metadata.yaml").is_file()


def _incomplete_bag(path: Path) -> bool:
    """A folder with ROS 2 storage files but no metadata.yaml (what an interrupted
    ``ros2 bag record`` leaves), or a ROS 1 ``.bag.active`` file."""
    if path.is_file():
        return path.name.lower().endswith(".bag.active")
    return (
        path.is_dir()
        and not (path / "metadata.yaml").exists()
        and any(p.name.lower().endswith(_BAG_DATA) for p in path.iterdir())
    )


def _holds_bags(path: Path) -> bool:
    """A folder that is not a bag but holds bags (complete or not) directly."""
    if not path.is_dir() or _is_ros2_bag(path) or _incomplete_bag(path):
        return False
    return any(
        _is_ros1_bag(p) or _is_ros2_bag(p) or _incomplete_bag(p)
        for p in path.iterdir()
        if not p.name.startswith(".")
    )


def _bag_paths(paths, skip_incomplete: bool = False) -> list[Path]:
    """One path per demonstration; a folder that is not itself a ROS 2 bag lists its bags.

    An incomplete bag (see `_incomplete_bag`) is an error naming it, or with
    ``skip_incomplete`` a warning that lists every one skipped."""
    if isinstance(paths, str | os.PathLike):
        path = Path(paths)
        if path.is_dir() and not (path / "metadata.yaml").exists() and not _incomplete_bag(path):
            entries = sorted(p for p in path.iterdir() if not p.name.startswith("."))
            nested = [p for p in entries if _holds_bags(p)]
            if nested:
                # Which sessions make up one recording (and in which order) is the caller's
                # call: bags one level down are named, never skipped or read unasked.
                raise ValueError(
                    f"{path} holds folder(s) of ROS bags one level down "
                    f"{[str(p) for p in nested]}; read_rosbag reads the bags directly in a "
                    "folder: pass that folder, or a list of bag paths, instead"
                )
            bags = [p for p in entries if _is_ros1_bag(p) or _is_ros2_bag(p)]
            incomplete = [p for p in entries if _incomplete_bag(p)]
            return _drop_incomplete(bags, incomplete, skip_incomplete, path)
        bags = [path]
    else:
        bags = [Path(p) for p in paths]
        if not bags:
            raise ValueError("paths must name at least one ROS bag, got none")
    incomplete = [p for p in bags if _incomplete_bag(p)]
    return _drop_incomplete(
        [p for p in bags if p not in incomplete], incomplete, skip_incomplete, None
    )


def _drop_incomplete(bags, incomplete, skip_incomplete: bool, folder) -> list[Path]:
    if incomplete and not skip_incomplete:
        raise ValueError(
            f"incomplete ROS bag(s) {[str(p) for p in incomplete]}: a ROS 2 bag folder without "
            "metadata.yaml (an interrupted `ros2 bag record`; `ros2 bag reindex` rebuilds it) "
            "or a .bag.active file. Fix them, or pass skip_incomplete=True to read the others"
        )
    if incomplete:
        warnings.warn(
            f"read_rosbag skipped {len(incomplete)} incomplete bag(s): "
            f"{[str(p) for p in incomplete]}",
            stacklevel=3,
        )
    if not bags:
        where = f"{folder} holds" if folder is not None else "paths name"
        raise ValueError(f"{where} no ROS bags (no *.bag files, no folders with metadata.yaml)")
    return bags


def read_rosbag(
    paths: str | os.PathLike | Sequence[str | os.PathLike],
    *,
    env=None,
    env_names: Sequence[str] | None = None,
    hand_topics: Sequence[str] = HAND_TOPICS,
    joint_topic: str = JOINT_TOPIC,
    joint_names: Sequence[str] = ROBOT_NAMES,
    env_topics: Sequence[str] = ENV_TOPICS,
    human_names: Sequence[str] | None = None,
    rate: float = 30.0,
    length: int | None = None,
    use_header_stamps: bool = True,
    skip_incomplete: bool = False,
) -> Recording:
    """Read one demonstration per ROS bag into a [`Recording`][eaip_torch.data.recordings.Recording]
    (topics in the module doc).

    Args:
        paths: bag paths (ROS 2 bag folders or ROS 1 ``.bag`` files) in demonstration order, or one
            folder holding them (taken in sorted name order).
        env: (S, k) environment parameters, one row per bag. None reads each bag's
            ``env_topics`` instead.
        env_names: names of the k env columns; default: the last part of each env topic.
        hand_topics: PointStamped topics, each giving 3 human columns (x, y, z).
        joint_topic, joint_names: JointState topic and the joints to pick from it, in order.
        human_names: names of the human columns; default ``<topic stem>_x`` etc.
        rate: Hz of the common time grid the streams are interpolated onto.
        length: frames per demonstration after time scaling; default the median grid length.
        use_header_stamps: synchronise on header stamps (True) or on the bag's record times.
        skip_incomplete: a bag folder without metadata.yaml (an interrupted recording) is an
            error naming it; True skips such bags with a warning that lists them instead.
    """
    _require_rosbags()
    rate = check_positive(rate, "rate")
    bags = _bag_paths(paths, skip_incomplete)
    hand_topics, joint_names = list(hand_topics), list(joint_names)
    if env is not None:
        env = check_finite(check_rank(as_tensor(env, "env"), "env", (2,), "(S, k)"), "env")
        if env.shape[0] != len(bags):
            raise ValueError(
                f"env has {env.shape[0]} rows but {len(bags)} bags were given; "
                "expected one row per bag"
            )
    if env_names is None:
        if env is not None and env.shape[1] != len(env_topics):
            raise ValueError(
                f"env has {env.shape[1]} columns; pass env_names to name them "
                f"(the default names come from env_topics={list(env_topics)})"
            )
        env_names = [_topic_stem(t) for t in env_topics]
    if human_names is None:
        human_names = [f"{_topic_stem(t)}_{a}" for t in hand_topics for a in _AXES]

    grids, durations, env_rows = [], [], []
    for bag in bags:
        streams, env_row = _read_bag(
            bag,
            hand_topics,
            joint_topic,
            joint_names,
            None if env is not None else list(env_topics),
            use_header_stamps,
        )
        grid, duration = _synchronise(bag, streams, rate)
        grids.append(grid)
        durations.append(duration)
        env_rows.append(env_row)
    if length is None:
        length = round(float(np.median([len(g) for g in grids])))
    length = check_int(length, "length", minimum=2)
    demos = torch.stack([resample(torch.from_numpy(g), length) for g in grids])
    n_h = 3 * len(hand_topics)
    return Recording(
        human=demos[..., :n_h],
        robot=demos[..., n_h:],
        env=env if env is not None else np.asarray(env_rows, dtype=np.float64),
        dt=float(np.mean(durations)) / (length - 1),
        human_names=list(human_names),
        robot_names=joint_names,
        env_names=list(env_names),
        durations=durations,
    )


def _read_bag(
    bag: Path,
    hand_topics: list[str],
    joint_topic: str,
    joint_names: list[str],
    env_topics: list[str] | None,
    use_header_stamps: bool,
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], list[float]]:
    """The streams of one bag as {topic: (stamps in ns (N,), values (N, c))} and its env row."""
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    env_topics = env_topics or []
    wanted = {t: (_POINT_TYPE,) for t in hand_topics} | {joint_topic: (_JOINT_TYPE,)}
    wanted |= {t: _ENV_TYPES for t in env_topics}
    samples: dict[str, list] = {t: [] for t in wanted}
    index_cache: dict[tuple[str, ...], list[int] | None] = {}
    ros1 = bag.suffix.lower() == ".bag"
    # Only used for bags that carry no message definitions (old rosbag2 versions).
    store = Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE
    # AnyReader tells ROS 1 from ROS 2 by a suffix of exactly ".bag"; demo.BAG is given to it
    # as a path whose suffix reads so.
    source = _Ros1BagPath(bag) if ros1 and bag.suffix != ".bag" else bag
    try:
        with AnyReader([source], default_typestore=get_typestore(store)) as reader:
            types: dict[str, set[str]] = {}
            for c in reader.connections:
                types.setdefault(c.topic, set()).add(c.msgtype)
            missing = [t for t in wanted if t not in types]
            if missing:
                present = ", ".join(
                    f"{t} ({'|'.join(sorted(m))})" for t, m in sorted(types.items())
                )
                raise ValueError(
                    f"{bag}: topic(s) {missing} not found; the bag has topics {present or 'none'}"
                )
            for topic, expected in wanted.items():
                if bad := types[topic] - set(expected):
                    raise ValueError(
                        f"{bag}: topic {topic} has type {sorted(bad)}, "
                        f"expected {' or '.join(expected)}"
                    )
            connections = [c for c in reader.connections if c.topic in wanted]
            for connection, record_ns, raw in reader.messages(connections=connections):
                msg = reader.deserialize(raw, connection.msgtype)
                topic = connection.topic
                if topic in env_topics:
                    samples[topic].append((0, [float(msg.data)]))
                    continue
                stamp = (
                    msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                    if use_header_stamps
                    else record_ns
                )
                if topic != joint_topic:
                    samples[topic].append((stamp, [msg.point.x, msg.point.y, msg.point.z]))
                    continue
                names = tuple(msg.name)
                if names not in index_cache:
                    index_cache[names] = (
                        [names.index(n) for n in joint_names]
                        if set(joint_names) <= set(names)
                        else None
                    )
                if index_cache[names] is None:
                    continue  # e.g. a gripper's joint state on the same topic
                if len(msg.position) != len(names):
                    raise ValueError(
                        f"{bag}: a {topic} message at stamp {stamp} ns has {len(names)} "
                        f"names but {len(msg.position)} positions"
                    )
                samples[topic].append((stamp, np.asarray(msg.position)[index_cache[names]]))
    except AnyReaderError as err:
        raise ValueError(f"{bag}: not a readable ROS bag ({err})") from err
    except Exception as err:  # a corrupt database, file or message: named, never half-read
        if isinstance(err, ValueError) and str(err).startswith(str(bag)):
            raise
        raise ValueError(f"{bag}: not a readable ROS bag ({type(err).__name__}: {err})") from err

    if not samples[joint_topic] and index_cache:
        seen = sorted({n for names in index_cache for n in names})
        raise ValueError(
            f"{bag}: no {joint_topic} message names all of {joint_names}; "
            f"missing {[n for n in joint_names if n not in seen]}, the topic names {seen}"
        )
    streams = {}
    for topic, rows in samples.items():
        if not rows:
            raise ValueError(f"{bag}: topic {topic} has no messages")
        values = np.asarray([v for _, v in rows], dtype=np.float64)
        if not np.isfinite(values).all():
            raise ValueError(
                f"{bag}: topic {topic} has {int((~np.isfinite(values)).sum())} NaN or inf value(s)"
            )
        streams[topic] = (np.asarray([s for s, _ in rows], dtype=np.int64), values)
    env_row = [float(streams.pop(t)[1].mean()) for t in env_topics]
    return streams, env_row


class _Ros1BagPath(type(Path())):
    """A ROS 1 bag's path whose suffix reads ``.bag`` whatever the case of its extension."""

    @property
    def suffix(self) -> str:
        return ".bag"


def _synchronise(
    bag: Path, streams: dict[str, tuple[np.ndarray, np.ndarray]], rate: float
) -> tuple[np.ndarray, float]:
    """Interpolate all streams onto one time grid over their overlap: (n, D) values, duration s."""
    t0 = min(int(stamps.min()) for stamps, _ in streams.values())
    prepared = []
    for topic, (stamps, values) in streams.items():
        order = np.argsort(stamps, kind="stable")
        t = (stamps[order] - t0) / 1e9
        values = values[order]
        keep = np.concatenate(([True], np.diff(t) > 0))  # duplicate stamps: keep the first
        t, values = t[keep], values[keep]
        if len(t) < 2:
            raise ValueError(
                f"{bag}: topic {topic} has {len(t)} message(s) with distinct stamps, "
                "at least 2 are needed"
            )
        prepared.append((topic, t, values))
    start = max(t[0] for _, t, _ in prepared)
    end = min(t[-1] for _, t, _ in prepared)
    if end <= start:
        spans = ", ".join(
            f"{topic} [{t[0] + t0 / 1e9:.3f}, {t[-1] + t0 / 1e9:.3f}] s" for topic, t, _ in prepared
        )
        raise ValueError(f"{bag}: the streams do not overlap in time: {spans}")
    duration = end - start
    grid = np.linspace(start, end, max(2, round(duration * rate) + 1))
    return np.concatenate([_interp(t, v, grid) for _, t, v in prepared], axis=-1), duration


def write_rosbag(
    recording: Recording,
    folder: str | os.PathLike,
    *,
    ros_version: int = 2,
    storage: str = "sqlite3",
    hand_topics: Sequence[str] = HAND_TOPICS,
    joint_topic: str = JOINT_TOPIC,
    env_topics: Sequence[str] | None = None,
    frame_id: str = "base",
    start_ns: int = 1_700_000_000 * 1_000_000_000,
    overwrite: bool = False,
) -> list[Path]:
    """Write each demonstration of ``recording`` as one ROS bag in ``folder``, atomically.

    ROS 2 bags are folders ``demo_XXX`` (``storage`` "sqlite3" or "mcap"), ROS 1 bags files
    ``demo_XXX.bag``. All streams are stamped alike: frame i of demonstration s at
    ``start_ns + i * durations[s] / (T - 1)`` (``i * dt`` without durations). The human columns
    go to ``hand_topics`` in groups of 3 (x, y, z), the robot columns to ``joint_topic`` named by
    ``robot_names``, and env column j once, at the first stamp, to ``env_topics[j]`` (default
    ``/env/<env name>``). Returns the bag paths.
    """
    _require_rosbags()
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    if ros_version not in (1, 2):
        raise ValueError(f"ros_version must be 1 or 2, got {ros_version!r}")
    plugins = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
    if ros_version == 2 and storage not in plugins:
        raise ValueError(f"storage must be one of {sorted(plugins)}, got {storage!r}")
    hand_topics = list(hand_topics)
    if recording.n_human != 3 * len(hand_topics):
        raise ValueError(
            f"recording has {recording.n_human} human DoFs but {len(hand_topics)} hand topics "
            f"take {3 * len(hand_topics)} (x, y, z each)"
        )
    if env_topics is None:
        env_topics = [f"/env/{name}" for name in recording.env_names]
    env_topics = list(env_topics)
    if len(env_topics) != len(recording.env_names):
        raise ValueError(
            f"env_topics has {len(env_topics)} topics but the recording has "
            f"{len(recording.env_names)} env columns {recording.env_names}"
        )
    # TRAPS: ROS 1 tools reject the md5 sums of a ROS 2 typestore.
    ts = get_typestore(Stores.ROS1_NOETIC if ros_version == 1 else Stores.ROS2_HUMBLE)
    serialize = ts.serialize_ros1 if ros_version == 1 else ts.serialize_cdr
    types = ts.types

    def header(seq: int, stamp_ns: int):
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        fields = {"stamp": types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)}
        if ros_version == 1:
            fields["seq"] = seq
        return types["std_msgs/msg/Header"](**fields, frame_id=frame_id)

    human = recording.human.detach().cpu().numpy()
    robot = recording.robot.detach().cpu().numpy()
    n_demos, length, _ = human.shape
    empty = np.zeros(0, dtype=np.float64)
    folder = Path(folder)
    names = []
    with _atomic_dir(folder, overwrite) as tmp:
        for s in range(n_demos):
            if ros_version == 1:
                name = f"demo_{s:03d}.bag"
                writer = Writer1(tmp / name)
            else:
                name = f"demo_{s:03d}"
                writer = Writer2(
                    tmp / name, version=_ROSBAG2_VERSION, storage_plugin=plugins[storage]
                )
            step = (
                recording.dt
                if recording.durations is None
                else float(recording.durations[s]) / (length - 1)
            )
            with writer:
                hands = [writer.add_connection(t, _POINT_TYPE, typestore=ts) for t in hand_topics]
                joints = writer.add_connection(joint_topic, _JOINT_TYPE, typestore=ts)
                envs = [
                    writer.add_connection(t, "std_msgs/msg/Float64", typestore=ts)
                    for t in env_topics
                ]
                for connection, value in zip(envs, recording.env[s].tolist()):
                    msg = types["std_msgs/msg/Float64"](data=value)
                    writer.write(connection, start_ns, serialize(msg, msg.__msgtype__))
                for i in range(length):
                    stamp = start_ns + round(i * step * 1e9)
                    for h, connection in enumerate(hands):
                        x, y, z = (float(v) for v in human[s, i, 3 * h : 3 * h + 3])
                        msg = types[_POINT_TYPE](
                            header=header(i, stamp),
                            point=types["geometry_msgs/msg/Point"](x=x, y=y, z=z),
                        )
                        writer.write(connection, stamp, serialize(msg, _POINT_TYPE))
                    msg = types[_JOINT_TYPE](
                        header=header(i, stamp),
                        name=list(recording.robot_names),
                        position=robot[s, i].astype(np.float64),
                        velocity=empty,
                        effort=empty,
                    )
                    writer.write(joints, stamp, serialize(msg, _JOINT_TYPE))
            names.append(name)
    return [folder / name for name in names]
