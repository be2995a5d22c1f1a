"""Experiment data and evaluation shared by the scripts (no Hydra here).

[`ExperimentData`][eaip_torch.experiment.ExperimentData] is what a training/evaluation script needs
from any task: time-aligned training demonstrations of all DoFs with their environments and raw
lengths, and test samples kept at their raw length so that a run-time observation is "the first L
frames the camera saw". [`evaluate`][eaip_torch.experiment.evaluate] computes the paper's accuracy
metric and ours at several observed lengths.
"""

from __future__ import annotations

import csv
import io
import json
import math
import numbers
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ._checks import check_int
from .atomic import write_atomic
from .phase import dtw_distance
from .primitives import InteractionPrimitive

OBSERVE_MODES = ("full", "partial")


@dataclass
class Split:
    """Samples time-scaled to T (S, T, N), their raw versions, env (S, k) and labels."""

    demos: torch.Tensor
    env: torch.Tensor
    lengths: torch.Tensor
    raw: list[torch.Tensor]
    labels: list[str]

    def observe(self, n_frames: int, dofs: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        """First ``n_frames`` raw frames of ``dofs`` (S, n_frames, n) and the true t* (S,)."""
        shortest = int(self.lengths.min())
        if not 3 <= n_frames <= shortest:
            raise ValueError(f"observed length must lie in [3, {shortest}], got {n_frames}")
        obs = torch.stack([r[:n_frames, list(dofs)] for r in self.raw])
        t = self.demos.shape[1]
        t_star = 1 + (n_frames - 1) * (t - 1) / (self.lengths.to(torch.float64) - 1)
        return obs, t_star


@dataclass
class ExperimentData:
    name: str
    train: Split
    test: Split
    dof_names: list[str]
    observed_dofs: list[int]
    objects: dict[str, float] = field(default_factory=dict)
    novel: Split | None = None
    val: Split | None = None  # for model selection in sweeps; test stays untouched
    peak_dof: int | None = None  # the DoF whose maximum is the "peak height"
    extras: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.train.demos.shape[1])


def toy_experiment_data(
    observe: str = "full",
    n_train_per_object: int = 10,
    n_test_per_object: int = 5,
    length: int = 500,
    noise_std: float = 0.0,
    seed: int = 0,
    objects: dict | None = None,
    novel: dict | None = None,
    n_novel_per_object: int = 5,
    n_val_per_object: int = 2,
) -> ExperimentData:
    """The toy study (Section IV) as [`ExperimentData`][eaip_torch.experiment.ExperimentData].
    ``observe``: ``full`` (X and Y)
    or ``partial`` (X only)."""
    from .data.toy import NOVEL_OBJECTS, make_novel_trajectories, make_toy_data

    if observe not in OBSERVE_MODES:
        raise ValueError(f"data.observe must be one of {OBSERVE_MODES}, got {observe!r}")
    seed = check_int(seed, "seed", minimum=0)  # numpy's generators take no negative seed
    d = make_toy_data(
        n_train_per_object,
        n_test_per_object,
        length,
        noise_std,
        seed,
        None if objects is None else {str(k): float(v) for k, v in dict(objects).items()},
    )
    novel = NOVEL_OBJECTS if novel is None else {str(k): float(v) for k, v in dict(novel).items()}
    if n_novel_per_object < 0:
        raise ValueError(f"n_novel_per_object must be >= 0, got {n_novel_per_object!r}")
    # 0 novel movements (or no novel object): no novel split, as for data without one
    has_novel = n_novel_per_object > 0 and len(novel) > 0
    nv = (
        make_novel_trajectories(novel, n_novel_per_object, length, noise_std, seed + 1000)
        if has_novel
        else None
    )
    extras = {"novel_objects": dict(novel) if has_novel else {}, "noise_std": float(noise_std)}
    if noise_std > 0:  # the same motions without tracking noise: the truth to score against
        clean = make_toy_data(n_train_per_object, n_test_per_object, length, 0.0, seed, d.objects)
        extras["clean_test"] = clean.test
        if has_novel:
            extras["clean_novel"] = make_novel_trajectories(
                novel, n_novel_per_object, length, 0.0, seed + 1000
            )[0]
    return ExperimentData(
        name="toy",
        train=Split(d.train, d.train_env, d.train_lengths, d.train_raw, d.train_labels),
        test=Split(d.test, d.test_env, d.test_lengths, d.test_raw, d.test_labels),
        dof_names=list(d.dof_names),
        observed_dofs=[0, 1] if observe == "full" else [0],
        objects=dict(d.objects),
        novel=None if nv is None else Split(*nv),
        val=Split(
            *make_novel_trajectories(d.objects, n_val_per_object, length, noise_std, seed + 2000)
        )
        if n_val_per_object > 0
        else None,
        peak_dof=1,
        extras=extras,
    )


