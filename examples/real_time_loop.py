"""The real-time loop: a 30 Hz partner stream, one prediction per frame.

    python examples/real_time_loop.py

A fitted EaIP is wrapped in a StreamingPredictor; each new frame of the partner's hand extends
the phase estimate and the posterior by that frame only (flat memory), and each prediction is
the whole trajectory with its band. The script replays a held-out toy demonstration as if it
came from a camera and prints the per-frame latency (median of the loop, one thread).
"""

from __future__ import annotations

import statistics
import time

import torch

import eaip_torch as ep
from eaip_torch.experiment import toy_experiment_data


def main(frames: int = 120) -> dict:
    # --8<-- [start:loop]
    torch.set_num_threads(1)  # steady latency at these sizes
    data = toy_experiment_data(observe="partial", n_train_per_object=6, n_test_per_object=1)
    model = ep.EnvironmentAdaptiveIP(observed_dofs=[0])
    model.fit(data.train.demos, data.train.env, lengths=data.train.lengths)

    stream = ep.StreamingPredictor(model, env=data.test.env[0])  # e*: this object's height
    camera = data.test.raw[0][:frames, [0]]  # the partner's X, one row per camera frame
    latency = []
    for frame in camera:  # in a robot: while the person is moving
        t0 = time.perf_counter()
        stream.observe(frame)  # one frame (n,), original units
        pred = stream.predict()  # pred.mean (T, N), pred.std, pred.phase
        latency.append(time.perf_counter() - t0)
        # robot.track(pred.mean[:, robot_dofs], phase=pred.phase)
    # --8<-- [end:loop]
    err = ep.dtw_distance(pred.mean, data.test.demos[0])
    print(
        f"{len(latency)} frames: observe + predict median {statistics.median(latency) * 1e3:.2f}"
        f" ms (max {max(latency) * 1e3:.2f} ms); after the last frame t* = "
        f"{float(pred.t_star):.0f}, DTW to the truth {float(err):.0f} px"
    )
    stream.reset()
    return {"median_ms": statistics.median(latency) * 1e3, "dtw": float(err)}


if __name__ == "__main__":
    main()
