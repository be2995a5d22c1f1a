"""Streaming with via-points and the robot's own state, timed at Baxter size.

``python -m eaip_torch.bench.via [--quick]`` prints the figures (one intra-op thread, as a
controller runs); the full benchmark (``python -m eaip_torch.bench``) calls `streaming`
from its streaming section and records the same dict under ``streaming.via``.

What is timed, per new frame, round-robin with a rotating start (``interleaved(...,
rotate=True)``) so that load drift on a shared machine hits every variant alike (each variant is
its own stream fed the same frames):

* ``observe`` -- the partner's frame only (the existing target: <= 0.3 ms);
* ``observe_robot`` -- the frame and the robot's measured joint state (its executed prefix);
* ``observe_predict_mean`` / ``..._std`` -- then ``predict()`` (and its band): without
  via-points, with two standing via-points on the robot (a mid-point and the goal), and with
  the via-points and the robot's state together;
* ``via_change`` -- a via-point added and another removed between two frames, then the next
  frame's ``observe`` + ``predict`` (which forms the changed via-points' information).
"""

from __future__ import annotations

from .problems import interleaved, run_section

GOAL = 3e-4  # s: the per-frame target of the streaming update


def streaming(model, prob, reps: int) -> dict:
    """Per-frame medians (s) of the streaming variants above, for a fitted Baxter-size
    ``model`` of ``prob`` (`synthetic_problem`)."""
    import torch

    from eaip_torch.streaming import StreamingPredictor

    n_h = prob["n_human"]
    test = torch.as_tensor(prob["test"][0])
    env = torch.as_tensor(prob["test_env"][0])
    frames, robot = test[:, :n_h], test[:, n_h:]
    n_fr = frames.shape[0]
    robot_dofs = list(range(n_h, test.shape[1]))
    mid, goal = test[n_fr // 2, n_h:], test[-1, n_h:]

    def stream(vias: bool):
        sp = StreamingPredictor(model, env=env)
        if vias:
            sp.add_via(model.length // 2, mid, dofs=robot_dofs)
            sp.add_via(-1, goal, dofs=robot_dofs)
        return sp

    variants = {
        "observe": (stream(False), False, None),
        "observe_robot": (stream(False), True, None),
        "observe_predict_mean": (stream(False), False, "mean"),
        "observe_predict_mean_vias": (stream(True), False, "mean"),
        "observe_robot_predict_mean_vias": (stream(True), True, "mean"),
        "observe_predict_mean_std": (stream(False), False, "std"),
        "observe_robot_predict_mean_std_vias": (stream(True), True, "std"),
    }
    counters = {k: [0] for k in variants}

    def make(name):
        sp, with_robot, out = variants[name]
        k = counters[name]

        def step():
            i = k[0] % n_fr
            if i == 0:
                sp.reset()  # a new movement each pass over the frames
            sp.observe(frames[i], robot=robot[i] if with_robot else None)
            k[0] += 1
            if out == "mean":
                return sp.predict().mean
            if out == "std":
                return sp.predict().std
            return None

        return step

    change_sp = stream(True)
    handle = [None]
    kc = [0]

    def via_change():
        i = kc[0] % n_fr
        if i == 0:
            change_sp.reset()
        if handle[0] is not None:
            change_sp.remove_via(handle[0])
        step = 1 + (kc[0] * 7) % (model.length - 2)
        if step == model.length // 2:  # not on a standing via-point: another value there
            step += 1  # would contradict it (refused); 1 ... T - 2 avoids the goal's step
        handle[0] = change_sp.add_via(step, robot[i], dofs=robot_dofs)
        change_sp.observe(frames[i], robot=robot[i])
        kc[0] += 1
        return change_sp.predict().mean

    fns = {name: make(name) for name in variants}
    fns["via_change_observe_robot_predict_mean"] = via_change
    return interleaved(fns, reps, warmup=10, rotate=True)


def target_rows(single: dict) -> list[tuple]:
    """Rows (target, wanted, measured, met) of the benchmark's target table, from the
    single-thread worker's ``streaming.via`` (none if it was not run)."""
    via = single.get("streaming", {}).get("via")
    if not via:
        return []
    upd = via["observe_robot"]["median_s"]
    full = via["observe_robot_predict_mean_std_vias"]["median_s"]
    return [
        (
            "— streaming update with the robot's measured state (observe), 1 thread",
            "≤ 0.3 ms",
            f"{upd * 1e3:.3f} ms",
            upd <= GOAL,
        ),
        (
            "— observe (robot state) + predict (mean + std) with 2 standing via-points",
            "(info)",
            f"{full * 1e3:.3f} ms",
            None,
        ),
    ]


def print_figures(res: dict) -> None:
    base = res["observe"]["median_s"]
    print("| streaming per new frame, Baxter size, 1 thread | median | p10 … p90 | vs observe |")
    print("|---|---|---|---|")
    for name, v in res.items():
        print(
            f"| {name} | {v['median_s'] * 1e3:.3f} ms | {v['p10_s'] * 1e3:.3f} … "
            f"{v['p90_s'] * 1e3:.3f} ms | {v['median_s'] / base:.2f}× |"
        )
    upd = res["observe_robot"]["median_s"]
    print(
        f"update with the robot's state (observe_robot): {upd * 1e3:.3f} ms "
        f"(target <= {GOAL * 1e3:.1f} ms: {'met' if upd <= GOAL else 'NOT met'})"
    )


def main(argv=None) -> int:
    return run_section(__doc__, streaming, print_figures, (100, 1000), argv)


if __name__ == "__main__":
    raise SystemExit(main())
