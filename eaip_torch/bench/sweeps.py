"""Benchmark section of the in-worker sweeps (the observed length, S, M, the DoFs)."""

from __future__ import annotations

from .problems import fit_model, interleaved, synthetic_problem


def run(ctx: dict) -> None:
    """In-worker sweeps over the observed length, S, M and the DoFs (one-thread worker only)."""
    import torch

    import eaip_torch as ep

    mode = ctx["mode"]
    quick = ctx["quick"]
    res = ctx["res"]
    phase_kw = ctx["phase_kw"]
    if mode == "single":
        sweeps = {}
        sw_reps = 5 if quick else 40
        grid = {
            "observed": (25, 100, 400) if quick else (25, 50, 100, 200, 300, 400),
            "S": (5, 30, 200) if quick else (5, 10, 15, 30, 60, 100, 200),
            "M": (10, 20, 50) if quick else (10, 15, 20, 30, 40, 50),
            "dofs": (2, 13, 40) if quick else (2, 4, 8, 13, 20, 30, 40),
        }
        for key, values in grid.items():
            rows = []
            for v in values:
                kw = {}
                if key == "S":
                    kw["s"] = v
                if key == "dofs":
                    kw["n_human"] = max(1, v // 2)
                    kw["n_robot"] = v - max(1, v // 2)
                pr = synthetic_problem(**kw)
                mb = 20 if key != "M" else v
                md = fit_model(pr, torch, ep, n_basis=mb)
                mf = fit_model(pr, torch, ep, n_basis=mb, phase_refine=0.0)
                n_obs = v if key == "observed" else 50
                ob = torch.as_tensor(pr["test"][0, :n_obs, : pr["n_human"]])
                eb = torch.as_tensor(pr["test_env"][0])
                zq = ((ob - md.loc[: pr["n_human"]]) / md.scale[: pr["n_human"]])[None]
                refq = md.reference[:, : pr["n_human"]]
                kwq = dict(phase_kw, rate=float(md.rate))
                tt = interleaved(
                    {
                        "end_to_end_default": lambda md=md, ob=ob, eb=eb: md.predict(ob, eb).std,
                        "end_to_end_fast_refine0": lambda mf=mf, ob=ob, eb=eb: (
                            mf.predict(ob, eb).std
                        ),
                        "phase_dtw": lambda zq=zq, refq=refq, kwq=kwq: ep.estimate_phase(
                            zq, refq, **kwq
                        ),
                    },
                    sw_reps,
                    warmup=2,
                )
                rows.append({key: v, **{k2: t2["median_s"] for k2, t2 in tt.items()}})
            sweeps[key] = rows
            print(f"[{mode}] sweep {key} done", flush=True)
        res["sweeps"] = sweeps
