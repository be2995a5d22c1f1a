"""Real-time benchmark of eaip_torch against literal and third-party peers.

    python -m eaip_torch.bench            # full run (several minutes on a 2-core CPU)
    python -m eaip_torch.bench --quick    # every section, small sweeps: under a minute
    python scripts/bench.py [--quick]     # the same

Writes outputs/bench/bench.json, outputs/bench/bench.md and the scaling plots
outputs/bench/*.png (each written atomically), and prints where they are.

What is measured (medians of repeated runs, wall clock):

* Problem sizes. Toy: 2 DoFs, T=500, M=20, S=30 (the paper's Section IV data). Baxter-size: 6
  human + 7 robot DoFs, M=20, S=15, T=300, 50 observed frames, on synthetic smooth demos whose
  environment value shapes the movement. Sweeps over the observed length, S, M and the DoFs.
* Stages and end to end: DTW phase (eq 5), its likelihood refinement (``phase_refine``, the
  default), the posterior (eqs 9-14, 17-19), the full-horizon rollout mean + std band, and
  ``model.predict(observed, env).std`` end to end. The default configuration is what a user
  gets; ``phase_refine=0`` is reported as a labelled fast mode. Predictions keep what depends
  on (T', t*) alone between calls (``model.clear_cache``): the headline is the steady state
  of a controller (tables warm), reported beside partners at six speeds cycled (t* changing
  every call) and a cold start (tables emptied before every call).
* Streaming ([`StreamingPredictor`][eaip_torch.streaming.StreamingPredictor]): per-frame update and
  predict, state size and time per frame after 10 ... 10^4 frames.
* Batched throughput for B = 1 ... 4096 observations; on a GPU as well when there is one.
* Peers, in the same run, every figure a ratio against them: (a) a literal numpy
  implementation of eqs 11-14 that inverts A explicitly (written below), and a literal
  pipeline built on it; (b) dtaidistance's C DTW on the same feature sequences; (c)
  movement_primitives' DMP rollout (7 DoFs x 500 steps). A peer that cannot be imported is
  reported as missing.
* Input checks (`eaip_torch.bench.input_checks`): what a prediction and a conditioning
  spend on checking what they are given (fitted buffers against in-place edits, the inputs'
  ranges, copies), as a share of the call.
* Correctness alongside speed: each fast path against a slow exact one (max abs diff). A
  failed check makes the exit status non-zero.

Single-threaded figures come from a worker process started with one thread everywhere
(torch, OpenMP and the BLAS of numpy); default-thread figures from a worker with the
machine's defaults. A third process measures the peak RSS of the Baxter-size benchmark alone.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .problems import THREAD_VARS
from .reports import _atomic_write, markdown, plots, targets_table
from .worker import rss_probe, worker


def _run_child(args: list[str], env: dict) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "eaip_torch.bench", *args], env=env, cwd=Path.cwd()
    )
    if proc.returncode != 0:
        raise SystemExit(f"benchmark worker {args} failed with exit status {proc.returncode}")


def _scaling(out: Path, quick: bool) -> tuple[list, list[Path]]:
    """The scaling section: each point in a one-thread process; scaling.{json,md} and the
    log-log plots, written atomically."""
    from . import scaling

    res = scaling.run(out, quick)
    tg = scaling.targets(res)
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "grid": res,
        "targets": [dict(zip(("target", "wanted", "measured", "met"), t)) for t in tg],
    }
    _atomic_write(out / "scaling.json", json.dumps(doc, indent=1))
    _atomic_write(out / "scaling.md", scaling.markdown(res, tg))
    return tg, [out / "scaling.json", out / "scaling.md", *scaling.plots(res, out)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="small sweeps, few repetitions (<1 min)")
    ap.add_argument("--out", type=Path, default=Path("outputs") / "bench")
    ap.add_argument(
        "--no-scaling", action="store_true", help="skip the scaling section (S, T, N grid)"
    )
    ap.add_argument("--scaling-only", action="store_true", help="run only the scaling section")
    ap.add_argument(
        "--worker", choices=("single", "default", "rss", "scale"), help=argparse.SUPPRESS
    )
    ap.add_argument("--worker-out", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--point", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker == "rss":
        rss_probe(args.worker_out, args.quick)
        return 0
    if args.worker == "scale":
        from .scaling import point_main

        point_main(args.point, args.worker_out, args.quick)
        return 0
    if args.worker:
        worker(args.worker, args.quick, args.worker_out)
        return 0
    if args.scaling_only:
        t0 = time.perf_counter()
        tg, files = _scaling(args.out, args.quick)
        _print_targets(tg)
        print("\nwrote " + "\n      ".join(str(f) for f in files))
        print(f"total {time.perf_counter() - t0:.0f} s")
        return 0
    t0 = time.perf_counter()
    out = args.out
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        q = ["--quick"] if args.quick else []
        one = {**os.environ, **dict.fromkeys(THREAD_VARS, "1")}
        _run_child(["--worker", "single", "--worker-out", str(tmp / "single.json"), *q], one)
        _run_child(
            ["--worker", "default", "--worker-out", str(tmp / "default.json"), *q], dict(os.environ)
        )
        _run_child(["--worker", "rss", "--worker-out", str(tmp / "rss.json"), *q], one)
        single = json.loads((tmp / "single.json").read_text())
        default = json.loads((tmp / "default.json").read_text())
        rss = json.loads((tmp / "rss.json").read_text())
    import torch

    meta = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"{platform.system()} {platform.release()}",
        "torch": torch.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "quick": args.quick,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "load_average": os.getloadavg(),
    }
    checks = [("1 thread", c) for c in single["checks"]] + [
        (f"{default['threads']} threads", c) for c in default["checks"]
    ]
    targets = targets_table(single, default, rss)
    doc = {
        "meta": meta,
        "targets": [{"target": a, "wanted": b, "measured": c, "met": d} for a, b, c, d in targets],
        "single_thread": single,
        "default_threads": default,
        "rss": rss,
    }
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(out / "bench.json", json.dumps(doc, indent=1))
    _atomic_write(out / "bench.md", markdown(meta, single, default, rss, targets, checks))
    pngs = plots({**single, "_default": default}, out)
    if not args.no_scaling:
        tg, files = _scaling(out, args.quick)
        targets = [*targets, *tg]
        pngs += files
    failed = [f"{w}: {c['check']}" for w, c in checks if not c["ok"]]
    _print_targets(targets)
    print(f"\nwrote {out / 'bench.json'}\n      {out / 'bench.md'}")
    for p_ in pngs:
        print(f"      {p_}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    if failed:
        print("\nFAILED correctness checks (fast but wrong):\n  " + "\n  ".join(failed))
        return 1
    return 0


def _print_targets(targets) -> None:
    print(
        "\n"
        + "\n".join(
            f"  {'met ' if d else ('    ' if d is None else 'NOT ')} {a}: {c}"
            for a, b, c, d in targets
        )
    )
