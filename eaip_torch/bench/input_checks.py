"""What the checks of a call's inputs cost at Baxter size, as a share of the call (entry point:
`run`; ``python -m eaip_torch.bench.input_checks [--quick]`` prints the figures alone).

The checks timed are those a call makes on what it is given, beyond its maths:

* ``predict(observed, env)`` -- the fitted buffers against in-place edits (their versions'
  sum), the observation's range per DoF (one pass, which also stands in for the finiteness
  test every version made) and e*'s range;
* ``predict(observed, env, start=...)`` -- the same, and the start's finiteness, range and the
  prediction's own copy of it;
* ``Prediction.condition`` on two via-points of the robot's DoFs -- their values' range, their
  agreement at one step and their noise against its floor (``gripper_via_points`` checks its
  targets' range once and conditions at least once: its share is below this one).

Each group of checks is called alone on the same inputs, round-robin with the call it belongs
to (`interleaved`, one thread), and reported as its median over the call's median.
"""

from __future__ import annotations

import warnings

from .problems import interleaved, run_section

GOAL = 0.05  # the checks' share of a Baxter-size prediction


def measure(model, prob, reps: int) -> dict:
    """Medians (s) of the calls and of their checks alone, and the checks' shares, for a fitted
    model of ``prob`` (`synthetic_problem`)."""
    import torch

    from eaip_torch._checks import as_tensor, warn_env_range
    from eaip_torch.conditioning import _check_contradictions, check_via_noise
    from eaip_torch.primitives import _checked_start

    n_h = prob["n_human"]
    obs = torch.as_tensor(prob["test"][0, :50, :n_h])
    env = torch.as_tensor(prob["test_env"][0])
    test = torch.as_tensor(prob["test"][0])
    start = test[0].clone()
    robot_dofs = list(range(n_h, test.shape[1]))
    steps = [model.length // 2, model.length - 1]
    values = torch.stack([test[test.shape[0] // 2, n_h:], test[-1, n_h:]])
    pred = model.predict(obs, env)
    prior = model.prior
    rng, od = prior.input_range, prior.observed_dofs
    t_via = torch.as_tensor(steps)
    scale = prior.scale[robot_dofs]

    def predict_checks():
        # what predict checks before and after its maths (see the module's docstring)
        model._stamp_holds(model._stamp)
        rng.passes(obs, od)
        warn_env_range(model, as_tensor(env, "env"))

    def start_checks():
        predict_checks()
        _checked_start(start, prior, 1, obs.dtype)  # what predict runs on a start

    def via_checks():
        nv = check_via_noise(prior, t_via, robot_dofs, 1e-6)
        v = values[None]
        rng.check("values", v, tuple(robot_dofs))
        _check_contradictions(t_via, robot_dofs, v, scale, nv)

    fns = {
        "predict": lambda: model.predict(obs, env).std,
        "predict_checks": predict_checks,
        "predict_start": lambda: model.predict(obs, env, start=start).std,
        "predict_start_checks": start_checks,
        "condition_2_vias": lambda: pred.condition(steps, values, dofs=robot_dofs).mean,
        "condition_2_vias_checks": via_checks,
    }
    with warnings.catch_warnings():
        # the test movement's own joints, exact: far from what the prediction allows, which
        # condition warns of once (the subject here is what its checks cost)
        warnings.filterwarnings("ignore", r"values: the \d+ via-point", UserWarning)
        res = interleaved(fns, reps, warmup=10, rotate=True)
    for call in ("predict", "predict_start", "condition_2_vias"):
        res[f"{call}_share"] = res[f"{call}_checks"]["median_s"] / res[call]["median_s"]
    return res


def run(ctx: dict) -> None:
    """The benchmark section: `measure` on the headline's Baxter-size model (the single-thread
    worker), recorded under ``input_checks``."""
    res = measure(ctx["model"], ctx["prob"], ctx["reps"] * 3)
    ctx["res"]["input_checks"] = res
    print(
        f"[{ctx['mode']}] input checks: {res['predict_share']:.1%} of a prediction, "
        f"{res['predict_start_share']:.1%} with a start, {res['condition_2_vias_share']:.1%} "
        "of a conditioning on 2 via-points",
        flush=True,
    )


def target_rows(single: dict) -> list[tuple]:
    """Rows (target, wanted, measured, met) of the benchmark's target table, from the
    single-thread worker's ``input_checks`` (none if it was not run)."""
    res = single.get("input_checks")
    if not res:
        return []
    share, with_start = res["predict_share"], res["predict_start_share"]
    return [
        (
            "input checks (buffer edits, observed and e* ranges) as a share of the Baxter "
            "prediction, 1 thread",
            f"≤ {GOAL:.0%}",
            f"{share:.1%}",
            share <= GOAL,
        ),
        (
            "— same, with a start given (its range and the prediction's copy of it)",
            f"(≤ {GOAL:.0%})",
            f"{with_start:.1%}",
            with_start <= GOAL,
        ),
        (
            "— via-point checks (range, agreement, noise floor) as a share of a conditioning on "
            "2 via-points",
            "(info)",
            f"{res['condition_2_vias_share']:.1%}",
            None,
        ),
    ]


def print_figures(res: dict) -> None:
    print("| Baxter size, 1 thread | call | its checks alone | share |")
    print("|---|---|---|---|")
    for call in ("predict", "predict_start", "condition_2_vias"):
        c, k = res[call]["median_s"], res[f"{call}_checks"]["median_s"]
        print(f"| {call} | {c * 1e3:.3f} ms | {k * 1e6:.1f} µs | {res[f'{call}_share']:.2%} |")
    for target, wanted, got, met in target_rows({"input_checks": res}):
        state = "" if met is None else (": met" if met else ": NOT met")
        print(f"{target}: {got} (target {wanted}){state}")


def main(argv=None) -> int:
    return run_section(__doc__, measure, print_figures, (200, 2000), argv)


if __name__ == "__main__":
    raise SystemExit(main())
