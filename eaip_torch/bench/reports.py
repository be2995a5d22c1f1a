"""The benchmark's reports: the targets table, the markdown, the plots."""

from __future__ import annotations

from pathlib import Path


def _atomic_write(path: Path, text: str | bytes) -> None:
    from eaip_torch.atomic import write_atomic  # late: torch's thread count is set first

    write_atomic(path, text)


def _ms(x):
    return f"{x * 1e3:.3f} ms"


def _us(x):
    return f"{x * 1e6:.0f} µs"


def targets_table(single, default, rss):
    t = []
    st = single["baxter_stages"]
    e2e = st["end_to_end_default"]["median_s"]
    t.append(
        (
            "end-to-end Baxter prediction, default config (mean + std), 1 thread, steady "
            "state (tables kept from earlier calls warm)",
            "≤ 1 ms",
            _ms(e2e),
            e2e <= 1e-3,
        )
    )
    e2v = st["end_to_end_default_varied"]["median_s"]
    t.append(
        (
            "— same, 48 partners at six speeds cycled (t* varies call to call)",
            "(≤ 1 ms)",
            _ms(e2v),
            e2v <= 1e-3,
        )
    )
    e2c = st["end_to_end_default_cold_tables"]["median_s"]
    t.append(
        (
            "— same, every call from emptied tables (clear_cache: a cold start)",
            "(≤ 1 ms)",
            _ms(e2c),
            e2c <= 1e-3,
        )
    )
    e2f = st["end_to_end_fast_refine0"]["median_s"]
    t.append(
        (
            "— same, fast mode phase_refine=0 (non-default, labelled)",
            "(≤ 1 ms)",
            _ms(e2f),
            e2f <= 1e-3,
        )
    )
    so = single["streaming"]["observe"]["median_s"]
    t.append(
        ("streaming update per new frame (observe), 1 thread", "≤ 0.3 ms", _ms(so), so <= 3e-4)
    )
    sp = single["streaming"]["observe_predict_mean_std"]["median_s"]
    t.append(("— observe + predict (mean + std band) per frame, 1 thread", "(info)", _ms(sp), None))
    from .via import target_rows  # the robot's state and standing via-points

    t += target_rows(single)
    from .input_checks import target_rows as check_rows  # what checking the inputs costs

    t += check_rows(single)
    lit = single["literal"]["position_200"]["speedup"]
    t.append(
        (
            "conditioning vs literal numpy inverse, 200 frames, 1 thread",
            "≥ 20×",
            f"{lit:.0f}×",
            lit >= 20,
        )
    )
    litf = single["literal"]["forcing_200"]["speedup"]
    t.append(("— same, forcing space (paper's eqs 11-12)", "≥ 20×", f"{litf:.0f}×", litf >= 20))
    if "dtw" in single:
        one = single["dtw"]["one_query"]
        r1 = one["ours_estimate_phase"]["median_s"] / one["dtai_open_end_distance"]["median_s"]
        t.append(
            (
                "DTW phase, one query (50×300×6) / dtaidistance C open-end distance",
                "≤ 1.5×",
                f"{r1:.2f}×",
                r1 <= 1.5,
            )
        )
        bat = single["dtw"]["batch_256"]
        rb = bat["ours_estimate_phase"]["median_s"] / bat["dtai_open_end_distance_loop"]["median_s"]
        t.append(
            ("DTW phase, B=256 / dtaidistance (loop of C calls)", "< 1×", f"{rb:.2f}×", rb < 1)
        )
        bd = default["dtw"]["batch_256"]
        rbd = bd["ours_estimate_phase"]["median_s"] / bd["dtai_open_end_distance_loop"]["median_s"]
        t.append(
            (
                f"— same, {default['threads']} threads (dtaidistance loop single-threaded)",
                "< 1×",
                f"{rbd:.2f}×",
                rbd < 1,
            )
        )
    rt = single["rollout"]["timing"]
    if "movement_primitives_open_loop" in rt:
        rr = rt["ours_DMP.rollout"]["median_s"] / rt["movement_primitives_open_loop"]["median_s"]
        t.append(("7-DoF × 500-step rollout / movement_primitives", "< 1×", f"{rr:.3f}×", rr < 1))
    for mode, res in (("1 thread", single), (f"{default['threads']} threads", default)):
        for row in res["batched"]:
            if row["B"] == 1024:
                v = row["mean_only_per_s"]
                v2 = row["mean_std_per_s"]
                lab = (
                    "default config" if row["config"] == "default" else "fast mode (phase_refine=0)"
                )
                t.append(
                    (
                        f"batched EaIP B=1024, {lab}, {mode}: mean / mean + std",
                        "≥ 20,000 /s",
                        f"{v:,.0f} /s / {v2:,.0f} /s",
                        v >= 20000,
                    )
                )
                if "mean_std_cold_tables_per_s" in row:
                    vc = row["mean_std_cold_tables_per_s"]
                    t.append(
                        (
                            f"— same, mean + std from emptied tables ({row['distinct_t_star']} "
                            "distinct t* in the batch)",
                            "(≥ 20,000 /s)",
                            f"{vc:,.0f} /s",
                            vc >= 20000,
                        )
                    )
    g = single["streaming"]["growth"]
    flat = len({r["state_bytes"] for r in g}) == 1
    t.append(
        (
            f"streaming memory flat in frames ({g[0]['frames']} … {g[-1]['frames']})",
            "flat",
            f"state {g[0]['state_bytes']} B → {g[-1]['state_bytes']} B; observe "
            f"{_us(g[0]['observe_median_s'])} → {_us(g[-1]['observe_median_s'])}",
            flat,
        )
    )
    t.append(
        (
            f"peak RSS of the Baxter benchmark (fit, {rss['predictions']} predictions, "
            f"{rss['frames']}-frame stream)",
            "report",
            f"{rss['peak_kb'] / 1024:.0f} MiB "
            f"(after imports {rss['after_imports_kb'] / 1024:.0f} MiB)",
            None,
        )
    )
    return t


