"""Mutation testing of the core modules with mutmut, one module at a time (``make mutation``).

For each module this copies the package, the tests and pyproject.toml into a scratch folder,
writes a [tool.mutmut] section that mutates that module only and runs its fast subset of the
tests, runs ``mutmut run`` there and collects the verdicts. The report (one line per module
with its kill rate, then every surviving mutant with its diff) goes to
``outputs/mutation/report.md``; the scratch folders stay under ``outputs/mutation/<module>``
so a run can be resumed (mutmut keeps its results; after new tests, a second run re-runs
only the mutants they reach) and a survivor inspected with ``mutmut show`` there. A module
whose source changed since its run starts over.

Usage: python scripts/mutation.py [module ...] [--jobs N]   (modules: dmp phase gaussian ...)
It is too slow for CI (minutes to hours per module on two cores) and stays out of it.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "outputs" / "mutation"

# module -> the fast tests that check it (the independent references first)
SUBSETS = {
    "_io": ["tests/test_io.py"],
    "dmp": ["tests/test_reference_dmp.py", "tests/test_dmp_edges.py", "tests/test_dmp.py"],
    "phase": [
        "tests/test_reference_dtw.py",
        "tests/test_phase_edges.py",
        "tests/test_phase.py",
        "tests/test_streaming.py",  # a stream's features and row, one frame at a time
    ],
    "gaussian": [
        "tests/test_gaussian.py",
        "tests/test_gaussian_edges.py",
        "tests/test_gradients.py",
        "tests/test_properties.py",
    ],
    "environment": [
        "tests/test_reference_env.py",
        "tests/test_mlp_likelihood.py",  # the MLP on short trainings (the slow ones left out)
        "tests/test_environment.py",
    ],
    "primitives": [
        "tests/test_reference_eq14.py",
        "tests/test_properties.py",
        "tests/test_primitives.py",
    ],
    # the prediction engine: the evidence terms, the fitted prior and its pipeline, and the
    # strategies (the kept tables against the per-call maths)
    "evidence": [
        "tests/test_evidence_terms.py",
        "tests/test_engine.py",
        "tests/test_reference_eq14.py",
        "tests/test_properties.py",
        "tests/test_gradients.py",
        "tests/test_environment.py",  # relinearised e* rows (a nonlinear h)
    ],
    "engine": [
        "tests/test_engine.py",
        "tests/test_engine_paths.py",
        "tests/test_evidence_terms.py",
        "tests/test_reference_eq14.py",
        "tests/test_properties.py",
        "tests/test_primitives.py",
        "tests/test_environment.py",
        "tests/test_streaming.py",  # a stream's one-frame rows
    ],
    "strategy": [
        "tests/test_engine.py",
        "tests/test_evidence_terms.py",
        "tests/test_primitives.py",
        "tests/test_reference_eq14.py",
    ],
}

# tests left out of a module's subset because they take many seconds each (mutmut runs the
# subset once per mutant); what only they reach shows up as "untested" or "live"
SLOW = {
    "environment": ["mlp_fits_the_training_pairs", "mlp_likelihood_saves_and_loads"],
    "engine": [
        "learned_hyperparameters_belong_to_the_model",
        "mlp_fits_the_training_pairs",
        "mlp_likelihood_saves_and_loads",
    ],
    "evidence": [
        "learned_hyperparameters_belong_to_the_model",
        "mlp_fits_the_training_pairs",
        "mlp_likelihood_saves_and_loads",
    ],
    "strategy": ["learned_hyperparameters_belong_to_the_model"],
}
# left out of every subset: the first traces the names of the functions a prediction calls,
# which mutmut's trampolines rename (it checks the README's map, not the maths); the second
# registers a likelihood class for the whole process, and mutmut runs the tests twice in one
NOT_UNDER_MUTMUT = ["readme_equation_map", "user_likelihood_plugs_in_by_hydra_config"]


def _config(module: str, tests: list[str]) -> str:
    args = ", ".join(f'"{t}"' for t in tests)
    extra = ", ".join(f'"{a}"' for a in ["-p", "no:cacheprovider", "-x", "-q"])
    left_out = NOT_UNDER_MUTMUT + SLOW.get(module, [])
    extra += f', "-k", "{" and ".join("not " + k for k in left_out)}"'
    return (
        "\n[tool.mutmut]\n"
        'source_paths = ["eaip_torch"]\n'
        'also_copy = ["scripts", "README.md"]\n'
        f'only_mutate = ["eaip_torch/{module}.py"]\n'
        f"pytest_add_cli_args_test_selection = [{args}]\n"
        f"pytest_add_cli_args = [{extra}]\n"
    )


def prepare(module: str) -> Path:
    work = OUT / module
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis")
    src = f"eaip_torch/{module}.py"
    if (work / "mutants").exists():
        if (work / src).read_bytes() == (ROOT / src).read_bytes():
            # resume: mutmut keeps its verdicts, and re-runs the mutants that new or changed
            # tests reach (it copies tests/ into mutants/ on every run)
            shutil.copytree(ROOT / "tests", work / "tests", ignore=ignore, dirs_exist_ok=True)
            return work
        print(f"{src} changed since the last run: starting {module} over", flush=True)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    shutil.copytree(ROOT / "eaip_torch", work / "eaip_torch", ignore=ignore)
    for folder in ("tests", "scripts"):  # the Hydra configs are in eaip_torch/conf
        if (ROOT / folder).is_dir():
            shutil.copytree(ROOT / folder, work / folder, ignore=ignore)
    shutil.copy(ROOT / "README.md", work / "README.md")  # test_engine reads its equation map
    text = (ROOT / "pyproject.toml").read_text()
    (work / "pyproject.toml").write_text(text + _config(module, SUBSETS[module]))
    return work


def run(module: str) -> int:
    work = prepare(module)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "mutmut", "run", "--max-children", str(ARGS.jobs)]
    with open(work / "mutmut.log", "a") as log:
        return subprocess.call(cmd, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT)


def results(module: str) -> dict[str, list[str]]:
    work = OUT / module
    out = subprocess.run(
        [sys.executable, "-m", "mutmut", "results", "--all", "true"],
        cwd=work,
        capture_output=True,
        text=True,
    ).stdout
    verdicts: dict[str, list[str]] = {}
    for line in out.splitlines():
        m = re.match(r"\s*(\S+): (.+)$", line)
        if m:
            verdicts.setdefault(m.group(2).strip(), []).append(m.group(1))
    return verdicts


_SHOW = """
import json, sys, time
try:  # mutmut >= 3.10
    from mutmut.mutation.diff_apply import find_mutant, get_diff_for_mutant
