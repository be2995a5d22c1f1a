"""Figures of the toy study (paper Figs 2-4). Matplotlib is imported lazily, with Agg."""

from __future__ import annotations

from pathlib import Path

import torch

from .data.toy import OBJECT_X
from .experiment import ExperimentData, write_atomic
from .primitives import InteractionPrimitive


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    buf = __import__("io").BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return write_atomic(path, buf.getvalue())


# the units of each data set's DoFs: the toy studies draw in pixels, LASA's tablet in mm
_DATA_UNITS = {"toy": "px", "toy_nonlinear": "px", "lasa": "mm"}


def dof_units(data: ExperimentData) -> list[str]:
    """The unit of each DoF of ``data``, "" where none is known: ``data.extras["dof_units"]``
    (one string per DoF) when given, else px for the toy studies and mm for LASA; DoFs named as
    in the recordings' schema (`eaip_torch.data.recordings`) are hands in m and joint
    angles in rad, the Baxter task's pose features gripper position in m and quaternion parts
    without a unit."""
    n = len(data.dof_names)
    given = data.extras.get("dof_units")
    if given is not None:
        if isinstance(given, str) or len(given) != n:
            raise ValueError(
                f'data.extras["dof_units"] must hold one unit per DoF ({n}), got {given!r}'
            )
        return [str(u) for u in given]
    if data.name in _DATA_UNITS:
        return [_DATA_UNITS[data.name]] * n
    from .data.recordings import HUMAN_NAMES, ROBOT_NAMES

    known = {**dict.fromkeys(HUMAN_NAMES, "m"), **dict.fromkeys(ROBOT_NAMES, "rad")}
    known.update(dict.fromkeys(("gripper_x", "gripper_y", "gripper_z"), "m"))
    return [known.get(name, "") for name in data.dof_names]


def _label(name: str, unit: str) -> str:
    return f"{name} ({unit})" if unit else name


def _observed(data: ExperimentData, dofs) -> str:
    """The observed DoFs by name and index: "x (DoF 0)", "x, y (DoFs 0, 1)"."""
    dofs = list(dofs)
    if len(dofs) > 3:  # e.g. the partner's six hand coordinates
        names = f"{data.dof_names[dofs[0]]} ... {data.dof_names[dofs[-1]]}"
    else:
        names = ", ".join(data.dof_names[d] for d in dofs)
    return f"{names} (DoF{'s' if len(dofs) > 1 else ''} {', '.join(map(str, dofs))})"


def _draw_objects(ax, objects: dict[str, float], style=None) -> None:
    from matplotlib.patches import Rectangle

    x0, x1 = OBJECT_X
    for name, h in objects.items():
        ax.add_patch(Rectangle((x0, 0), x1 - x0, h, fill=False, lw=1.2, **(style or {})))
        ax.text(x1 + 5, h - 12, f"{name} ({h:.0f} px)", fontsize=8)