def markdown(meta, single, default, rss, targets, checks):
    lines = [
        "# eaip_torch real-time benchmark",
        "",
        f"{meta['machine']}; torch {meta['torch']}; quick={meta['quick']}; "
        f"{meta['date']}. Medians of repeated wall-clock runs; timed functions interleaved.",
        "",
        "Peers: " + ", ".join(f"{k} {v}" for k, v in single["peers"].items()),
        "",
        "## Targets",
        "",
        "| target | wanted | measured | met |",
        "|---|---|---|---|",
    ]
    for name, want, got, ok in targets:
        mark = "—" if ok is None else ("yes" if ok else "**no**")
        lines.append(f"| {name} | {want} | {got} | {mark} |")
    for label, res in (("1 thread", single), (f"{default['threads']} threads", default)):
        st = res["baxter_stages"]
        base = res.get("literal_pipeline", {}).get("literal_pipeline", {}).get("median_s")
        lines += [
            "",
            f"## Baxter size, stages ({label}): 6 human + 7 robot DoFs, S=15, M=20, T=300, "
            "50 frames",
            "",
            "| stage | median | p10 … p90 | literal pipeline / this |",
            "|---|---|---|---|",
        ]
        for k, v in st.items():
            ratio = f"{base / v['median_s']:.1f}×" if base else "n/a"
            lines.append(
                f"| {k} | {_ms(v['median_s'])} | {_ms(v['p10_s'])} … {_ms(v['p90_s'])} | {ratio} |"
            )
        if base:
            lines.append(
                f"| literal numpy pipeline (dtaidistance DTW + eq 14 with inv(A) + rollout) "
                f"| {_ms(base)} | | 1× |"
            )
        if "prepare_50_frames_s" in res:
            lines.append(
                f"| one-off: model.prepare(50), every kept table for 50-frame windows "
                f"| {_ms(res['prepare_50_frames_s'])} | | |"
            )
        lines += ["", "| peer comparison | this | peer | peer / this |", "|---|---|---|---|"]
        for key, v in res["literal"].items():
            lines.append(
                f"| conditioning, {key.replace('_', ', ')} frames ({v['rows']} rows) vs literal "
                f"inverse | {_ms(v['ours']['median_s'])} | {_ms(v['literal']['median_s'])} "
                f"| {v['speedup']:.0f}× |"
            )
        if "dtw" in res:
            one, bat = res["dtw"]["one_query"], res["dtw"]["batch_256"]
            d1 = one["dtai_open_end_distance"]["median_s"]
            for k in ("ours_estimate_phase", "ours_dtw_row"):
                lines.append(
                    f"| DTW one query, {k} vs dtaidistance open-end distance (C) "
                    f"| {_us(one[k]['median_s'])} | {_us(d1)} | {d1 / one[k]['median_s']:.2f}× |"
                )
            dw = one["dtai_warping_paths"]["median_s"]
            lines.append(
                f"| DTW one query, ours_estimate_phase vs dtaidistance warping_paths (C, full "
                f"matrix) | {_us(one['ours_estimate_phase']['median_s'])} | {_us(dw)} "
                f"| {dw / one['ours_estimate_phase']['median_s']:.2f}× |"
            )
            db = bat["dtai_open_end_distance_loop"]["median_s"]
            ob = bat["ours_estimate_phase"]["median_s"]
            lines.append(
                f"| DTW B=256, estimate_phase vs 256 dtaidistance C calls | {_ms(ob)} | {_ms(db)} "
                f"| {db / ob:.2f}× |"
            )
        rt = res["rollout"]["timing"]
        if "movement_primitives_open_loop" in rt:
            mp = rt["movement_primitives_open_loop"]["median_s"]
            for k in ("ours_DMP.rollout", "ours_precomputed_operator"):
                lines.append(
                    f"| 7-DoF × 500-step rollout, {k} vs movement_primitives open_loop "
                    f"| {_us(rt[k]['median_s'])} | {_ms(mp)} | {mp / rt[k]['median_s']:.0f}× |"
                )
        if "streaming" in res:
            lines += ["", "| streaming (Baxter size) | median | p10 … p90 |", "|---|---|---|"]
            for k in ("observe", "observe_predict_mean", "observe_predict_mean_std"):
                v = res["streaming"][k]
                lines.append(
                    f"| {k} | {_us(v['median_s'])} | {_us(v['p10_s'])} … {_us(v['p90_s'])} |"
                )
            lines += [
                "",
                "| frames streamed | state bytes | observe median | observe p90 | max RSS growth |",
                "|---|---|---|---|---|",
            ]
            for g in res["streaming"]["growth"]:
                p90 = _us(g["observe_p90_s"]) if "observe_p90_s" in g else "–"
                lines.append(
                    f"| {g['frames']} | {g['state_bytes']} | {_us(g['observe_median_s'])} "
                    f"| {p90} | {g['maxrss_kb_delta']} kB |"
                )
        lines += ["", "| batched B | config | mean only /s | mean + std /s |", "|---|---|---|---|"]
        for row in res["batched"]:
            lines.append(
                f"| {row['B']} | {row['config']} | {row['mean_only_per_s']:,.0f} "
                f"| {row['mean_std_per_s']:,.0f} |"
            )
        if "toy" in res:
            toy = res["toy"]
            lines += [
                "",
                f"Toy size (2 DoFs, T=500, M=20, S=30, 100 frames): default "
                f"{_ms(toy['end_to_end_default']['median_s'])}, fast mode "
                f"{_ms(toy['end_to_end_fast_refine0']['median_s'])}. Streaming vs batch prediction "
                f"after 100 frames, mean abs error over the test set: batch "
                f"{toy['streaming_vs_batch_mae_px_100_frames']['batch_default']:.2f} px, streaming "
                f"{toy['streaming_vs_batch_mae_px_100_frames']['streaming']:.2f} px.",
            ]
    if default.get("gpu"):
        g = default["gpu"]
        lines += ["", "## GPU", ""]
        if "error" in g:
            lines.append(f"GPU run failed: {g['error']}")
        else:
            lines += [f"{g['device']}", "", "| B | config | mean + std /s |", "|---|---|---|"]
            for row in g["batched"]:
                lines.append(f"| {row['B']} | {row['config']} | {row['mean_std_per_s']:,.0f} |")
    else:
        lines += ["", "No CUDA device: GPU figures not measured."]
    lines += [
        "",
        "## Scaling (1 thread, end to end incl. std band)",
        "",
        "See the PNG plots beside this file.",
        "",
        "## Correctness checks (fast path vs slow exact path)",
        "",
        "| worker | check | max abs diff | tol | ok |",
        "|---|---|---|---|---|",
    ]
    for w, c in checks:
        lines.append(
            f"| {w} | {c['check']} | {c['max_abs_diff']:.3g} | {c['tol']:g} "
            f"| {'yes' if c['ok'] else '**FAIL**'} |"
        )
    return "\n".join(lines) + "\n"