except ImportError:
    from mutmut.__main__ import find_mutant, get_diff_for_mutant
out = {}
for name in json.load(sys.stdin):
    for attempt in range(5):  # a run still going rewrites the verdict files meanwhile
        try:
            out[name] = get_diff_for_mutant(name, path=find_mutant(name).path)
            break
        except Exception:
            if attempt == 4:
                raise
            time.sleep(0.5)
json.dump(out, sys.stdout)
"""


def diffs(module: str, names: list[str]) -> dict[str, str]:
    """The diffs of ``names``, from one process (``mutmut show`` costs a start-up each)."""
    if not names:
        return {}
    out = subprocess.run(
        [sys.executable, "-c", _SHOW],
        cwd=OUT / module,
        input=json.dumps(names),
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return json.loads(out)


def _tokens(line: str) -> list[tuple[int, str]] | None:
    """The line's tokens with every string literal's text blanked (None if it is not a
    whole statement on its own, e.g. one line of a call spread over several)."""
    try:
        toks = list(tokenize.generate_tokens(io.StringIO(line.strip() + "\n").readline))
    except (tokenize.TokenError, IndentationError, SyntaxError):
        return None
    out = []
    for t in toks:
        if t.type in (tokenize.NEWLINE, tokenize.NL, tokenize.ENDMARKER, tokenize.COMMENT):
            continue
        if t.type == tokenize.STRING or t.type in _FSTRING:
            out.append((tokenize.STRING, ""))
        else:
            out.append((t.type, t.string))
    return out


_FSTRING = {
    getattr(tokenize, n)
    for n in ("FSTRING_START", "FSTRING_MIDDLE", "FSTRING_END")
    if hasattr(tokenize, n)
}
_DEVICE = re.compile(r",?\s*device=[^,)]*")


def classify(diff: str) -> str:
    """Why a surviving mutant may be equivalent, by rule, or "" where it needs a reader:

    * "message": only the text of an error message or of an argument's name in one changes
      (a string literal, or a raise's message replaced by None); tests match the name, not
      the whole sentence;
    * "device": only a ``device=`` argument changes or goes, which is the same on the CPU
      where the tests run.
    """
    minus = [ln[1:] for ln in diff.splitlines() if ln.startswith("-") and not ln.startswith("---")]
    plus = [ln[1:] for ln in diff.splitlines() if ln.startswith("+") and not ln.startswith("+++")]
    if len(minus) != 1 or len(plus) != 1:
        return ""
    a, b = minus[0].strip(), plus[0].strip()
    if re.match(r"raise \w+\(None\)$", b) or (a.startswith("raise ") and b.startswith("raise ")):
        ta, tb = _tokens(a), _tokens(b)
        if b.endswith("(None)") or ta == tb:
            return "message"
    if re.fullmatch(r'f?"[^"]*"\)?,?', a) and re.fullmatch(r'f?"[^"]*"\)?,?|None\)?,?', b):
        return "message"  # one line of a message spread over several
    ta, tb = _tokens(a), _tokens(b)
    if ta is not None and ta == tb:
        return "message"
    if ta is not None and tb is not None and len(ta) == len(tb):
        # an argument's name (a string) replaced by None, in a check that only reports it
        pairs = [(x, y) for x, y in zip(ta, tb) if x != y]
        if (
            pairs
            and all(x[0] == tokenize.STRING and y == (tokenize.NAME, "None") for x, y in pairs)
            and re.search(r"\b(check_\w+|as_tensor)\(", a)
        ):
            return "message"

    def strip(x: str) -> str:
        return _DEVICE.sub("", x).replace(" ", "").replace(",)", ")")

    if strip(a) == strip(b):
        return "device"
    return ""


_SYM = "symmetrising a matrix that is already symmetric (to rounding): the same result"
_EYE = "an identity in float32 promotes exactly (0 and 1) in the float64 arithmetic it enters"
_SQ = "the matrix is square: shape[-2] == shape[-1]"
_U31 = "scale has shape (..., 1): unsqueeze(-2) and unsqueeze(-1) both give (..., 1, 1)"
_CDIST0 = (
    "points of 0 dimensions (D = 0) then go to torch.cdist, which returns the same zeros as the"
    " direct branch (test_zero_dof_sequences_on_the_vectorised_paths passes either way)"
)
_BRANCH = (
    "a dimension count sent to the other branch: exact differences summed, or cdist's direct"
    " kernel squared back; the same squared distances to a few ulp, no autograd involved"
)
_SCAN = (
    "the choice between two scans of the same recursion (compiled loop, numpy views, in-place"
    " torch or autograd scan), each checked against the brute force: speed only"
)
_EMPTY = (
    "a sequence of 0 frames never gets here: dtw_distance refuses it (check_dtw_inputs), and"
    " estimate_phase needs 3 observed frames (an empty reference fails either way: xfail test)"
)
_CDISTB = (
    "the explicit expand of the batch dimensions before torch.cdist, skipped or done when they"
    " already agree: cdist broadcasts batch dimensions itself (the uncompiled build's"
    " broadcasting test passes either way); the expand spares it torch.broadcast_shapes"
)
_TABLE_DTYPE = (
    "the rows come from the prior's tables, in the reference's dtype, which is"
    " position_noise's default dtype"
)
_F64 = "as_tensor's default dtype is float64, which the other argument already has"
_SCALE = (
    "obs / s promotes s to obs's float64 exactly (every float dtype embeds in float64): the"
    " same quotient"
)
# survivors read one by one and found equivalent: mutant name -> why
EQUIVALENT: dict[str, str] = {
    "eaip_torch._io.x_write_atomic__mutmut_30": "os.umask(1) only reads the umask: the value"
    " set for that instant is restored on the next line",
    "eaip_torch._io.x_write_atomic__mutmut_43": "the temporary always exists when the except"
    " runs (os.replace is the try's last step), so missing_ok is never consulted",
    "eaip_torch._io.x_write_atomic__mutmut_45": "as _43",
    "eaip_torch.dmp.x_resample__mutmut_16": "dead branch: as_tensor has already made y a"
    " floating tensor, so the integer conversion never runs",
    "eaip_torch.dmp.x_resample__mutmut_17": "as _16",
    "eaip_torch.dmp.x_resample__mutmut_61": "Tensor.to(None) returns lo unchanged and the"
    " subtraction promotes it to pos's float64 anyway",
    "eaip_torch.dmp.x_resample__mutmut_62": "pos is 1-d, so unsqueeze(+1) == unsqueeze(-1)",
    "eaip_torch.dmp.xǁDMPǁfit__mutmut_59": "device only (positional): CPU runs",
    "eaip_torch.dmp.xǁDMPǁfit__mutmut_62": "device only (positional): CPU runs",
    "eaip_torch.dmp.xǁDMPǁfit__mutmut_81": "rhs of a (T, D) fit is (M, D): reshape(M, -1) is"
    " the identity on it",
    "eaip_torch.dmp.xǁDMPǁrollout_operator__mutmut_32": "the name of a private cache key",
    "eaip_torch.dmp.xǁDMPǁrollout_operator__mutmut_39": "cache size policy: 16 or 17 kept"
    " grids give the same operators",
    "eaip_torch.dmp.xǁDMPǁrollout_operator__mutmut_40": "as _39",
    "eaip_torch.dmp.xǁDMPǁrollout__mutmut_111": "device only: .to(None) is a no-op on the CPU",
    "eaip_torch.dmp.xǁDMPǁrollout__mutmut_115": "theta is float64 after as_tensor, the"
    " operator's default dtype",
    "eaip_torch.dmp.xǁDMPǁrollout__mutmut_119": "as _115",
    "eaip_torch.gaussian.xǁGaussianPosteriorǁto_distribution__mutmut_15": _EYE,
    "eaip_torch.gaussian.xǁGaussianPosteriorǁto_distribution__mutmut_18": _EYE,
    "eaip_torch.gaussian.xǁGaussianPosteriorǁto_distribution__mutmut_21": _SQ,
    "eaip_torch.gaussian.xǁGaussianPosteriorǁto_distribution__mutmut_31": _U31,
    "eaip_torch.gaussian.x_condition_gaussian__mutmut_126": _SYM,
    "eaip_torch.gaussian.x_condition_gaussian__mutmut_127": _SYM,
    "eaip_torch.gaussian.x_condition_gaussian__mutmut_209": _SYM,
    "eaip_torch.gaussian.x_condition_gaussian__mutmut_181": _EYE,
    "eaip_torch.gaussian.x_condition_gaussian__mutmut_184": _EYE,
    "eaip_torch.gaussian.x__latent_precision_cholesky__mutmut_3": _EYE,
    "eaip_torch.gaussian.x__latent_precision_cholesky__mutmut_6": _EYE,
    "eaip_torch.gaussian.x__latent_precision_cholesky__mutmut_9": _SQ,
    "eaip_torch.gaussian.x__latent_precision_cholesky__mutmut_21": _SYM,
    "eaip_torch.gaussian.x_latent_factor__mutmut_4": _EYE,
    "eaip_torch.gaussian.x_latent_factor__mutmut_7": _EYE,
    "eaip_torch.gaussian.x_latent_factor__mutmut_10": _SQ,
    # engine
    "eaip_torch.engine.x__lerp_rows__mutmut_4": "placement indices k (t* - 1) / (T' - 1) are"
    " >= 0 (t* >= 1): the lower clamp never acts",
    "eaip_torch.engine.x__lerp_rows__mutmut_12": "lo = floor(idx), only ever clamped down, so"
    " frac = idx - lo >= 0: the lower clamp never acts",
    "eaip_torch.engine.x__lerp_rows__mutmut_13": "idx <= T - 1 (t* <= T) and lo >= floor(idx)"
    " - 1 there, so frac <= 1: the upper clamp never acts",
    "eaip_torch.engine.x__lerp_rows__mutmut_15": "as _13 (no upper clamp at all)",
    "eaip_torch.engine.x__lerp_rows__mutmut_19": "as _13 (an upper clamp at 2)",
    "eaip_torch.engine.x__lerp_rows__mutmut_17": "idx - lo promotes the long lo to idx's"
    " float dtype anyway",
    "eaip_torch.engine.xǁFittedPriorǁposition_rows__mutmut_31": _TABLE_DTYPE,
    "eaip_torch.engine.xǁFittedPriorǁposition_rows__mutmut_32": "device only (positional):"
    " CPU runs",
    "eaip_torch.engine.xǁFittedPriorǁposition_rows__mutmut_34": "as _32",
    "eaip_torch.engine.xǁFittedPriorǁposition_rows_at_frame__mutmut_13": _TABLE_DTYPE,
    "eaip_torch.engine.xǁFittedPriorǁposition_rows_at_frame__mutmut_14": "device only"
    " (positional): CPU runs",
    "eaip_torch.engine.xǁFittedPriorǁposition_rows_at_frame__mutmut_16": "as _14",
    # evidence
    "eaip_torch.evidence.x__latent_precision_cholesky__mutmut_3": _EYE,
    "eaip_torch.evidence.x__latent_precision_cholesky__mutmut_6": _EYE,
    "eaip_torch.evidence.x__latent_precision_cholesky__mutmut_9": _SQ,
    "eaip_torch.evidence.x__latent_precision_cholesky__mutmut_21": _SYM
    + " (I + B^T R^-1 B; and the Cholesky factor reads the lower triangle only)",
    "eaip_torch.evidence.xǁInformationǁexpand_candidates__mutmut_27": "quad has one value per"
    " item, shape (B,): unsqueeze(+1) == unsqueeze(-1)",
    "eaip_torch.evidence.x_information__mutmut_37": "per-row noise variances are (m,), so their"
    " inverse roots are 1-d: unsqueeze(+1) == unsqueeze(-1)",
    # phase
    "eaip_torch.phase.x__sq_dist__mutmut_3": _CDIST0,
    "eaip_torch.phase.x__sq_dist__mutmut_4": _CDIST0,
    "eaip_torch.phase.x__sq_dist__mutmut_5": _BRANCH,
    "eaip_torch.phase.x__sq_dist__mutmut_6": _BRANCH,
    "eaip_torch.phase.x__dtw_extend__mutmut_8": _SCAN,
    "eaip_torch.phase.x__dtw_extend__mutmut_76": _SCAN,
    "eaip_torch.phase.x__dtw_extend__mutmut_77": _SCAN,
    "eaip_torch.phase.x__dtw_extend__mutmut_79": _SCAN,
    "eaip_torch.phase.x__dtw_extend__mutmut_168": "the copy's memory layout only: the in-place"
    " scan writes the same numbers into it either way",
    "eaip_torch.phase.x__dtw_last_row_of__mutmut_1": _EMPTY,
    "eaip_torch.phase.x__dtw_last_row_of__mutmut_11": _SCAN,
    "eaip_torch.phase.x__dtw_last_row_of__mutmut_15": _SCAN,
    "eaip_torch.phase.x__dtw_last_row_of__mutmut_21": "a shared reference handed to the loop"
    " as one copy per item (expand + contiguous): the same numbers, more memory",
    "eaip_torch.phase.x_dtw_distance__mutmut_24": _F64,
    "eaip_torch.phase.x_estimate_phase__mutmut_29": _F64,
    "eaip_torch.phase.x_estimate_phase__mutmut_66": "reference is checked 2-d, so shape[+1] is"
    " shape[-1]",
    "eaip_torch.phase.x_estimate_phase__mutmut_87": _SCALE,
    "eaip_torch.phase.x_estimate_phase__mutmut_90": _SCALE,
    "eaip_torch.phase.x__open_end_phase__mutmut_8": "the caller's ref_features are"
    " _features(ref, features, T - 1) itself (FittedPrior builds them so): recomputing gives"
    " the same tensor",
    "eaip_torch.phase.x__frame_features__mutmut_18": "a stream's frame is 1-d (n,): dim 0 is"
    " dim -1",
    "eaip_torch.phase.x__phase_from_row__mutmut_7": "device only (positional): CPU runs",
    "eaip_torch.phase.x__phase_from_row__mutmut_18": "rate_weight >= 0 adds 0 * log(j / rate"
    " T')^2, a finite term (j >= 1, rate > 0) times 0",
    "eaip_torch.phase.x__sq_dist__mutmut_22": _CDISTB,
    "eaip_torch.phase.x__sq_dist__mutmut_25": _CDISTB,
    "eaip_torch.phase.x__sq_dist__mutmut_26": _CDISTB,
    "eaip_torch.phase.x__sq_dist__mutmut_27": _CDISTB,
    "eaip_torch.phase.x__sq_dist__mutmut_28": _CDISTB,
    "eaip_torch.phase.x__sq_dist__mutmut_29": _CDISTB,
    "eaip_torch.phase.x__sq_dist__mutmut_30": _CDISTB,
    "eaip_torch.phase.x__frames__mutmut_2": "the cache is bypassed: the same frame numbers,"
    " made anew on every call",
    "eaip_torch.phase.x__frames__mutmut_3": "as _2 (no entry has the key None)",
    "eaip_torch.phase.x__frames__mutmut_5": "cache size policy: 64 or 65 kept lengths give"
    " the same frame numbers",
    "eaip_torch.phase.x__frames__mutmut_6": "as _5",
}


def report(modules: list[str]) -> str:
    lines = [
        "# Mutation testing report (mutmut)",
        "",
        "Per module: mutants mutmut generated; killed (a test failed, or it timed out);",
        "survivors by class: *message* (only error-message text changes), *device* (only a",
        "device= argument, the same on the CPU where the tests run), *equivalent* (read and",
        "found equivalent, reason below), *live* (a real gap in the tests); *untested*: no",
        "test of the subset runs the mutated function. Kill rate = killed / (run - message -",
        "device - equivalent); the raw rate is killed / run; a partial run's rates are over",
        "the mutants it ran.",
        "",
        "| module | mutants | killed | message | device | equivalent | live | untested |"
        " kill rate | raw | run |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    rows = []
    for mod in modules:
        if not (OUT / mod / "mutants").exists():
            continue
        v = results(mod)
        killed = len(v.get("killed", [])) + len(v.get("timeout", []))
        untested = len(v.get("no tests", []))
        total = sum(len(x) for x in v.values())
        classes: dict[str, list[tuple[str, str, str]]] = {}
        surv = v.get("survived", [])
        for name, diff in diffs(mod, surv).items():
            cls = classify(diff) or ("equivalent" if name in EQUIVALENT else "live")
            classes.setdefault(cls, []).append((mod, name, diff))
        n = {k: len(classes.get(k, [])) for k in ("message", "device", "equivalent", "live")}
        other = total - killed - untested - sum(n.values())  # not yet run, crashed, ...
        # a partial run (stopped, or still going): the rates are over the mutants it ran
        denom = total - other - n["message"] - n["device"] - n["equivalent"]
        rate = f"{100 * killed / denom:.1f}%" if denom else "-"
        raw = f"{100 * killed / (total - other):.1f}%" if total - other else "-"
        lines.append(
            f"| {mod} | {total} | {killed} | {n['message']} | {n['device']} |"
            f" {n['equivalent']} | {n['live']} | {untested} | {rate} | {raw} |"
            + (f" partial: {other} of {total} not run |" if other else " complete |")
        )
        rows.append((mod, classes))
    for title, key in (
        ("Live survivors", "live"),
        ("Equivalent (read)", "equivalent"),
        ("Device only", "device"),
        ("Message only", "message"),
    ):
        lines += ["", f"## {title}"]
        for mod, classes in rows:
            for _, name, diff in classes.get(key, []):
                why = f" — {EQUIVALENT[name]}" if key == "equivalent" else ""
                lines += ["", f"### {mod}: `{name}`{why}", "", "```diff", diff.strip(), "```"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("modules", nargs="*", default=list(SUBSETS))
    p.add_argument("--jobs", type=int, default=2, help="mutants run side by side")
    p.add_argument("--report-only", action="store_true")
    ARGS = p.parse_args()
    bad = [m for m in ARGS.modules if m not in SUBSETS]
    if bad:
        p.error(f"unknown modules {bad}; choose from {list(SUBSETS)}")
    if not ARGS.report_only:
        for mod in ARGS.modules:
            print(f"mutating eaip_torch/{mod}.py ...", flush=True)
            run(mod)
    OUT.mkdir(parents=True, exist_ok=True)
    text = report(list(SUBSETS))
    (OUT / "report.md").write_text(text)
    print(text)