def fig2_data(data: ExperimentData, path) -> Path:
    """Training (blue) and test (orange) trajectories over the objects (Fig 2)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    for y in data.train.demos:
        ax.plot(y[:, 0], y[:, 1], color="tab:blue", lw=0.8, alpha=0.7)
    for y in data.test.demos:
        ax.plot(y[:, 0], y[:, 1], color="tab:orange", lw=0.8, alpha=0.9)
    _draw_objects(ax, data.objects, {"color": "k"})
    ax.plot([], [], color="tab:blue", label=f"training ({len(data.train.demos)})")
    ax.plot([], [], color="tab:orange", label=f"test ({len(data.test.demos)})")
    ax.set(xlabel="X (px)", ylabel="Y (px)", title="Fig 2: toy demonstrations")
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def fig3_generalisation(
    model: InteractionPrimitive,
    data: ExperimentData,
    path,
    n_observed: int = 100,
    sample: int = 0,
    n_draws: int = 100,
    seed: int = 0,
) -> Path:
    """One test sample with only X observed for ``n_observed`` frames, conditioned on the
    heights of the training objects and of novel ones (Fig 3): posterior draws and mean."""
    if not model.uses_env or tuple(model.observed_dofs) != (0,):
        raise ValueError("fig3 needs an EnvironmentAdaptiveIP that observes X only")
    plt = _plt()
    objects = {**data.objects, **data.extras.get("novel_objects", {})}
    obs, _ = data.test.observe(n_observed, [0])
    g = torch.Generator().manual_seed(seed)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    colours = plt.get_cmap("tab10")
    for i, (name, h) in enumerate(objects.items()):
        pred = model.predict(obs[sample], env=torch.tensor([h]))
        draws = pred.sample(n_draws, generator=g)
        c = colours(i)
        for d in draws:
            ax.plot(d[:, 0], d[:, 1], color=c, alpha=0.04, lw=0.8)
        novel = name in data.extras.get("novel_objects", {})
        ax.plot(
            pred.mean[:, 0],
            pred.mean[:, 1],
            color=c,
            lw=2,
            label=f"{name}: e = {h:.0f} px{' (novel)' if novel else ''}",
        )
    _draw_objects(ax, objects, {"color": "0.5", "ls": "--"})
    truth = data.test.demos[sample]
    ax.plot(truth[:, 0], truth[:, 1], color="k", lw=1, ls=":", label="test sample (true object)")
    ax.plot(
        obs[sample, :, 0],
        torch.stack([r[:n_observed, 1] for r in data.test.raw])[sample],
        color="k",
        lw=3,
        label=f"observed: X only, first {n_observed} frames",
    )
    ax.set(
        xlabel="X (px)",
        ylabel="Y (px)",
        title=f"Fig 3: EaIP predictions, {n_draws} posterior draws per environment",
    )
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, path)


def predictions_plot(
    model: InteractionPrimitive, data: ExperimentData, path, n_observed=100, samples=(0, 5, 10)
) -> Path:
    """Predicted mean and 95% band against the truth for a few test samples, one panel per
    DoF (named, with its unit, `dof_units`)."""
    plt = _plt()
    obs, _ = data.test.observe(n_observed, data.observed_dofs)
    pred = model.predict(obs, env=data.test.env if model.uses_env else None)
    samples = [s for s in samples if s < obs.shape[0]] or [0]
    units = dof_units(data)
    n = len(data.dof_names)
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(5.5 * cols if cols < 3 else 3.6 * cols, 3.6 * rows),
        squeeze=False,
        layout="constrained",  # room for the suptitle above the panels' titles
    )
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    t = torch.arange(data.length)
    t_star = float(pred.t_star.double().mean())
    for k, ax in enumerate(axes.flat[:n]):
        for j, s in enumerate(samples):
            c = f"C{j}"
            m, sd = pred.mean[s, :, k], pred.std[s, :, k]
            ax.fill_between(t, m - 1.96 * sd, m + 1.96 * sd, color=c, alpha=0.2)
            frames = int(data.test.lengths[s])
            label = f"test {s} ({data.test.labels[s]}, {frames} frames)"
            ax.plot(t, m, color=c, lw=1.5, label=label)
            ax.plot(t, data.test.demos[s, :, k], color=c, ls=":", lw=1.2)
        ax.axvline(t_star, color="k", lw=0.8, ls="--", label="end of the observation (mean t*)")
        observed = " (observed)" if k in data.observed_dofs else " (predicted)"
        ax.set_title(data.dof_names[k] + observed, fontsize=9)
        ax.set(
            xlabel=f"time step (of T = {data.length})", ylabel=_label(data.dof_names[k], units[k])
        )
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(
        f"{type(model).__name__}: observed {_observed(data, data.observed_dofs)}, the first "
        f"{n_observed} frames of each test movement; solid = mean, band = 95%, dotted = truth",
        fontsize=9,
    )
    return _save(fig, path)


def via_points_plot(
    model: InteractionPrimitive, data: ExperimentData, path, n_observed: int, vias, sample=0
) -> Path:
    """One test movement predicted without and with the via-points ``vias``
    (`ViaPoint`), one panel per DoF they name: mean and 95% band
    of each, the truth, and the via-points."""
    from .experiment import condition_on_vias, via_targets

    plt = _plt()
    truth = data.extras.get("clean_test")
    target = data.test.demos if truth is None else truth
    obs, _ = data.test.observe(n_observed, data.observed_dofs)
    pred = model.predict(obs, env=data.test.env if model.uses_env else None)
    via = condition_on_vias(pred, vias, target)
    dofs = sorted({d for v in vias for d in v.dofs})
    cols = min(len(dofs), 4)
    rows = -(-len(dofs) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(max(4.0 * cols, 5.5), 3.4 * rows), squeeze=False)
    for ax in axes.flat[len(dofs) :]:
        ax.set_visible(False)
    t = torch.arange(data.length)
    units = dof_units(data)
    for ax, k in zip(axes.flat, dofs, strict=False):
        for p, c, label in ((pred, "tab:blue", "without"), (via, "tab:orange", "with via-points")):
            m, sd = p.mean[sample, :, k], p.std[sample, :, k]
            ax.fill_between(t, m - 1.96 * sd, m + 1.96 * sd, color=c, alpha=0.2)
            ax.plot(t, m, color=c, lw=1.5, label=label)
        ax.plot(t, target[sample, :, k], color="k", ls=":", lw=1.2, label="truth")
        for v in vias:
            if k in v.dofs:
                y = via_targets(v, target)[sample, list(v.dofs).index(k)]
                ax.plot([v.step], [float(y)], "kx", ms=9, mew=2)
        ax.set(
            xlabel=f"time step (of T = {data.length})", ylabel=_label(data.dof_names[k], units[k])
        )
    axes[0][0].plot([], [], "kx", ms=9, mew=2, label="via-point")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(
        f"{type(model).__name__}: test {sample} ({data.test.labels[sample]}), {len(vias)} "
        f"via-point(s); band = 95%\nobserved {_observed(data, data.observed_dofs)}, the first "
        f"{n_observed} frames",
        fontsize=9,
    )
    fig.tight_layout()
    return _save(fig, path)


def fig4_accuracy(table: list[dict], path, noise_std: float = 0.0, obs_space: str = "position"):
    """DTW distance against observed frames, IP vs EaIP, full and partial panels (Fig 4)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    for ax, mode in zip(axes, ("full", "partial")):
        for model, c in (("ip", "tab:blue"), ("eaip", "tab:red")):
            rows = [
                r
                for r in table
                if r["model"] == model
                and r["observe"] == mode
                and r["obs_space"] == obs_space
                and float(r["noise_std"]) == noise_std
                and r["split"] == "test"
            ]
            rows.sort(key=lambda r: r["observed"])
            if not rows:
                continue
            ax.errorbar(
                [r["observed"] for r in rows],
                [r["dtw_mean"] for r in rows],
                yerr=[r["dtw_std"] for r in rows],
                color=c,
                marker="o",
                capsize=3,
                label=model.upper().replace("EAIP", "EaIP"),
            )
        title = {"full": "full observation (X, Y)", "partial": "partial observation (X only)"}
        ax.set(xlabel="observed frames", title=title[mode], yscale="log")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    axes[0].set_ylabel("DTW distance (px)")
    fig.suptitle(f"Fig 4: accuracy ({obs_space} space, noise {noise_std:g} px)", fontsize=10)
    return _save(fig, path)


