"""The robustness table: the auto noise levels against today's fixed defaults, on data we did
not tune them on.

For an IP and an EaIP, on each row's data, the prediction error and the 95% band's coverage
with ``noise_var="auto", env_noise_var="auto"`` (chosen at fit from the demonstrations) beside
those with the fixed defaults the package had before (``noise_var=0.01``; ``env_noise_var="loo"``,
the regression's leave-one-out residual); with ``--shrinkage`` (as ``make robustness`` runs it),
also those with ``cov_reg="auto"`` added (the opt-in shrinkage of Sigma). Rows:

* the toy (Section IV), full observation, t* = 100 frames: clean and with 3 px noise, with 10
  and with 100 demonstrations per object; error = DTW distance (px) to the clean truth;
* Baxter (Section V), 50 partner frames (1.5 s), 3 held-out partners per object plus the novel
  1.00 m object: 0.5, 1.5 and 3 cm tracking noise with 5 demonstrations per object, and 1.5 cm
  with 3 and with 10; error = the gripper's position RMSE (cm, FK of the predicted joints),
  coverage over the predicted joint angles;
* LASA (real human handwriting), leave-one-out over 5 shapes x 7 demonstrations, 40% observed,
  samples x4; error = RMSE on the unseen rest / that of the prior mean (IP only: no e).

Usage::

    nice -n 10 python scripts/robustness.py     # prints the table (fixed and auto)
    nice -n 10 python scripts/robustness.py --shrinkage --update-readme README.md  # make robustness
    python scripts/robustness.py --rows toy_clean,lasa     # a subset

``--update-readme`` replaces the text between the README's robustness markers, atomically.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import torch

import eaip_torch as ep
from eaip_torch.atomic import write_atomic
from eaip_torch.experiment import evaluate, toy_experiment_data

START, END = "<!-- robustness:start -->", "<!-- robustness:end -->"
SETTINGS = {
    "fixed": {"noise_var": 0.01, "env_noise_var": "loo"},  # the defaults before noise_var="auto"
    "auto": {"noise_var": "auto", "env_noise_var": "auto"},
    # opt-in (--shrinkage): the auto noise levels and cov_reg="auto", the shrinkage of Sigma
    "shrink": {"noise_var": "auto", "env_noise_var": "auto", "cov_reg": "auto"},
}
DEFAULT_SETTINGS = ("fixed", "auto")


class Row(NamedTuple):
    key: str
    data: str  # toy | baxter | lasa
    label: str
    kwargs: dict


ROWS = [
    Row("toy_clean", "toy", "toy, clean, 10 demos/object", {}),
    Row("toy_noise3", "toy", "toy, 3 px noise, 10 demos/object", {"noise_std": 3.0}),
    Row("toy_100", "toy", "toy, clean, 100 demos/object", {"n_train_per_object": 100}),
    Row("baxter_0.5", "baxter", "Baxter, 0.5 cm noise, 5 demos/object", {"noise_std": 0.005}),
    Row("baxter_1.5", "baxter", "Baxter, 1.5 cm noise, 5 demos/object", {"noise_std": 0.015}),
    Row("baxter_3", "baxter", "Baxter, 3 cm noise, 5 demos/object", {"noise_std": 0.03}),
    Row("baxter_n3", "baxter", "Baxter, 1.5 cm noise, 3 demos/object", {"n_per_object": 3}),
    Row("baxter_n10", "baxter", "Baxter, 1.5 cm noise, 10 demos/object", {"n_per_object": 10}),
    Row("lasa", "lasa", "LASA, leave-one-out, 5 shapes x 7 demos (real)", {}),
]
TOY_OBSERVED, BAXTER_OBSERVED = 100, 50


def build(model: str, setting: str, observed_dofs):
    """An IP or EaIP with the row's noise setting; every other argument is the default."""
    s = SETTINGS[setting]
    reg = s.get("cov_reg", 0.0)
    if model == "ip":
        return ep.InteractionPrimitive(observed_dofs, noise_var=s["noise_var"], cov_reg=reg)
    return ep.EnvironmentAdaptiveIP(
        observed_dofs, noise_var=s["noise_var"], env_noise_var=s["env_noise_var"], cov_reg=reg
    )


def chosen(m) -> dict:
    """The sigma^2 (and sigma_e^2) the fitted model predicts with, relative units."""
    out = {"noise_var": float(m.noise_var), "cov_reg": float(m.cov_reg)}
    if m.uses_env:
        out["env_noise_var"] = float(m.prior.env_noise().mean())
    return out


def score_toy(data, m) -> tuple[float, float]:
    (row,) = evaluate(m, data, [TOY_OBSERVED])
    return row["dtw_mean"], row["coverage95"]


