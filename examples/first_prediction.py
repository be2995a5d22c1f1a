"""A first prediction: fit an EaIP to the paper's toy study and predict from 100 frames.

    python examples/first_prediction.py

The toy study of Section IV: a partner's hand (X) and a robot's (Y) cover objects of three
heights. The EaIP sees the partner's X for the first 100 camera frames and the object's
height e*, and predicts both DoFs over the whole task with a band. This is the README's "A
first prediction", run as a script (CI runs it).
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import torch

import eaip_torch as ep
from eaip_torch.experiment import toy_experiment_data


def main() -> dict:
    # --8<-- [start:main]
    data = toy_experiment_data(observe="partial")  # X observed, Y predicted
    model = ep.EnvironmentAdaptiveIP(observed_dofs=[0])  # DoF 0 (X) is the partner's
    model.fit(data.train.demos, data.train.env, lengths=data.train.lengths)  # (S, T, N), (S, k)

    obs, true_t = data.test.observe(100, [0])  # first 100 camera frames, (B, 100, 1)
    pred = model.predict(obs, env=data.test.env)  # e* = object heights, (B, 1)
    dtw = ep.dtw_distance(pred.mean, data.test.demos)  # the paper's accuracy metric, px
    ip = ep.InteractionPrimitive(observed_dofs=[0]).fit(data.train.demos)
    dtw_ip = ep.dtw_distance(ip.predict(obs).mean, data.test.demos)

    path = Path(tempfile.mkdtemp()) / "eaip.pt"
    model.save(path)  # state_dict + config, written atomically
    again = ep.EnvironmentAdaptiveIP.load(path)  # torch.load(weights_only=True)
    same = torch.equal(again.predict(obs, env=data.test.env).mean, pred.mean)
    print(
        f"{obs.shape[0]} test demos, 100 frames of X observed: mean shape "
        f"{tuple(pred.mean.shape)}, std {tuple(pred.std.shape)}; phase error "
        f"{(pred.t_star - true_t).abs().mean():.1f} of {pred.mean.shape[1]} steps; "
        f"DTW {dtw.mean():.0f} px (EaIP) vs {dtw_ip.mean():.0f} px (IP without e*); "
        f"save/load identical: {same}"
    )
    # --8<-- [end:main]
    return {"dtw_eaip": float(dtw.mean()), "dtw_ip": float(dtw_ip.mean()), "same": same}


if __name__ == "__main__":
    main()