def plot_responsibilities(mixture, frames, path, env=None, titles=None, suptitle=None):
    """A figure of the responsibilities after each observed frame
    ([`responsibility_trace`][eaip_torch.mixture.responsibility_trace]), one panel per
    movement of ``frames`` (B, T', n), one line per component (named by its skill), written
    to ``path`` (PNG); ``titles``: one per movement. Returns the path."""
    from .mixture import responsibility_trace

    trace = responsibility_trace(mixture, frames, env)
    trace = trace[None] if trace.dim() == 2 else trace
    b, n_obs, k = trace.shape
    if titles is not None and len(titles) != b:
        raise ValueError(f"titles must name the {b} movements, got {len(titles)}")
    plt = _plt()
    cols = min(b, 3)
    rows = -(-b // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False, layout="constrained"
    )
    for ax in axes.flat[b:]:
        ax.set_visible(False)
    frame_no = torch.arange(1, n_obs + 1)
    for i, ax in enumerate(axes.flat[:b]):
        for j in range(k):
            ax.plot(
                frame_no, trace[i, :, j], color=f"C{j}", lw=1.5, label=f"skill {mixture.skills[j]}"
            )
        ax.set(xlabel="frames observed", ylabel="responsibility", ylim=(-0.03, 1.03))
        ax.set_title(titles[i] if titles is not None else f"movement {i}", fontsize=9)
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(
        suptitle or f"MixtureIP, K = {k}: p(skill | the frames so far), streamed frame by frame",
        fontsize=9,
    )
    return _save(fig, path)
