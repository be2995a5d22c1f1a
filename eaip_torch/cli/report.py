"""``eaip-report``: aggregate a sweep into one table, the paper's claims measured, and Fig 4.

    eaip-report outputs/multirun/<date>            # writes results.md/.csv, fig4*.png
    eaip-report <sweep> --rank dtw_mean --at 100   # rank jobs by a metric

Each job's metrics.json is read from its own subdirectory. The report says how many jobs finished,
which failed (error.txt's last line, a corrupt metrics.json, or a folder left without either) and
which are missing (launched by the sweep per its multirun.yaml, but no folder), and aggregates the
finished ones.
"""

from __future__ import annotations

import argparse
import collections
import csv
import io
import json
import re
import sys
from pathlib import Path

from eaip_torch.experiment import write_atomic


def _jobs(sweep: Path) -> list[Path]:
    return sorted(p for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))


def _job_num(job: Path) -> int | None:
    head = job.name.split("_", 1)[0]
    return int(head) if head.isdigit() else None


def _why(job: Path) -> str:
    err = job / "error.txt"
    if not err.is_file():
        return "no metrics.json and no error.txt: stopped before it finished"
    lines = err.read_text(errors="replace").strip().splitlines()
    return lines[-1] if lines else "empty error.txt"


def read_metrics(f: Path) -> dict:
    """A job's metrics.json, its layout checked: a ValueError that names the file otherwise."""
    try:
        payload = json.loads(f.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{f} is not valid JSON ({err})") from None
    if (
        not isinstance(payload, dict)
        or not isinstance(payload.get("meta"), dict)
        or not isinstance(payload.get("rows"), list)
        or not all(isinstance(r, dict) for r in payload["rows"])
    ):
        raise ValueError(f"{f} must be an object with 'meta' (object) and 'rows' (list of objects)")
    for r in payload["rows"]:
        missing = [k for k in ("split", "observed", "dtw_mean") if k not in r]
        if missing:
            raise ValueError(f"{f}: a row lacks {missing}")
    return payload


def expected_jobs(sweep: Path) -> int | None:
    """How many jobs the sweep launched, from its multirun.yaml (the sweeper's parameters and
    the command line's overrides, expanded as Hydra's basic sweeper does); None if unknown."""
    f = sweep / "multirun.yaml"
    if not f.is_file():
        return None
    try:
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser
        from omegaconf import OmegaConf

        cfg = OmegaConf.load(f)
        params = cfg.hydra.sweeper.get("params") or {}
        args = [f"{k}={v}" for k, v in params.items()] + list(cfg.hydra.overrides.task)
        parsed = OverridesParser.create().parse_overrides(overrides=args)
        batches = BasicSweeper.split_arguments(parsed, None)
        return sum(len(b) for b in batches)
    except Exception:
        return None


def load_sweep(sweep: Path) -> tuple[list[dict], list[str], list[str]]:
    """The rows of every finished job; the failed jobs (with why); the missing ones (jobs the
    sweep launched that left no folder, e.g. after the sweep was stopped)."""
    rows, failed = [], []
    nums = set()
    for job in _jobs(sweep):
        num = _job_num(job)
        if num is not None:
            nums.add(num)
        f = job / "metrics.json"
        # a job whose last run failed left error.txt (each run removes an earlier one): its
        # folder may still hold a metrics.json of an earlier run, or one written before it failed
        if (job / "error.txt").is_file() or not f.is_file():
            if num is not None or (job / "error.txt").is_file():
                failed.append(f"{job.name} ({_why(job)})")
            continue
        try:
            payload = read_metrics(f)
        except ValueError as err:
            failed.append(f"{job.name} (corrupt metrics.json: {err})")
            continue
        # the meta's scalars go on every row; its nested records (the noise search's curves,
        # the learner's summary) stay in the job's metrics.json
        meta = {k: v for k, v in payload["meta"].items() if not isinstance(v, dict | list)}
        for r in payload["rows"]:
            rows.append({**meta, **r, "job": job.name})
    n = expected_jobs(sweep)
    limit = n if n is not None else (max(nums) + 1 if nums else 0)
    missing = [f"job {i}" for i in range(limit) if i not in nums]
    return rows, failed, missing


def load_task_summaries(sweep: Path) -> list[dict]:
    """Per-job task results (e.g. the Baxter covering task's task_summary.json)."""
    out = []
    for job in sorted(p for p in sweep.iterdir() if p.is_dir() and not p.name.startswith(".")):
        f = job / "task_summary.json"
        if f.is_file() and not (job / "error.txt").is_file():  # (a failed job: listed as such)
            try:
                meta = read_metrics(job / "metrics.json")["meta"]
                task_rows = json.loads(f.read_text(encoding="utf-8"))
            except (OSError, ValueError):  # listed as failed by load_sweep, or unreadable
                print(f"report: skipping {f}: its job has no readable metrics", file=sys.stderr)
                continue
            for r in task_rows:
                out.append({**r, "job": job.name, "trainer": meta.get("trainer", "closed_form")})
    return out


def load_lasa_summaries(sweep: Path) -> list[tuple[str, list[dict]]]:
    """Per job, the LASA study's summary (``lasa_summary.json``, data=lasa runs): one row per
    study, observed fraction and group. A summary of an earlier release (per shape, without
    those fields) is skipped with a note."""
    out = []
    for job in _jobs(sweep):
        f = job / "lasa_summary.json"
        if not f.is_file() or (job / "error.txt").is_file():  # (a failed job: listed as such)
            continue
        try:
            summary = json.loads(f.read_text(encoding="utf-8"))
            if not isinstance(summary, list) or not all(isinstance(r, dict) for r in summary):
                raise ValueError("not a list of objects")
            if not all({"study", "fraction", "group"} <= set(r) for r in summary):
                raise ValueError("a per-shape summary of an earlier release; rerun the job")
        except (OSError, UnicodeDecodeError, ValueError) as err:
            print(f"report: skipping {f}: {err}", file=sys.stderr)
            continue
        out.append((job.name, summary))
    return out


def task_table(rows: list[dict]) -> str:
    """Success, pose errors and peak heights averaged over objects, per job, model and split."""
    lines = [
        "| job | trainer | model | split | covering success | position RMSE (m) | "
        "orientation error (rad) | mean abs peak error (m) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    keys = sorted({(r["job"], r["model"], r["split"]) for r in rows})
    for job, model, split in keys:
        sel = [r for r in rows if (r["job"], r["model"], r["split"]) == (job, model, split)]
        w = sum(r["n"] for r in sel)

        def avg(k, sel=sel, w=w):
            return sum(r[k] * r["n"] for r in sel) / w

        peak = sum(abs(r["peak_height"] - r["true_peak_height"]) * r["n"] for r in sel) / w
        lines.append(
            f"| {job} | {sel[0]['trainer']} | {model} | {split} | {avg('success'):.0%} | "
            f"{avg('position_rmse'):.3f} | {avg('orientation_error'):.3f} | {peak:.3f} |"
        )
    return "\n".join(lines)


def _get(rows, **kw):
    out = [r for r in rows if all(r.get(k) == v for k, v in kw.items())]
    return sorted(out, key=lambda r: r["observed"])


def _fmt(r):
    return f"{r['dtw_mean']:.0f} ± {r['dtw_std']:.0f}"


def accuracy_table(rows, space="position", noise=0.0) -> str:
    """The test DTW by observed length of each model and observation; where several jobs of
    a sweep share one (a sweep over another setting), one line per job, named by it."""
    lengths = sorted({r["observed"] for r in rows if r["split"] == "test"})
    at = 100 if 100 in lengths or not lengths else lengths[-1]  # where coverage is read
    head = "| model | observe | " + " | ".join(f"t*={n}" for n in lengths)
    lines = [f"{head} | coverage95 @{at} |", "|" + "---|" * (len(lengths) + 3)]
    for model in ("ip", "eaip"):
        for obs in ("full", "partial"):
            sel = _get(
                rows, model=model, observe=obs, obs_space=space, noise_std=noise, split="test"
            )
            jobs = list(dict.fromkeys(r.get("job") for r in sel))
            for job in jobs:
                by = {r["observed"]: r for r in sel if r.get("job") == job}
                cov = by[at]["coverage95"] if at in by else float("nan")
                cells = " | ".join(_fmt(by[n]) if n in by else "–" for n in lengths)
                label = obs if len(jobs) == 1 else f"{obs} (job {job})"
                lines.append(
                    f"| {model.upper().replace('EAIP', 'EaIP')} | {label} | {cells} | {cov:.2f} |"
                )
    return "\n".join(lines)


def robustness_table(rows, at=100) -> str:
    lines = [
        "| model | observe | obs space | noise (px) | DTW | coverage95 | phase error (% T) |",
        "|---|---|---|---|---|---|---|",
    ]

    def condition(r):
        return (r["noise_std"], r["obs_space"], r["observe"], r["model"])

    sel = sorted((r for r in rows if r["split"] == "test" and r["observed"] == at), key=condition)
    counts = collections.Counter(map(condition, sel))
    for r in sel:
        # jobs that share the condition (a sweep over another setting): each named by its job
        shared = counts[condition(r)] > 1
        observe = f"{r['observe']} (job {r.get('job')})" if shared else r["observe"]
        lines.append(
            f"| {r['model']} | {observe} | {r['obs_space']} | {r['noise_std']:g} | "
            f"{_fmt(r)} | {r['coverage95']:.2f} | {100 * r['phase_error']:.1f} |"
        )
    return "\n".join(lines)


def _grid_series(rows, space, noise):
    """The test DTW by observed length of IP full, IP partial, EaIP full and EaIP partial
    under one condition (each a dict {observed: dtw_mean}; empty where the sweep lacks it)."""

    def series(model, obs):
        return {
            r["observed"]: r["dtw_mean"]
            for r in _get(
                rows, model=model, observe=obs, obs_space=space, noise_std=noise, split="test"
            )
        }

    return (
        series("ip", "full"),
        series("ip", "partial"),
        series("eaip", "full"),
        series("eaip", "partial"),
    )


def claims(rows, space="position", noise=0.0) -> list[str]:
    out = []

    ipf, ipp, eaf, eap = _grid_series(rows, space, noise)
    if ipf and eaf:
        lo, hi = min(ipf), max(ipf)
        improve = ipf[hi] < ipf[lo] and eaf[hi] < eaf[lo]
        short = [n for n in eaf if n <= 100 and n in ipf]
        beats = all(eaf[n] < ipf[n] for n in short)
        out.append(
            f"1. Full observation — both improve with more observation: "
            f"{'HOLDS' if improve else 'DOES NOT HOLD'} (IP {ipf[lo]:.0f} → {ipf[hi]:.0f}, "
            f"EaIP {eaf[lo]:.0f} → {eaf[hi]:.0f} from t*={lo} to {hi}); EaIP beats IP for "
            f"t* ≤ 100: {'HOLDS' if beats else 'DOES NOT HOLD'} "
            f"({', '.join(f'{n}: {eaf[n]:.0f} vs {ipf[n]:.0f}' for n in short)})."
        )
    if ipp and eap and eaf:
        n = 300 if 300 in ipp else max(ipp)
        ratio = ipp[n] / eap[n]
        same = max(eap[k] / eaf[k] for k in eap if k in eaf)
        bad = sorted(k for k in eap if k in eaf and eap[k] / eaf[k] >= SAME)
        where = (
            f"; fails at t* = {', '.join(f'{k} ({eap[k] / eaf[k]:.2f})' for k in bad)}"
            if bad
            else ""
        )
        out.append(
            f"2. Partial observation (X only) — IP still inaccurate at t*={n} (60% of T): IP "
            f"{ipp[n]:.0f} vs EaIP {eap[n]:.0f} ({ratio:.1f}× worse): "
            f"{'HOLDS' if ratio > 2 else 'DOES NOT HOLD'}; EaIP partial ≈ EaIP full (worst "
            f"ratio over t* {same:.2f}{where}): {'HOLDS' if same < SAME else 'DOES NOT HOLD'}."
        )
    for obs in ("partial", "full"):
        nov = {
            r["model"]: r
            for r in rows
            if r["split"] == "novel"
            and r["observe"] == obs
            and r["obs_space"] == space
            and r["noise_std"] == noise
        }
        if "eaip" in nov and "peak_error" in nov["eaip"]:
            e, i = nov["eaip"], nov.get("ip")
            out.append(
                f"3. Novel objects D and E ({obs} observation, t*={e['observed']}): mean "
                f"peak-height error EaIP {e['peak_error']:.1f} px"
                + (f" vs IP {i['peak_error']:.1f} px" if i else "")
                + f"; DTW EaIP {e['dtw_mean']:.0f}"
                + (f" vs IP {i['dtw_mean']:.0f}." if i else ".")
            )
    return out


def via_table(rows) -> str:
    """The effect of ``eval.via_points``: each job's rows of split ``via`` (its test split at
    main_length conditioned on the via-points) beside the same predictions without them."""
    lines = [
        "| job | model | observe | obs space | t* | via-points | DTW without → with | "
        "RMSE without → with | coverage95 without → with | hit error | band ratio |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted((r for r in rows if r["split"] == "via"), key=lambda r: r["job"]):
        lines.append(
            f"| {r['job']} | {r['model']} | {r['observe']} | {r['obs_space']} | "
            f"{r['observed']} | {r['n_via']} | {r['dtw_mean_without']:.0f} → {r['dtw_mean']:.0f} "
            f"| {r['rmse_without']:.3g} → {r['rmse']:.3g} | {r['coverage95_without']:.2f} → "
            f"{r['coverage95']:.2f} | {r['via_hit_error']:.2g} | {r['via_band_ratio']:.3f} |"
        )
    return "\n".join(lines)


# EaIP partial is "about as accurate as" EaIP full where its DTW is at most this many times
# full's (the claims' threshold, as in claims())
SAME = 1.5


def _conditions(rows):
    spaces = sorted({r["obs_space"] for r in rows}, key=lambda s: (s != "position", s))
    noises = sorted({r["noise_std"] for r in rows})
    return [(s, n) for s in spaces for n in noises if _get(rows, obs_space=s, noise_std=n)]


def _verdicts(rows, space, noise) -> dict[str, str]:
    """Each claim's verdict under one condition, with the numbers it rests on."""

    ipf, ipp, eaf, eap = _grid_series(rows, space, noise)
    out = {}

    def verdict(ok: bool) -> str:
        return "holds" if ok else "**fails**"

    if ipf and eaf:
        lo, hi = min(ipf), max(ipf)
        ok = ipf[hi] < ipf[lo] and eaf[hi] < eaf[lo]
        out["1a"] = (
            f"{verdict(ok)}: IP {ipf[lo]:.0f} → {ipf[hi]:.0f}, EaIP {eaf[lo]:.0f} → {eaf[hi]:.0f}"
        )
        short = [n for n in eaf if n <= 100 and n in ipf]
        worst = max(eaf[n] / ipf[n] for n in short) if short else float("nan")
        out["1b"] = f"{verdict(worst < 1)}: EaIP/IP at most {worst:.2f}"
    if ipp and eap:
        n = 300 if 300 in ipp else max(ipp)
        ratio = ipp[n] / eap[n]
        out["2a"] = f"{verdict(ratio > 2)}: IP/EaIP {ratio:.1f}× at t*={n}"
    if eap and eaf:
        common = sorted(k for k in eap if k in eaf)
        ratios = {k: eap[k] / eaf[k] for k in common}
        bad = [k for k in common if ratios[k] >= SAME]
        cell = ", ".join(f"{k}: {ratios[k]:.2f}" for k in common)
        if bad:
            out["2b"] = f"**fails** at t* = {', '.join(map(str, bad))} (partial/full {cell})"
        else:
            out["2b"] = f"holds (partial/full {cell})"
    return out


CLAIMS = {
    "1a": "1a. Full observation: IP and EaIP improve with more observation",
    "1b": "1b. Full observation: EaIP beats IP for t* ≤ 100",
    "2a": "2a. Partial (X only): IP still inaccurate at 60% of T (> 2× EaIP)",
    "2b": f"2b. Partial (X only): EaIP partial ≈ EaIP full (< {SAME}×)",
}


def claims_table(rows) -> list[str]:
    """The paper's claims under every condition the sweep holds (observation space × tracking
    noise), each verdict with its numbers, and where a verdict depends on the data."""
    conds = _conditions(rows)
    table = {c: _verdicts(rows, *c) for c in conds}
    keys = [k for k in CLAIMS if any(k in v for v in table.values())]
    if not keys:
        return []
    head = "| claim | " + " | ".join(f"{s}, {n:g} px" for s, n in conds) + " |"
    lines = [head, "|" + "---|" * (len(conds) + 1)]
    for k in keys:
        cells = " | ".join(table[c].get(k, "–") for c in conds)
        lines.append(f"| {CLAIMS[k]} | {cells} |")
    lines += ["", *depends_on_data(rows, table)]
    return lines


def depends_on_data(rows, table) -> list[str]:
    """Sentences saying where a claim's verdict changes with the condition or the observed
    length, i.e. where it is a property of these demonstrations rather than of the method."""
    out = []
    for k in CLAIMS:
        cells = {c: v[k] for c, v in table.items() if k in v}
        verdicts = {c: not v.startswith("**fails**") for c, v in cells.items()}
        if len(set(verdicts.values())) > 1:
            held = [f"{s} {n:g} px" for (s, n), ok in verdicts.items() if ok]
            failed = [f"{s} {n:g} px" for (s, n), ok in verdicts.items() if not ok]
            out.append(
                f"- Claim {k} depends on the data: it holds on {', '.join(held)} and fails on "
                f"{', '.join(failed)} (numbers in the table)."
            )
    part = table.get(("position", 0.0), {}).get("2b", "")
    if "fails at" in part:
        toy = any(r.get("data") == "toy" for r in rows)
        why = (
            " On this toy, the full observation has by then seen the Y plateau's offset above "
            "the object, which X alone does not carry: the gap comes from what the "
            "demonstrations put in Y, not from the EaIP."
            if toy
            else ""
        )
        out.append(
            f"- Claim 2b holds only for short observations: in position space on clean data it "
            f"{part.removeprefix('**fails**')}.{why}"
        )
    return out


def noise_table(rows) -> str:
    """The noise levels each job's fit used (chosen by "auto" or fixed): sigma^2, the
    frames' correlation kappa (where the job's metrics hold it) and sigma_e^2."""
    jobs = {}
    for r in rows:
        jobs.setdefault(r["job"], r)
    if not any("noise_var" in r for r in jobs.values()):
        return ""
    lines = [
        "| model | observe | obs space | noise (px) | σ² | κ | σ_e² |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in sorted(
        jobs.values(),
        key=lambda r: (r.get("obs_space"), r.get("noise_std"), r.get("observe"), r["model"]),
    ):
        env = r.get("env_noise_var")
        spec = "auto" if r.get("noise_var_spec") == "auto" else "fixed"
        env_spec = r.get("env_noise_var_spec")
        env_cell = "–" if env is None else f"{env:.3g} ({env_spec})"
        kappa = r.get("frame_correlation")
        k_cell = "–" if kappa is None else f"{kappa:.3g} ({r.get('frame_correlation_spec')})"
        lines.append(
            f"| {r['model']} | {r.get('observe')} | {r.get('obs_space')} | "
            f"{r.get('noise_std', 0):g} | {r['noise_var']:.3g} ({spec}) | {k_cell} | {env_cell} |"
        )
    return "\n".join(lines)


def rank(rows, metric: str, at: int, split: str = "test") -> str:
    """Jobs ordered by ``metric`` on ``split`` (lower first), with their test figures beside."""
    sel = [r for r in rows if r["split"] == split and r["observed"] == at]
    if not sel or metric not in sel[0]:
        raise SystemExit(f"report: no {split!r} rows with metric {metric!r} at observed={at}")
    sel.sort(key=lambda r: r[metric])
    test = {r["job"]: r for r in rows if r["split"] == "test" and r["observed"] == at}
    nan = float("nan")
    lines = [
        f"| rank | job | {split} {metric} @ {at} | test {metric} | test coverage95 |",
        "|---|---|---|---|---|",
    ]
    for i, r in enumerate(sel):
        t = test.get(r["job"], {})
        lines.append(
            f"| {i + 1} | {r['job']} | {r[metric]:.2f} | {t.get(metric, nan):.2f} | "
            f"{t.get('coverage95', nan):.2f} |"
        )
    return "\n".join(lines)


START, END = "<!-- results:start -->", "<!-- results:end -->"

# the observed lengths the README's headline shows (where the sweep has them)
HEADLINE_LENGTHS = (25, 100, 300)


def headline(rows, sweep: Path, results: str | None = None) -> str:
    """The README's short version of the report: the test DTW in position space on clean data
    at a few observed lengths, the claims' verdicts there, and the novel objects' peak error.
    ``results`` names the page that holds every table."""
    lines = [f"Produced by `make readme` (sweep `{sweep.name}`)"]
    lines[0] += f"; every table of the sweep: [{results}]({results})." if results else "."
    test = [r for r in rows if r["split"] == "test"]
    space = "position" if any(r["obs_space"] == "position" for r in test) else None
    noise = min((r["noise_std"] for r in test if r["obs_space"] == space), default=None)
    if space is None:
        return "\n".join(lines)
    have = sorted({r["observed"] for r in test})
    lengths = [n for n in HEADLINE_LENGTHS if n in have] or have
    lines += [
        "",
        f"DTW distance (px, mean ± std over the test movements), {space} space, "
        f"{noise:g} px tracking noise:",
        "",
        "| model | observe | " + " | ".join(f"t*={n}" for n in lengths) + " | coverage95 @100 |",
        "|" + "---|" * (len(lengths) + 3),
    ]
    for model in ("ip", "eaip"):
        for obs in ("full", "partial"):
            sel = _get(rows, model=model, observe=obs, obs_space=space, noise_std=noise)
            by = {r["observed"]: r for r in sel if r["split"] == "test"}
            if not by:
                continue
            cov = by.get(100, by[max(by)])["coverage95"]
            cells = " | ".join(_fmt(by[n]) if n in by else "–" for n in lengths)
            name = model.upper().replace("EAIP", "EaIP")
            lines.append(f"| {name} | {obs} | {cells} | {cov:.2f} |")
    verdicts = _verdicts(rows, space, noise)
    if verdicts:
        lines += ["", "The paper's claims there:", ""]
        lines += [f"- {CLAIMS[k].split('. ', 1)[1]}: {v}." for k, v in verdicts.items()]
    for r in claims(rows, space, noise):
        if r.startswith("3. Novel objects D and E (partial"):
            lines.append("- " + r.removeprefix("3. "))
    return "\n".join(lines)


def _escape_stars(text: str) -> str:
    """``t*`` and ``e*`` as literal asterisks in Markdown (two on a line would read as emphasis),
    outside code spans; ``**bold**`` is kept."""
    parts = re.split(r"(`[^`]*`)", text)
    return "".join(
        p if p.startswith("`") else re.sub(r"(?<=[A-Za-z])\*(?!\*)", r"\\*", p) for p in parts
    )


def _between_markers(path: Path, body: str) -> None:
    """Replace what lies between the results markers of ``path`` by ``body`` (Markdown),
    atomically; a file without both markers, in that order, is refused and left as it is."""
    body = _escape_stars(body)
    doc = path.read_text(encoding="utf-8")
    i, j = doc.find(START), doc.find(END)
    if i < 0 or j < i:
        raise SystemExit(f"report: {path} has no {START} ... {END} section")
    write_atomic(path, f"{doc[: i + len(START)]}\n{body}\n{doc[j:]}")


def update_readme(readme: Path, rows, sweep: Path, results: Path | None = None) -> None:
    """Put the headline between the README's results markers (the numbers are never typed).
    ``results``, the page with every table, is linked relative to the README."""
    link = None
    if results is not None:
        try:
            link = Path(results).resolve().relative_to(readme.resolve().parent).as_posix()
        except ValueError:
            link = str(results)
    _between_markers(readme, headline(rows, sweep, link))


def update_results(page: Path, text: str, sweep: Path) -> None:
    """Put the whole report (every table) between the results markers of a docs page."""
    body = text.replace(
        f"# Results of `{sweep}`", f"Produced by `make readme` (sweep `{sweep.name}`):"
    )
    _between_markers(page, body)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="eaip-report",
        # the module doc without its reST markup (``eaip-report`` showed literally)
        description=__doc__.replace("``", ""),
        formatter_class=argparse.RawTextHelpFormatter,
    )
    ap.add_argument("sweep", type=Path, help="a sweep's folder (outputs/multirun/<date>)")
    ap.add_argument("--rank", metavar="METRIC", help="rank the jobs by this metric (lower first)")
    ap.add_argument("--at", type=int, default=100, help="observed length to rank/summarise at")
    ap.add_argument(
        "--split",
        default=None,
        help="split to rank by (default: val where the jobs have one, else test)",
    )
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument(
        "--update-readme",
        type=Path,
        metavar="README",
        help="replace the text between the results markers of README with the headline table",
    )
    ap.add_argument(
        "--update-results",
        type=Path,
        metavar="PAGE",
        help="replace the text between the results markers of PAGE with the whole report",
    )
    args = ap.parse_args(argv)
    if not args.sweep.is_dir():
        print(f"report: {args.sweep} is not a directory", file=sys.stderr)
        return 2
    rows, failed, missing = load_sweep(args.sweep)
    finished = sorted({r["job"] for r in rows})
    if not rows:
        print(
            f"report: no job in {args.sweep} wrote metrics.json (failed: {failed}; "
            f"missing: {missing})",
            file=sys.stderr,
        )
        return 1
    parts = [f"# Results of `{args.sweep}`", ""]
    status = f"**Jobs:** {len(finished)} finished, {len(failed)} failed, {len(missing)} missing"
    parts += [status, ""]
    if failed:
        parts += [f"**Failed jobs:** {', '.join(failed)}", ""]
    if missing:
        parts += [
            f"**Missing jobs (launched, no folder: the sweep stopped before them):** "
            f"{', '.join(missing)}",
            "",
        ]
    if args.rank:
        split = args.split or ("val" if any(r["split"] == "val" for r in rows) else "test")
        parts += [
            f"## Jobs ranked by {args.rank} on the {split} split",
            "",
            rank(rows, args.rank, args.at, split),
            "",
        ]
    spaces = sorted({r["obs_space"] for r in rows}, key=lambda s: (s != "position", s))
    noises = sorted({r["noise_std"] for r in rows})
    for space in spaces:
        for noise in noises:
            if not _get(rows, obs_space=space, noise_std=noise, split="test"):
                continue
            parts += [
                f"## DTW distance (px, mean ± std over test samples): {space} space, "
                f"noise {noise:g} px",
                "",
                accuracy_table(rows, space, noise),
                "",
            ]
    if any(r["split"] == "via" for r in rows):
        parts += [
            "## Via-points (eval.via_points): the test predictions conditioned on them",
            "",
            "hit error: mean |mean − value| at the via-points (DoF units); band ratio: the "
            "band there after / before.",
            "",
            via_table(rows),
            "",
        ]
    tasks = load_task_summaries(args.sweep)
    if tasks:
        parts += ["## Task metrics (task_summary.json of each job)", "", task_table(tasks), ""]
    lasa = load_lasa_summaries(args.sweep)
    if lasa:
        from eaip_torch.data.lasa import lasa_table

        parts += [
            "## LASA: mean error on the unseen rest / that of the prior mean, per study, group "
            "and observed fraction, beside the baselines; 95% band coverage and phase error "
            "(lasa_summary.json of each job; per shape: lasa_rows.csv)",
            "",
            "\n".join(
                line
                for i, (job, summary) in enumerate(lasa)
                for line in lasa_table(summary, job=job).splitlines()[(2 if i else 0) :]
            ),
            "",
        ]
    parts += ["## The paper's claims, measured (position space, clean data)", ""]
    parts += claims(rows) or ["(the sweep does not hold the IP/EaIP × full/partial grid)"]
    table = claims_table(rows)
    if table:
        parts += ["", "## Where the claims depend on the data", "", *table]
    noise = noise_table(rows)
    if noise:
        parts += ["", "## Noise levels each fit used", "", noise]
    parts += [
        "",
        f"## Observation space and tracking noise at t* = {args.at}",
        "",
        robustness_table(rows, args.at),
        "",
    ]
    text = "\n".join(parts)
    buf = io.StringIO()
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    figs = []
    try:
        # the figures first and the tables after them: a figure that cannot be written (a
        # full disk) leaves no new tables beside the figures of an earlier report
        if not args.no_figures:
            from eaip_torch.plotting import fig4_accuracy

            for space in spaces:
                for noise in noises:
                    if _get(rows, obs_space=space, noise_std=noise, split="test"):
                        out = args.sweep / f"fig4_{space}_noise{noise:g}.png"
                        figs.append(fig4_accuracy(rows, out, noise, space))
        write_atomic(args.sweep / "results.md", text)
        write_atomic(args.sweep / "results.csv", buf.getvalue())
        if args.update_results:
            update_results(args.update_results, text, args.sweep)
        if args.update_readme:
            update_readme(args.update_readme, rows, args.sweep, args.update_results)
    except OSError as err:
        print(f"report: could not write the report: {err}", file=sys.stderr)
        return 1
    print(text)
    print(
        f"\nwrote {args.sweep / 'results.md'}, {args.sweep / 'results.csv'}"
        + "".join(f", {f}" for f in figs)
    )
    print(status, file=sys.stderr)
    if failed:
        print(f"{len(failed)} job(s) failed: {', '.join(failed)}", file=sys.stderr)
    if missing:
        print(f"{len(missing)} job(s) missing: {', '.join(missing)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
