"""The benchmark worker: every measurement in one thread setting (one process each).

The sections, in the order they run (each a function of one shared ``ctx`` dict; the Baxter
headline adds the problem, its models and observation to it):

* `headline` -- the Baxter-size stages and end to end;
* `eaip_torch.bench.input_checks` -- what the checks of the inputs cost (single-threaded
  worker only);
* `eaip_torch.bench.versus` -- the peers: literal eqs 11-14, dtaidistance, movement_primitives;
* `run` -- the streaming predictor;
* `toy_size` -- the paper's toy size;
* `eaip_torch.bench.batched` -- batched throughput, and on a GPU when there is one;
* `run` -- sweeps over T', S, M and the DoFs.
"""

from __future__ import annotations

import json
import resource
import time
from pathlib import Path

from . import batched, headline, input_checks, streaming, sweeps, versus
from .problems import Checks, fit_model, synthetic_problem
from .reports import _atomic_write


def worker(mode: str, quick: bool, out_path: Path) -> None:
    """Every section in thread setting ``mode`` ("single": one thread; "default"), written to
    ``out_path`` as JSON (with every correctness check's row)."""
    import torch

    if mode == "single":
        torch.set_num_threads(1)
    threads = torch.get_num_threads()
    print(f"[{mode}] torch {torch.__version__}, {threads} thread(s), quick={quick}", flush=True)
    res = {"mode": mode, "threads": threads, "peers": {}, "checks": []}
    ctx = {
        "mode": mode,
        "quick": quick,
        "reps": (15 if mode == "single" else 5) if quick else 100,
        "res": res,
        "checks": Checks(),
        # the default-thread quick run skips the forcing-space peer, streaming and the toy
        "full": mode == "single" or not quick,
        **_peers(res),
    }
    sections = [
        ("Baxter-size headline", headline.headline),
        ("input checks' share", input_checks.run if mode == "single" else None),
        ("peer (a): literal numpy eqs 11-14", versus.literal),
        ("peer (b): DTW vs dtaidistance", versus.dtw),
        ("peer (c): DMP rollout vs movement_primitives", versus.rollout),
        ("streaming", streaming.run if ctx["full"] else None),
        ("toy size", headline.toy_size if ctx["full"] else None),
        ("batched throughput", batched.throughput),
        ("GPU", batched.gpu),
        ("scaling sweeps (single-threaded worker only)", sweeps.run if mode == "single" else None),
    ]
    for name, section in sections:
        if section is None:
            continue
        t0 = time.perf_counter()
        section(ctx)
        print(f"[{mode}] {name}: {time.perf_counter() - t0:.1f} s", flush=True)
    res["checks"] = ctx["checks"].rows
    _atomic_write(out_path, json.dumps(res, indent=1))


def _peers(res: dict) -> dict:
    """The third-party peers that import (each recorded in res["peers"], a missing one with
    why), and dtaidistance's dtw_ndim (None without it)."""
    peers = {}
    for name in ("dtaidistance", "movement_primitives", "pytransform3d"):
        try:
            peers[name] = __import__(name)
            res["peers"][name] = getattr(peers[name], "__version__", "installed")
        except Exception as err:  # any import failure: report it, measure the rest
            res["peers"][name] = f"missing ({type(err).__name__}: {err})"
    dtw_ndim = None
    if "dtaidistance" in peers:
        from dtaidistance import dtw_ndim

        if not dtw_ndim.dtw.try_import_c(verbose=False):
            res["peers"]["dtaidistance"] += " (C library missing: pure Python)"
    return {"peers": peers, "dtw_ndim": dtw_ndim}


def rss_probe(out_path: Path, quick: bool) -> None:
    """Peak RSS of the Baxter-size benchmark alone: fit, 200 predictions, a 1000-frame stream
    (50 and 300 with ``quick``)."""
    import torch

    import eaip_torch as ep
    from eaip_torch.streaming import StreamingPredictor

    torch.set_num_threads(1)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    prob = synthetic_problem()
    model = fit_model(prob, torch, ep)
    obs = torch.as_tensor(prob["test"][0, :50, : prob["n_human"]])
    env = torch.as_tensor(prob["test_env"][0])
    for _ in range(50 if quick else 200):
        _ = model.predict(obs, env).std
    sp = StreamingPredictor(model, env=env)
    frames = torch.as_tensor(prob["test"][0, :, : prob["n_human"]])
    for i in range(300 if quick else 1000):
        _ = sp.observe(frames[i % frames.shape[0]]).predict().std
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    doc = {"after_imports_kb": base, "peak_kb": peak, "predictions": 50 if quick else 200}
    doc["frames"] = 300 if quick else 1000
    _atomic_write(out_path, json.dumps(doc))
