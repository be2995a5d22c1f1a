"""Benchmark section of the streaming predictor (entry point: `run`)."""

from __future__ import annotations

import resource

from .peers import dense_posterior
from .problems import timed


def run(ctx: dict) -> None:
    """The streaming predictor: per-frame observe and predict, and state size and time per frame
    after 10 ... 10^4 frames (flat in the stream's length), with its correctness against dense
    eq 14 at the same placements."""
    import torch

    import eaip_torch as ep
    from eaip_torch.streaming import StreamingPredictor

    quick = ctx["quick"]
    reps = ctx["reps"]
    res = ctx["res"]
    checks = ctx["checks"]
    prob = ctx["prob"]
    model = ctx["model"]
    od = ctx["od"]
    env = ctx["env"]
    ref = ctx["ref"]
    phase_kw = ctx["phase_kw"]
    # --- streaming ---------------------------------------------------------------------------
    sp = StreamingPredictor(model, env=env)
    frames = torch.as_tensor(prob["test"][0, :, : prob["n_human"]])
    n_fr = frames.shape[0]
    k = [0]

    def step():
        sp.observe(frames[k[0] % n_fr])
        k[0] += 1

    def step_predict():
        step()
        return sp.predict()

    def step_predict_std():
        return step_predict().std

    strm = {}
    for name, fn in (
        ("observe", step),
        ("observe_predict_mean", step_predict),
        ("observe_predict_mean_std", step_predict_std),
    ):
        sp.reset()
        k[0] = 0
        strm[name] = timed(fn, reps * 3, warmup=5)

    # flat in the number of frames: state size and time per frame after N frames
    def state_bytes(spr):
        return int(
            sum(
                v.numel() * v.element_size()
                for v in vars(spr).values()
                if isinstance(v, torch.Tensor) and v is not spr.prior.ref_features
            )
        )

    sp.reset()
    k[0] = 0
    grow = []
    marks = (10, 100, 1000) if quick else (10, 100, 1000, 10000)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    done = 0
    for mark in marks:
        while done < mark:
            step()
            done += 1
        # 100 frames from each mark (30 gave one 394 us median at 10^4 frames under load: a
        # load spike, not growth; the p90 shows such spikes beside the median)
        t_obs = timed(step, 100, warmup=0)
        done += 100
        grow.append(
            {
                "frames": mark,
                "state_bytes": state_bytes(sp),
                "observe_median_s": t_obs["median_s"],
                "observe_p90_s": t_obs["p90_s"],
                "maxrss_kb_delta": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0,
            }
        )
    strm["growth"] = grow
    from .via import streaming as via_streaming  # via-points, the robot's state

    strm["via"] = via_streaming(model, prob, reps * 3)
    res["streaming"] = strm
    # streaming correctness: batch conditioning at the same placements, and the DTW phase
    sp.reset()
    placed = []
    for f in frames[:60]:
        sp.observe(f)
        placed.append(float(sp.last_placement))
    sz = (frames[:60] - model.loc[od]) / model.scale[od]
    pl = torch.tensor(placed, dtype=torch.float64)
    dense_s, _ = dense_posterior(torch, ep, model, sz, pl, env)
    sp_pred = sp.predict()
    sp_post = sp_pred.posterior  # original units: back to standardised ones
    theta_s = (sp_post.mean - model.prior.theta_shift) / model.prior.theta_scale
    checks.add(
        "streaming posterior mean vs dense eq 14 at the same placements",
        (theta_s - dense_s.mean).abs().max() / dense_s.mean.abs().max(),
        1e-9,
        "relative",
    )
    fac = sp_post.factor / model.prior.theta_scale[:, None]
    checks.add(
        "streaming posterior cov vs dense eq 14 at the same placements",
        (fac @ fac.T - dense_s.covariance).abs().max() / dense_s.covariance.abs().max(),
        1e-8,
        "relative",
    )
    checks.equal(
        "streaming t* (incremental DTW) == estimate_phase on all frames",
        int(sp.t_star),
        int(ep.estimate_phase(sz, ref, **phase_kw).t_star),
    )
