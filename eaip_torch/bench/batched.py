"""Benchmark sections of batched prediction: throughput on the CPU, and on a GPU if any."""

from __future__ import annotations

from .problems import fit_model, timed


def throughput(ctx: dict) -> None:
    """Batched throughput for B = 1 ... 4096 (default and fast mode, warm and from emptied tables),
    batched against one at a time and kept against formed per call."""
    import torch

    mode = ctx["mode"]
    quick = ctx["quick"]
    reps = ctx["reps"]
    res = ctx["res"]
    checks = ctx["checks"]
    model = ctx["model"]
    fast = ctx["fast"]
    cold = ctx["cold"]
    mixed_obs = ctx["mixed_obs"]
    mixed_env = ctx["mixed_env"]
    bs = (1, 16, 256, 1024) if quick else (1, 4, 16, 64, 256, 1024, 4096)
    if quick and mode != "single":
        bs = bs[:2]
    # the 48 movements at six speeds (t* spread as a real batch's would be), with noise
    pool, penv = mixed_obs, mixed_env
    gen = torch.Generator().manual_seed(0)

    def batch(b, device="cpu"):
        rep = -(-b // pool.shape[0])
        o = pool.repeat(rep, 1, 1)[:b]
        o = o + 0.01 * torch.randn(o.shape, dtype=torch.float64, generator=gen)
        return o.to(device), penv.repeat(rep, 1)[:b].to(device)

    thr = []
    for b in bs:
        ob, eb = batch(b)
        r_b = max(5, min(reps, int(2000 / b) + 2))  # at least 5: one slow call is no median
        warm = 0 if ((quick or mode != "single") and b >= 1024) else 1
        for name, mdl in (("default", model), ("fast_refine0", fast)):
            t_mean = timed(lambda mdl=mdl, ob=ob, eb=eb: mdl.predict(ob, eb), r_b, warmup=warm)
            pr = mdl.predict(ob, eb)
            t_std = timed(lambda pr=pr: pr.std, r_b, warmup=warm)
            both = t_mean["median_s"] + t_std["median_s"]
            cold_row = {}
            if name == "default" and b in (1, 1024):
                # every call from emptied tables (model.clear_cache), on its own model
                t_cold = timed(
                    lambda ob=ob, eb=eb: (cold.clear_cache(), cold.predict(ob, eb).std),
                    max(2, r_b // 2),
                    warmup=0,
                )
                cold_row = {
                    "mean_std_cold_tables_per_s": b / t_cold["median_s"],
                    "distinct_t_star": int(torch.unique(pr.t_star).numel()),
                }
            thr.append(
                {
                    **cold_row,
                    "B": b,
                    "config": name,
                    "mean_only_per_s": b / t_mean["median_s"],
                    "mean_std_per_s": b / both,
                    "mean_only_median_s": t_mean["median_s"],
                    "std_median_s": t_std["median_s"],
                    "reps": r_b,
                }
            )
        print(f"[{mode}] batched B={b} done", flush=True)
    # batched == one at a time
    ob, eb = batch(16)
    pb = model.predict(ob, eb)
    one = torch.stack([model.predict(ob[i], eb[i]).mean for i in range(16)])
    checks.add("batched predict vs one at a time (B=16)", (pb.mean - one).abs().max(), 1e-9)
    # the kept tables (factors, maps, std bands per (T', t*)) against forming every block
    # from the rows in the same call
    ob, eb = batch(64)
    kept = model.predict(ob, eb)
    model.keep_tables = False
    try:
        formed = model.predict(ob, eb)
    finally:
        model.keep_tables = True
    checks.equal(
        "t* with kept tables == t* formed per call (B=64, all equal)",
        bool(torch.equal(kept.t_star, formed.t_star)),
        True,
    )
    checks.add(
        "mean and std with kept tables vs formed per call (B=64)",
        max((kept.mean - formed.mean).abs().max(), (kept.std - formed.std).abs().max()),
        1e-9,
    )
    res["batched"] = thr
    ctx.update(
        bs=bs,
        batch=batch,
    )


def gpu(ctx: dict) -> None:
    """The batched paths on a GPU (default-thread worker, when there is one), checked against the
    CPU."""
    import torch

    import eaip_torch as ep

    mode = ctx["mode"]
    reps = ctx["reps"]
    res = ctx["res"]
    checks = ctx["checks"]
    prob = ctx["prob"]
    model = ctx["model"]
    bs = ctx["bs"]
    batch = ctx["batch"]
    res["gpu"] = None
    if torch.cuda.is_available() and mode == "default":
        try:
            dev = torch.device("cuda")
            g_model = fit_model(prob, torch, ep).to(dev)
            g_fast = fit_model(prob, torch, ep, phase_refine=0.0).to(dev)
            gthr = []
            for b in bs:
                ob, eb = batch(b, dev)
                for name, mdl in (("default", g_model), ("fast_refine0", g_fast)):
                    tt = timed(
                        lambda mdl=mdl, ob=ob, eb=eb: mdl.predict(ob, eb).std,
                        max(3, reps // 5),
                        warmup=2,
                        sync=torch.cuda.synchronize,
                    )
                    gthr.append(
                        {"B": b, "config": name, "mean_std_per_s": b / tt["median_s"], **tt}
                    )
            ob, eb = batch(64)
            diff = g_model.predict(ob.to(dev), eb.to(dev)).mean.cpu() - model.predict(ob, eb).mean
            checks.add("GPU batched predict vs CPU (B=64)", diff.abs().max(), 1e-8)
            res["gpu"] = {"device": torch.cuda.get_device_name(0), "batched": gthr}
        except Exception as err:  # report, do not crash the CPU figures
            res["gpu"] = {"error": f"{type(err).__name__}: {err}"}
            checks.equal("GPU batched paths run", "error", "ok", note=res["gpu"]["error"])
