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
            label=f"{name}: e={h:.0f}{' (novel)' if novel else ''}",
        )
    _draw_objects(ax, objects, {"color": "0.5", "ls": "--"})
    truth = data.test.demos[sample]
    ax.plot(truth[:, 0], truth[:, 1], color="k", lw=1, ls=":", label="test sample (true object)")
    ax.plot(
        obs[sample, :, 0],
        torch.stack([r[:n_observed, 1] for r in data.test.raw])[sample],
        color="k",
        lw=3,
        label=f"observed ({n_observed} steps, X only)",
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
    """Predicted mean and 95% band against the truth for a few test samples."""
    plt = _plt()
    obs, _ = data.test.observe(n_observed, data.observed_dofs)
    pred = model.predict(obs, env=data.test.env if model.uses_env else None)
    samples = [s for s in samples if s < obs.shape[0]] or [0]
    fig, axes = plt.subplots(1, len(data.dof_names), figsize=(11, 3.6))
    t = torch.arange(data.length)
    for k, ax in enumerate(axes):
        for j, s in enumerate(samples):
            c = f"C{j}"
            m, sd = pred.mean[s, :, k], pred.std[s, :, k]
            ax.fill_between(t, m - 1.96 * sd, m + 1.96 * sd, color=c, alpha=0.2)
            ax.plot(t, m, color=c, lw=1.5, label=f"test {s} ({data.test.labels[s]})")
            ax.plot(t, data.test.demos[s, :, k], color=c, ls=":", lw=1.2)
        ax.axvline(float(pred.t_star.double().mean()), color="k", lw=0.8, ls="--")
        ax.set(xlabel="reference step", ylabel=data.dof_names[k])
    axes[0].legend(fontsize=7)
    name = type(model).__name__
    fig.suptitle(
        f"{name}: {n_observed} observed frames of {data.observed_dofs}; "
        "solid = mean, band = 95%, dotted = truth",
        fontsize=9,
    )
    return _save(fig, path)


def via_points_plot(
    model: InteractionPrimitive, data: ExperimentData, path, n_observed: int, vias, sample=0
) -> Path:
    """One test movement predicted without and with the via-points ``vias``
    (:class:`eaip_torch.experiment.ViaPoint`), one panel per DoF they name: mean and 95% band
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
    fig, axes = plt.subplots(rows, cols, figsize=(4.0 * cols, 3.2 * rows), squeeze=False)
    for ax in axes.flat[len(dofs) :]:
        ax.set_visible(False)
    t = torch.arange(data.length)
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
        ax.set(xlabel="step", ylabel=data.dof_names[k])
    axes[0][0].plot([], [], "kx", ms=9, mew=2, label="via-point")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(
        f"{type(model).__name__}: test {sample} ({data.test.labels[sample]}), {n_observed} "
        f"observed frames of {data.observed_dofs}, {len(vias)} via-point(s); band = 95%",
        fontsize=9,
    )
    fig.tight_layout()
    return _save(fig, path)


def fig4_accuracy(table: list[dict], path, noise_std: float = 0.0, obs_space: str = "position"):
    """DTW distance against observed steps, IP vs EaIP, full and partial panels (Fig 4)."""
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
        ax.set(xlabel="observed steps", title=f"{mode} observation", yscale="log")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend()
    axes[0].set_ylabel("DTW distance (px)")
    fig.suptitle(f"Fig 4: accuracy ({obs_space} space, noise {noise_std:g} px)", fontsize=10)
    return _save(fig, path)