def fit_model(model: InteractionPrimitive, data: ExperimentData) -> InteractionPrimitive:
    return model.fit(data.train.demos, data.train.env, lengths=data.train.lengths)


def evaluate(
    model: InteractionPrimitive,
    data: ExperimentData,
    lengths: Sequence[int],
    split: str = "test",
    truth: torch.Tensor | None = None,
) -> list[dict]:
    """Metrics per observed length, averaged over the split's samples.

    * ``dtw_mean``/``dtw_std``: DTW distance (``dtw_distance``) between the predicted and the
      original full trajectories, the paper's accuracy metric;
    * ``coverage95``: fraction of true points inside the predictive mean +- 1.96 std band;
    * ``phase_error``: mean |t* - true t*| / T;
    * ``rmse``: per-point RMSE over all DoFs (time-aligned);
    * ``peak_error``: mean |predicted - true| maximum of ``data.peak_dof``.

    ``truth`` (S, T, N) replaces the split's own demos as the reference; by default the
    noise-free versions in ``data.extras["clean_<split>"]`` are used when the data are noisy.
    """
    if split not in ("test", "novel", "val"):
        raise ValueError(f"split must be 'test', 'novel' or 'val', got {split!r}")
    part = getattr(data, split)
    if part is None:
        raise ValueError(f"the data set has no {split!r} split")
    if truth is None:
        truth = data.extras.get(f"clean_{split}")
    target = part.demos if truth is None else truth
    rows = []
    for n in lengths:
        if n > int(part.lengths.min()):
            continue
        obs, t_true = part.observe(int(n), data.observed_dofs)
        pred = model.predict(obs, env=part.env if model.uses_env else None)
        rows.append({"split": split, "observed": int(n), **_metrics(pred, target, t_true, data)})
    return rows


def _metrics(pred, target: torch.Tensor, t_true: torch.Tensor, data: ExperimentData) -> dict:
    """The metrics of [`evaluate`][eaip_torch.experiment.evaluate] of a batched prediction against
    ``target``."""
    dtw = dtw_distance(pred.mean, target)
    std = pred.std
    inside = ((target - pred.mean).abs() <= 1.96 * std).to(torch.float64).mean()
    row = {
        "dtw_mean": float(dtw.mean()),
        "dtw_std": float(dtw.std(unbiased=False)),
        "coverage95": float(inside),
        "phase_error": float(((pred.t_star - t_true).abs() / data.length).mean()),
        "rmse": float(((pred.mean - target) ** 2).mean().sqrt()),
    }
    if data.peak_dof is not None:
        peak_p = pred.mean[..., data.peak_dof].max(-1).values
        peak_t = target[..., data.peak_dof].max(-1).values
        row["peak_error"] = float((peak_p - peak_t).abs().mean())
    return row


# --- via-points (``eval.via_points``) ----------------------------------------------------------
@dataclass(frozen=True)
class ViaPoint:
    """One entry of ``eval.via_points``: the DoFs ``dofs`` pass through ``values`` (one per
    DoF, original units) at step ``step`` of the predicted trajectory (negative from the end);
    ``values=None`` takes each evaluated movement's own (time-aligned) value there, a true
    via-point of a held-out movement. ``noise_var``: relative, see ``Prediction.condition``."""

    step: int
    dofs: tuple[int, ...]
    values: tuple[float, ...] | None
    noise_var: float = 1e-6


def via_targets(via: ViaPoint, target: torch.Tensor) -> torch.Tensor:
    """(B, n) values of ``via`` for the movements ``target`` (B, T, N)."""
    if via.values is None:
        return target[:, via.step, list(via.dofs)]
    v = torch.tensor(via.values, dtype=target.dtype)
    return v.expand(target.shape[0], -1)


def condition_on_vias(pred, vias: Sequence[ViaPoint], target: torch.Tensor):
    """``pred`` (batched) conditioned on every via-point in turn (equal to all at once)."""
    for via in vias:
        pred = pred.condition(via.step, via_targets(via, target), via.dofs, via.noise_var)
    return pred


