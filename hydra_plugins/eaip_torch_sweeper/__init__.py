"""eaip-train's sweeper (``hydra/sweeper=checked``, the default of eaip_torch's config).

Hydra's basic sweeper, with two differences that make a sweep say what went wrong:

* Every job's config is composed before any job runs. A job that cannot be composed (an unknown
  group option, ``data=toy,nonexistent``; a key that one option lacks,
  ``model=ip,eaip model.env_noise_var=0.01``) is reported on its own, with its error in
  ``error.txt`` of its own job folder, and the other jobs still run. Hydra's basic sweeper stops
  the whole sweep at the first such job, before any job runs.
* A job that failed (an exception, or the NaN that ``eaip-train`` returns for a job whose error it
  recorded in ``error.txt``) is counted. At the end the sweeper prints the failed jobs, and
  ``eaip-train`` exits with status 1 when there are any (:func:`last_failures`).

Jobs keep the numbers the basic sweeper gives them, and any launcher (``hydra/launcher=parallel``,
``slurm``, ``submitit_local``) runs them. This module imports Hydra only: Hydra imports every
plugin module when any Hydra application starts.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.core.utils import JobReturn, JobStatus
from omegaconf import OmegaConf, open_dict

__all__ = ["CheckedSweeper", "last_failures"]

_LAST: list[dict[str, Any]] | None = None


def last_failures() -> list[dict[str, Any]] | None:
    """The failed jobs of the last sweep this process ran, each ``{"num", "overrides",
    "error"}``; None when it ran no sweep."""
    return None if _LAST is None else list(_LAST)


class CheckedSweeper(BasicSweeper):
    """Hydra's basic sweeper that composes every job first and counts failed jobs (see the
    module doc). Its settings are the basic sweeper's: ``max_batch_size`` and ``params``."""

    def sweep(self, arguments: list[str]) -> Any:
        global _LAST
        assert self.config is not None and self.launcher is not None
        loader = self.hydra_context.config_loader
        parser = OverridesParser.create(config_loader=loader)
        params = [f"{k}={v}" for k, v in (self.params or {}).items()]
        parsed = parser.parse_overrides([*params, *arguments])
        swept = {o.key_or_group for o in parsed if o.is_sweep_override()}
        batches = self.split_arguments(parsed, self.max_batch_size)

        sweep_dir = Path(str(self.config.hydra.sweep.dir))
        sweep_dir.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(self.config, sweep_dir / "multirun.yaml")

        jobs = [list(job) for batch in batches for job in batch]
        failed: list[dict[str, Any]] = []
        good = []
        for num, job in enumerate(jobs):
            try:
                loader.load_sweep_config(master_config=self.config, sweep_overrides=job)
            except Exception as err:  # a composition error: this job's own, the others go on
                message = _one_line(err)
                failed.append(_record_uncomposable(self.config, parser, num, job, message))
            else:
                good.append(num)
        _LAST = failed  # a later crash of the sweep itself still leaves these known

        returns: list[list[JobReturn]] = []
        start, composable = 0, set(good)
        for batch in batches:
            nums = [n for n in range(start, start + len(batch)) if n in composable]
            start += len(batch)
            results: list[JobReturn] = []
            # contiguous runs of composable jobs, so that every job keeps its number
            for run in _runs(nums):
                results += list(self.launcher.launch([jobs[n] for n in run], run[0]))
            for num, ret in zip(nums, results):
                error = _job_error(ret)
                if error is not None:
                    failed.append({"num": num, "overrides": jobs[num], "error": error})
            returns.append(results)
        failed.sort(key=lambda f: f["num"])
        _LAST = failed
        if failed:
            _print_failures(failed, len(jobs), swept, sweep_dir)
        return returns


def _runs(nums: list[int]) -> list[list[int]]:
    runs: list[list[int]] = []
    for n in nums:
        if runs and runs[-1][-1] == n - 1:
            runs[-1].append(n)
        else:
            runs.append([n])
    return runs


def _one_line(err: BaseException) -> str:
    text = " ".join(ln.strip() for ln in str(err).splitlines() if ln.strip())
    text = text.split(" Config search path:", 1)[0]  # Hydra's list of its config sources
    text = text if len(text) <= 500 else text[:497] + "..."
    return f"{type(err).__name__}: {text or '(no message)'}"


def _job_error(ret: JobReturn) -> str | None:
    """Why a launched job failed, or None if it finished."""
    if ret.status == JobStatus.FAILED:
        try:
            ret.return_value  # noqa: B018 - raises the job's exception
        except Exception as err:
            return _one_line(err)
        return "failed"
    value = ret._return_value if ret.status == JobStatus.COMPLETED else None
    if isinstance(value, float) and math.isnan(value):  # eaip-train's mark of a recorded error
        return _recorded_error(ret) or "failed (no error.txt)"
    return None


def _recorded_error(ret: JobReturn) -> str | None:
    try:
        out = Path(str(ret.hydra_cfg.hydra.runtime.output_dir))
        lines = (out / "error.txt").read_text(errors="replace").strip().splitlines()
    except Exception:
        return None
    return lines[-1] if lines else None


def _job_dir(config, parser, num: int, job: list[str]) -> Path:
    """The folder the launcher would give job ``num``: hydra.sweep.subdir resolved with the
    job's number and its override_dirname (as Hydra computes it)."""
    sweep_dir = Path(str(config.hydra.sweep.dir))
    try:
        od = config.hydra.job.config.override_dirname
        lines = sorted(
            o.input_line
            for o in parser.parse_overrides(job)
            if not o.is_hydra_override() and o.key_or_group not in od.exclude_keys
        )
        cfg = OmegaConf.create(OmegaConf.to_container(config, resolve=False))
        with open_dict(cfg):
            cfg.hydra.job.num = num
            cfg.hydra.job.id = num
            cfg.hydra.job.override_dirname = od.item_sep.join(lines).replace("=", od.kv_sep)
        subdir = str(cfg.hydra.sweep.subdir)
    except Exception:  # a subdir that needs the job's own config: a name of our own
        subdir = f"{num}_not_composed"
    return sweep_dir / subdir


def _record_uncomposable(config, parser, num: int, job: list[str], message: str) -> dict:
    text = f"config error: job {num} cannot be composed ({' '.join(job)}): {message}\n"
    where = _job_dir(config, parser, num, job)
    try:
        from eaip_torch.atomic import write_atomic

        write_atomic(where / "error.txt", text)
        shown = f"; see {where / 'error.txt'}"
    except Exception:
        shown = ""
    print(f"job {num} not launched: {message}{shown}", file=sys.stderr)
    return {"num": num, "overrides": job, "error": f"config error: {message}"}


def _print_failures(failed, n_jobs: int, swept: set[str], sweep_dir: Path) -> None:
    lines = [f"sweep {sweep_dir}: {len(failed)} of {n_jobs} job(s) failed:"]
    for f in failed:
        parsed = [o for o in f["overrides"] if o.split("=", 1)[0].lstrip("+~") in swept]
        lines.append(f"  job {f['num']} ({' '.join(parsed) or 'defaults'}): {f['error']}")
    print("\n".join(lines), file=sys.stderr)