def score_baxter(data, m) -> tuple[float, float]:
    """Gripper position RMSE (cm) over the test and novel splits, and the coverage of the
    predicted joint angles (against the noise-free truth; only the hands carry noise)."""
    from eaip_torch.baxter.task import robot_poses

    robot = [d for d in range(len(data.dof_names)) if d not in data.observed_dofs]
    sq, n, inside, count = 0.0, 0, 0.0, 0
    for split in ("test", "novel"):
        part = getattr(data, split)
        truth = data.extras.get(f"clean_{split}", part.demos)
        obs, _ = part.observe(BAXTER_OBSERVED, data.observed_dofs)
        pred = m.predict(obs, env=part.env if m.uses_env else None)
        p_pos, _ = robot_poses(pred.mean[..., robot], "joints")
        t_pos, _ = robot_poses(truth[..., robot], "joints")
        d2 = (p_pos - t_pos).square().sum(-1)
        sq, n = sq + float(d2.sum()), n + d2.numel()
        ok = (truth[..., robot] - pred.mean[..., robot]).abs() <= 1.96 * pred.std[..., robot]
        inside, count = inside + float(ok.sum()), count + ok.numel()
    return 100 * math.sqrt(sq / n), inside / count


def load(row: Row):
    if row.data == "toy":
        return toy_experiment_data(observe="full", **row.kwargs)
    if row.data == "baxter":
        from eaip_torch.data.baxter import baxter_experiment_data

        return baxter_experiment_data(n_test_per_object=3, progress=False, **row.kwargs)
    if row.data == "lasa":
        from eaip_torch.data.lasa import lasa_experiment_data

        return lasa_experiment_data(**row.kwargs)
    raise ValueError(f"row.data must be toy, baxter or lasa, got {row.data!r}")


def run_row(row: Row, data=None, settings=DEFAULT_SETTINGS) -> list[dict]:
    """One result per (model, setting): error, coverage95, the chosen noise levels, seconds."""
    data = load(row) if data is None else data
    out = []
    models = ("ip",) if row.data == "lasa" else ("ip", "eaip")
    for model in models:
        for setting in settings:
            t0 = time.perf_counter()
            m = build(model, setting, data.observed_dofs)
            if row.data == "lasa":
                from eaip_torch.data.lasa import evaluate_study, summarize

                st = data.extras["lasa"]
                rows = evaluate_study(
                    m,
                    st["shapes"],
                    st["observe"],
                    st["observed_fraction"],
                    st["leave_one_out"],
                    st["test_demo"],
                    st["length"],
                )
                s = summarize(rows)[-1]  # over all shapes
                err, cov = s["ratio_mean"], s["coverage95"]
                extra = {"worst": s["ratio_max"], "n_worse_10": s["n_worse_10"], "n": s["n"]}
                picked = {"noise_var": s["noise_var"], "cov_reg": s["cov_reg"]}
            else:
                m.fit(data.train.demos, data.train.env, lengths=data.train.lengths)
                score = score_toy if row.data == "toy" else score_baxter
                err, cov = score(data, m)
                extra, picked = {}, chosen(m)
            out.append(
                {
                    "row": row.key,
                    "label": row.label,
                    "model": model,
                    "setting": setting,
                    "error": err,
                    "coverage95": cov,
                    **picked,
                    **extra,
                    "seconds": time.perf_counter() - t0,
                }
            )
    return out


METRIC = {
    "toy": "DTW (px)",
    "baxter": "gripper RMSE (cm)",
    "lasa": "error / prior-error",
}


def table(results: list[dict]) -> str:
    """The markdown table: one line per (row, model), fixed beside auto (and, where the
    results have it, auto with cov_reg="auto": the shrinkage column group)."""
    shrink = any(r["setting"] == "shrink" for r in results)
    head = (
        "| data | model | error | fixed | auto | auto / fixed | coverage95 fixed | "
        "coverage95 auto | σ² auto | σₑ² auto |"
    )
    if shrink:
        head += " auto + cov_reg | coverage95 auto + cov_reg | cov_reg chosen |"
    lines = [head, "|" + "---|" * head.count(" |")]
    keys = list(dict.fromkeys((r["row"], r["model"]) for r in results))
    data_of = {r.key: r.data for r in ROWS}

    def lasa(r):  # LASA: the worst held-out demonstration and how many > 1.1x
        return f"{r['error']:.3f} (worst {r['worst']:.2f}, {r['n_worse_10']}/{r['n']} > 1.1)"

    for key, model in keys:
        by = {r["setting"]: r for r in results if (r["row"], r["model"]) == (key, model)}
        f, a = by["fixed"], by["auto"]
        env = f"{a['env_noise_var']:.3g}" if "env_noise_var" in a else "–"
        metric = METRIC.get(data_of.get(key, ""), "error")
        err = f"{f['error']:.3g} | {a['error']:.3g}"
        if "worst" in f:
            err = f"{lasa(f)} | {lasa(a)}"
        line = (
            f"| {f['label']} | {'EaIP' if model == 'eaip' else 'IP'} | {metric} | {err} | "
            f"{a['error'] / f['error']:.2f} | {f['coverage95']:.2f} | {a['coverage95']:.2f} | "
            f"{a['noise_var']:.3g} | {env} |"
        )
        if shrink:
            c = by["shrink"]
            e = lasa(c) if "worst" in c else f"{c['error']:.3g}"
            line += f" {e} | {c['coverage95']:.2f} | {c['cov_reg']:.3g} |"
        lines.append(line)
    return "\n".join(lines)