def evaluate_via(
    model: InteractionPrimitive,
    data: ExperimentData,
    vias: Sequence[ViaPoint],
    n_observed: int,
    split: str = "test",
) -> list[dict]:
    """One row (split ``"via"``) of [`evaluate`][eaip_torch.experiment.evaluate]'s metrics at
    ``n_observed`` frames of
    ``split`` after conditioning every prediction on ``vias``, with the same metrics without
    them (``*_without``), the mean |mean - value| at the via-points (``via_hit_error``, in
    the DoFs' units) and the mean ratio of the band there after / before (``via_band_ratio``)."""
    if not vias:
        return []
    part = getattr(data, split)
    truth = data.extras.get(f"clean_{split}")
    target = part.demos if truth is None else truth
    obs, t_true = part.observe(int(n_observed), data.observed_dofs)
    pred = model.predict(obs, env=part.env if model.uses_env else None)
    via = condition_on_vias(pred, vias, target)
    hit, ratio = [], []
    for v in vias:
        d = list(v.dofs)
        hit.append((via.mean[:, v.step, d] - via_targets(v, target)).abs().mean())
        ratio.append((via.std[:, v.step, d] / pred.std[:, v.step, d]).mean())
    base = _metrics(pred, target, t_true, data)
    row = {"split": "via", "observed": int(n_observed), **_metrics(via, target, t_true, data)}
    row.update({f"{k}_without": v for k, v in base.items()})
    row["n_via"] = len(vias)
    row["via_hit_error"] = float(torch.stack(hit).mean())
    row["via_band_ratio"] = float(torch.stack(ratio).mean())
    return [row]


# --- atomic output -------------------------------------------------------------------------
def _clean(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def write_metrics(rows: list[dict], folder: str | os.PathLike, meta: dict | None = None) -> None:
    """``metrics.json`` (rows + meta) and ``metrics.csv`` (rows), each written atomically."""
    folder = Path(folder)
    payload = {"meta": meta or {}, "rows": [{k: _clean(v) for k, v in r.items()} for r in rows]}
    write_atomic(folder / "metrics.json", json.dumps(payload, indent=2))
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    write_atomic(folder / "metrics.csv", buf.getvalue())


def recording_experiment_data(
    recording,
    test_fraction: float = 0.2,
    seed: int = 0,
    rate_hz: float = 30.0,
    name: str = "recording",
) -> ExperimentData:
    """Demonstrations of a [`Recording`][eaip_torch.data.recordings.Recording] as
    [`ExperimentData`][eaip_torch.experiment.ExperimentData].

    The partner's (human) DoFs are observed. A seeded ``test_fraction`` of the
    demonstrations is held out. A recording stores time-scaled demonstrations; their raw
    camera-frame versions (what the robot would see at ``rate_hz``) are rebuilt from each
    demonstration's duration, or taken as the time-scaled ones when durations are absent.
    """
    from .dmp import resample

    for name, v in (("test_fraction", test_fraction), ("rate_hz", rate_hz)):
        if isinstance(v, bool) or not isinstance(v, numbers.Real):
            raise TypeError(f"{name} must be a number, got {type(v).__name__} {v!r}")
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must lie in [0, 1), got {test_fraction!r}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a finite frame rate > 0 (Hz), got {rate_hz!r}")
    seed = check_int(seed, "seed", minimum=0)
    demos = recording.demos()
    s, t = demos.shape[:2]
    n_test = round(test_fraction * s)
    if s - n_test < 2 or (test_fraction > 0 and n_test < 1):
        raise ValueError(
            f"cannot split {s} demonstrations with test_fraction={test_fraction}: need >= 2 "
            "training and >= 1 test demonstration"
        )
    if recording.durations is not None:
        lengths = (recording.durations * rate_hz).round().long().clamp_min(3)
    else:
        lengths = torch.full((s,), t, dtype=torch.long)
    raw = [resample(demos[i], int(lengths[i])) for i in range(s)]
    perm = torch.randperm(s, generator=torch.Generator().manual_seed(seed)).tolist()
    test_ids, train_ids = sorted(perm[:n_test]), sorted(perm[n_test:])
    labels = [f"demo_{i:03d}" for i in range(s)]

    def split(ids):
        return Split(
            demos[ids],
            recording.env[ids],
            lengths[ids],
            [raw[i] for i in ids],
            [labels[i] for i in ids],
        )

    if not test_ids:
        warnings.warn(
            f"test_fraction=0: every demonstration trains the model, and the test split is the "
            f"training demonstration {labels[train_ids[0]]}, so its metrics are in-sample (give "
            "test_fraction > 0 to hold demonstrations out)",
            UserWarning,
            stacklevel=2,
        )
    return ExperimentData(
        name=name,
        train=split(train_ids),
        test=split(test_ids if test_ids else train_ids[:1]),
        dof_names=[*recording.human_names, *recording.robot_names],
        observed_dofs=list(range(recording.n_human)),
    )


def npz_experiment_data(
    path: str, test_fraction: float = 0.2, seed: int = 0, rate_hz: float = 30.0
) -> ExperimentData:
    """Demonstrations from an NPZ file (schema:
    [`eaip_torch.data.recordings`][eaip_torch.data.recordings]), read with
    ``allow_pickle=False``."""
    from .data.recordings import load_npz

    if not path:
        raise ValueError("data.path must name an NPZ file of demonstrations")
    return recording_experiment_data(load_npz(path), test_fraction, seed, rate_hz, name="npz")