def plots(single, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    written = []
    labels = {
        "observed": "observed frames T'",
        "S": "demonstrations S",
        "M": "basis functions M",
        "dofs": "DoFs N (half observed)",
    }
    for key, rows in single.get("sweeps", {}).items():
        fig, ax = plt.subplots(figsize=(5.2, 3.6))
        x = [r[key] for r in rows]
        for col, lab in (
            ("end_to_end_default", "predict + std, default"),
            ("end_to_end_fast_refine0", "predict + std, phase_refine=0"),
            ("phase_dtw", "DTW phase only"),
        ):
            ax.plot(x, [r[col] * 1e3 for r in rows], marker="o", label=lab)
        ax.axhline(1.0, color="grey", ls=":", lw=1, label="1 ms target")
        ax.set_xlabel(labels[key])
        ax.set_ylabel("median time per prediction (ms)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks(x, [str(v) for v in x])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
        ax.set_title(f"Scaling in {labels[key]} (1 thread)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        written.append(_save(fig, out_dir / f"scaling_{key}.png", plt))
    fig, ax = plt.subplots(figsize=(5.2, 3.6))
    for res, ls in ((single, "-"), (single.get("_default"), "--")):
        if not res:
            continue
        for cfg in ("default", "fast_refine0"):
            rows = [r for r in res["batched"] if r["config"] == cfg]
            ax.plot(
                [r["B"] for r in rows],
                [r["mean_std_per_s"] for r in rows],
                ls=ls,
                marker="o",
                label=f"{cfg}, {res['threads']} thread(s)",
            )
    ax.axhline(20000, color="grey", ls=":", lw=1, label="20,000/s target")
    ax.set_xscale("log")
    ax.set_yscale("log")
    bs = [r["B"] for r in single["batched"] if r["config"] == "default"]
    ax.set_xticks(bs, [str(v) for v in bs])
    ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    ax.set_xlabel("batch size B")
    ax.set_ylabel("predictions (mean + std) per s")
    ax.set_title("Batched throughput, Baxter size (--: default threads)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    written.append(_save(fig, out_dir / "batched_throughput.png", plt))
    return written


def _save(fig, path: Path, plt) -> Path:
    import io

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=110)
    finally:
        plt.close(fig)
    _atomic_write(path, buf.getvalue())
    return path