def verdicts(results: list[dict]) -> list[str]:
    """The issue's targets, checked on ``results``: auto at least as good as fixed on every
    row, the 95% band's coverage under auto within [0.9, 0.99], and LASA's mean error /
    prior-error <= 0.62 with no held-out demonstration more than 10% worse than the prior."""
    pairs = {}
    for r in results:
        pairs.setdefault((r["label"], r["model"]), {})[r["setting"]] = r
    name = {"ip": "IP", "eaip": "EaIP"}
    worse = [
        f"{label} {name[m]} ({p['auto']['error'] / p['fixed']['error'] - 1:+.1%})"
        for (label, m), p in pairs.items()
        if p["auto"]["error"] > p["fixed"]["error"]
    ]
    out = [
        "Error, auto against fixed: "
        + (
            "auto is at least as good on every row."
            if not worse
            else f"auto is worse on {len(worse)} of {len(pairs)}: {'; '.join(worse)}."
        )
    ]

    def outside_band(rows: dict, setting: str) -> list[str]:
        """The rows whose 95% band under ``setting`` covers outside [0.9, 0.99]."""
        return [
            f"{label} {name[m]} ({p[setting]['coverage95']:.2f})"
            for (label, m), p in rows.items()
            if not 0.9 <= round(p[setting]["coverage95"], 2) <= 0.99
        ]

    outside = outside_band(pairs, "auto")
    out.append(
        f"Coverage of the 95% band under auto within [0.9, 0.99]: {len(pairs) - len(outside)} "
        f"of {len(pairs)} rows" + (f"; outside: {'; '.join(outside)}." if outside else ".")
    )
    with_shrink = {k: p for k, p in pairs.items() if "shrink" in p}
    if with_shrink:
        better = sum(p["shrink"]["error"] <= p["auto"]["error"] for p in with_shrink.values())
        off = outside_band(with_shrink, "shrink")
        out.append(
            f'With cov_reg="auto" as well (opt-in): error at most auto\'s on {better} of '
            f"{len(with_shrink)} rows; coverage within [0.9, 0.99] on "
            f"{len(with_shrink) - len(off)} of {len(with_shrink)}"
            + (f"; outside: {'; '.join(off)}." if off else ".")
        )
    for p in pairs.values():
        a = p["auto"]
        if "worst" in a:
            met = a["error"] <= 0.62 and a["n_worse_10"] == 0
            out.append(
                f"LASA target (mean error / prior-error <= 0.62, none more than 1.1x): mean "
                f"{a['error']:.3f}, {a['n_worse_10']} of {a['n']} above 1.1x (worst "
                f"{a['worst']:.2f}): {'met' if met else 'NOT MET'}."
            )
    return out


def update_readme(readme: Path, body: str) -> None:
    """Replace what lies between the README's robustness markers by ``body``, atomically; a
    README without both markers (in that order) is refused and left as it is."""
    doc = readme.read_text(encoding="utf-8")
    i, j = doc.find(START), doc.find(END)
    if i < 0 or j < 0 or j < i:
        raise SystemExit(f"robustness: {readme} has no {START} ... {END} section")
    write_atomic(readme, f"{doc[: i + len(START)]}\n{body}\n{doc[j:]}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", default=None, help="comma-separated row keys (default: all)")
    ap.add_argument("--update-readme", type=Path, metavar="README")
    ap.add_argument(
        "--shrinkage",
        action="store_true",
        help='also run auto with cov_reg="auto" (opt-in shrinkage; slower fits)',
    )
    args = ap.parse_args(argv)
    rows = ROWS
    if args.rows:
        keys = args.rows.split(",")
        unknown = sorted(set(keys) - {r.key for r in ROWS})
        if unknown:
            ap.error(f"unknown rows {unknown}; the rows are {[r.key for r in ROWS]}")
        rows = [r for r in ROWS if r.key in keys]
    torch.set_num_threads(1)  # steadier timing on shared cores; the sizes are small
    t0 = time.perf_counter()
    results = []
    for row in rows:
        t = time.perf_counter()
        settings = (*DEFAULT_SETTINGS, "shrink") if args.shrinkage else DEFAULT_SETTINGS
        results += run_row(row, settings=settings)
        print(f"{row.label}: {time.perf_counter() - t:.1f} s", file=sys.stderr)
    text = table(results) + "\n\n" + "\n".join(f"- {v}" for v in verdicts(results))
    total = time.perf_counter() - t0
    print(text)
    print(f"\n{len(rows)} rows in {total:.0f} s", file=sys.stderr)
    if args.update_readme:
        body = (
            f"Produced by `make robustness` ({len(rows)} rows, {total:.0f} s on 2 shared "
            f"cores):\n\n{text}"
        )
        update_readme(args.update_readme, body)
        print(f"wrote the table into {args.update_readme}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
