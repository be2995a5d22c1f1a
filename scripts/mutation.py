"""Mutation testing of the core modules with mutmut, one module at a time (``make mutation``).

For each module this copies the package, the tests and pyproject.toml into a scratch folder,
writes a [tool.mutmut] section that mutates that module only and runs its fast subset of the
tests, runs ``mutmut run`` there and collects the verdicts. The report (one line per module
with its kill rate, then every surviving mutant with its diff) goes to
``outputs/mutation/report.md``; the scratch folders stay under ``outputs/mutation/<module>``
so a run can be resumed and a survivor inspected with ``mutmut show`` there. A module whose
source changed since its run starts over. After tests were added, ``--recheck`` re-runs only
the last run's live survivors against the new or edited tests only and keeps the other
verdicts (``verdicts.json``); it also finishes a partial run, and one on a module edited since
(every mutant of a changed function runs again; see ``recheck``).

Usage: python scripts/mutation.py [module ...] [--jobs N] [--recheck | --continue | --report-only]
It is too slow for CI (minutes to hours per module on two cores) and stays out of it.
"""

from __future__ import annotations

import argparse
import ast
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
    "atomic": ["tests/test_io.py"],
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
        "tests/test_engine.py",  # the settings' descriptors, the rows a prediction places
        "tests/test_via_points.py",  # Prediction.condition, positions_affine, within_limits
        "tests/test_noise.py",  # noise_var="auto": the selection, its buffers and summary
        "tests/test_streaming.py",  # the position rows of one frame
        "tests/test_model_summary.py",  # summary(), the settings, the selection's buffers
        "tests/test_state_dict_compat.py",  # load_state_dict, files of earlier versions
        "tests/test_prediction_object.py",  # the Prediction object, prepare, predict(start=)
        "tests/test_eaip_setup.py",  # the EaIP's construction, its env, a fold's e* term
        "tests/test_cov_reg_auto.py",  # cov_reg="auto": the shrinkage search (_select)
        "tests/test_construction_edges.py",  # defaults, argument checks, _fit_env's scaling
        "tests/test_fit_edges.py",  # fit: lengths, scales, theta's moments, the buffers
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
        "tests/test_via_points.py",  # via_points and positions_at_steps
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
        "tests/test_present.py",  # a known phase, the continuation and the robot's state
        # the kept quantities and the candidate search are the engine's functions now
        "tests/test_strategy_kept.py",
        "tests/test_strategy_search.py",
        "tests/test_strategy_tables.py",
    ],
    # noise_var / frame_correlation / cov_reg = "auto": the held-out search at fit
    "noise": [
        "tests/test_noise.py",
        "tests/test_frame_correlation.py",
        "tests/test_cov_reg_auto.py",
        "tests/test_model_summary.py",  # the selection's curves and buffers in summary()
        "tests/test_state_dict_compat.py",  # the selection's buffers saved and loaded
        "tests/test_fit_edges.py",  # the fallbacks: too few demonstrations, short ones
        "tests/test_construction_edges.py",
    ],
    "strategy": [
        "tests/test_engine.py",
        "tests/test_evidence_terms.py",
        "tests/test_primitives.py",
        "tests/test_reference_eq14.py",
        "tests/test_strategy_kept.py",  # kept == per-call off the default routes
        "tests/test_strategy_tables.py",  # the tables' blocks, layouts and eviction
        "tests/test_strategy_search.py",  # the kept candidate search against per-call
    ],
}

# mutmut's CPU limit per mutant: (its tests' estimated time + 1 s) x this x 2 (see _config)
TIMEOUT_MULTIPLIER = 5.0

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
    "primitives": ["learned_hyperparameters_belong_to_the_model"],
}
# left out of every subset: the first traces the names of the functions a prediction calls,
# which mutmut's trampolines rename (it checks the equation map of docs/concepts.md, not the
# maths); the second registers a likelihood class for the whole process, and mutmut runs the
# tests twice in one
NOT_UNDER_MUTMUT = ["equation_map", "user_likelihood_plugs_in_by_hydra_config"]


def _config(module: str, tests: list[str]) -> str:
    args = ", ".join(f'"{t}"' for t in tests)
    extra = ", ".join(f'"{a}"' for a in ["-p", "no:cacheprovider", "-x", "-q"])
    left_out = NOT_UNDER_MUTMUT + SLOW.get(module, [])
    extra += f', "-k", "{" and ".join("not " + k for k in left_out)}"'
    return (
        "\n[tool.mutmut]\n"
        'source_paths = ["eaip_torch"]\n'
        'also_copy = ["scripts", "docs", "README.md"]\n'
        f'only_mutate = ["eaip_torch/{module}.py"]\n'
        f"pytest_add_cli_args_test_selection = [{args}]\n"
        f"pytest_add_cli_args = [{extra}]\n"
        # a mutant that runs 10x its subset's estimated time (mutmut doubles the multiplier)
        # is a timeout: mutmut's default, 30x, spends a quarter of an hour of a core on each
        # mutant that loops forever (the phase search's refinement has several)
        f"timeout_multiplier = {TIMEOUT_MULTIPLIER}\n"
    )


def prepare(module: str, keep: bool = False) -> Path:
    """The module's scratch folder. ``keep``: resume it even where the source changed (the
    package is copied over; mutmut resets the verdicts of the functions that changed)."""
    work = OUT / module
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".hypothesis")
    src = f"eaip_torch/{module}.py"
    if (work / "mutants").exists():
        if keep:
            pkg = work / "eaip_torch"
            shutil.copytree(ROOT / "eaip_torch", pkg, ignore=ignore, dirs_exist_ok=True)
        if keep or (work / src).read_bytes() == (ROOT / src).read_bytes():
            # resume: mutmut keeps its verdicts, and re-runs the mutants that new or changed
            # tests reach (it copies tests/ into mutants/ on every run)
            shutil.copytree(ROOT / "tests", work / "tests", ignore=ignore, dirs_exist_ok=True)
            # and today's subset (SUBSETS may have gained a test file since)
            text = (ROOT / "pyproject.toml").read_text()
            (work / "pyproject.toml").write_text(text + _config(module, SUBSETS[module]))
            return work
        print(f"{src} changed since the last run: starting {module} over", flush=True)
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    shutil.copytree(ROOT / "eaip_torch", work / "eaip_torch", ignore=ignore)
    # the Hydra configs are in eaip_torch/conf; test_engine reads the equation map in docs/
    for folder in ("tests", "scripts", "docs"):
        if (ROOT / folder).is_dir():
            shutil.copytree(ROOT / folder, work / folder, ignore=ignore)
    shutil.copy(ROOT / "README.md", work / "README.md")
    text = (ROOT / "pyproject.toml").read_text()
    (work / "pyproject.toml").write_text(text + _config(module, SUBSETS[module]))
    return work


def run(module: str) -> int:
    work = prepare(module)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "mutmut", "run", "--max-children", str(ARGS.jobs)]
    with open(work / "mutmut.log", "a") as log:
        code = subprocess.call(cmd, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT)
    (work / VERDICTS).write_text(json.dumps(_mutmut_statuses(module), indent=0))
    return code


# the verdicts of a module's last run (mutant -> status), which --recheck updates
VERDICTS = "verdicts.json"


def _changed_tests(module: str) -> list[str]:
    """The module's subset files that differ from the scratch copy its run used (new or
    edited since): all of them where conftest.py changed."""
    work = OUT / module

    def differs(t: str) -> bool:
        return not (work / t).exists() or (work / t).read_bytes() != (ROOT / t).read_bytes()

    if differs("tests/conftest.py"):
        return list(SUBSETS[module])
    # and the files added to the subset since (the run's selection is in its pyproject.toml)
    pattern = r"^pytest_add_cli_args_test_selection = \[(.*)\]$"
    m = re.search(pattern, _read(work / "pyproject.toml"), re.M)
    ran = set(re.findall(r'"([^"]+)"', m.group(1))) if m else set()
    return [t for t in SUBSETS[module] if differs(t) or t not in ran]


def _read(path: Path) -> str:
    return path.read_text() if path.exists() else ""


def _live(module: str, statuses: dict[str, str]) -> list[str]:
    """The survivors (and untested) that no rule or reader has called equivalent."""
    surv = [n for n, st in statuses.items() if st == "survived"]
    d = diffs(module, surv)
    live = [n for n in surv if not classify(d[n]) and n not in EQUIVALENT]
    return sorted(live + [n for n, st in statuses.items() if st == "no tests"])


def _mutmut(module: str, names: list[str], tests: list[str]) -> dict[str, str]:
    """Run the named mutants in one mutmut call against ``tests``; today's statuses."""
    work = OUT / module
    text = (ROOT / "pyproject.toml").read_text()
    (work / "pyproject.toml").write_text(text + _config(module, tests))
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "mutmut", "run", "--max-children", str(ARGS.jobs), *names]
    with open(work / "mutmut.log", "a") as log:
        subprocess.call(cmd, cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT)
    # the next run compares against today's subset
    (work / "pyproject.toml").write_text(text + _config(module, SUBSETS[module]))
    return _mutmut_statuses(module)


def recheck(module: str) -> int:
    """Bring a module's last run (partial or whole) up to today's source and tests, keeping
    every verdict that cannot have changed:

    1. every mutant of a function whose code changed (under today's numbering) and every
       mutant not yet run, against the whole subset;
    2. the live survivors (and the untested) against the test files new or edited since the
       run only: a survivor passed every other test of the subset already, and tests only
       ever added cannot revive a killed mutant.
    mutmut alone would re-run every mutant of each function that an edited test file
    reaches (most of a module: an hour for engine on two cores). Each stage is one mutmut
    call: a call starts by resetting the verdicts that edited tests reach."""
    work = OUT / module
    path = work / VERDICTS
    if not (work / "mutants").exists():
        raise SystemExit(f"--recheck: {module} has no earlier run (run it first)")
    if not path.exists():  # before mutmut resets any verdict for the edited tests
        path.write_text(json.dumps(_mutmut_statuses(module), indent=0))
    tests = _changed_tests(module)  # before prepare copies today's tests over
    src = f"eaip_torch/{module}.py"
    old, new = _functions(work / src), _functions(ROOT / src)
    changed = {f for f in old.keys() | new.keys() if old.get(f) != new.get(f)}
    print(f"  functions changed since the run: {sorted(changed) or 'none'}", flush=True)
    before = json.loads(path.read_text())
    kept = {n: st for n, st in before.items() if _function_of(n) not in changed}
    prepare(module, keep=True)
    todo = sorted(n for n, st in kept.items() if st == "not checked")
    # (a function gone since has no mutants today: its verdicts go with it)
    todo += sorted(n for n in before if _function_of(n) in changed and _function_of(n) in new)
    done: set[str] = set()
    while todo:  # a second call: the changed functions' mutants that are new today
        now = _mutmut(module, todo, SUBSETS[module])
        kept.update({n: now[n] for n in todo if n in now})
        done |= set(todo)
        todo = sorted(n for n in now if _function_of(n) in changed and n not in done)
        path.write_text(json.dumps(kept, indent=0))
    names = [n for n in _live(module, kept) if n not in done]
    print(f"  {len(names)} live or untested, against {tests or 'no changed test'}", flush=True)
    if names and tests:
        now = _mutmut(module, names, tests)
        # a mutant no changed test reaches keeps its verdict ("no tests" here: others ran it)
        kept.update({n: now[n] for n in names if now.get(n) not in (None, "no tests")})
        path.write_text(json.dumps(kept, indent=0))
    return 0


def _functions(path: Path) -> dict[str, str]:
    """mutmut's name of each function and method of a module (x_f, xǁClassǁmethod) -> its code."""
    out = {}
    for node in ast.parse(path.read_text()).body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            out[f"x_{node.name}"] = ast.dump(node)
        elif isinstance(node, ast.ClassDef):
            for sub in node.body:
                if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    out[f"x\u01c1{node.name}\u01c1{sub.name}"] = ast.dump(sub)
    return out


def _function_of(mutant: str) -> str:
    return mutant.rpartition("__mutmut_")[0].rpartition(".")[2]


def _mutmut_statuses(module: str) -> dict[str, str]:
    out = subprocess.run(
        [sys.executable, "-m", "mutmut", "results", "--all", "true"],
        cwd=OUT / module,
        capture_output=True,
        text=True,
    ).stdout
    statuses = {}
    for line in out.splitlines():
        m = re.match(r"\s*(\S+): (.+)$", line)
        if m:
            statuses[m.group(1)] = m.group(2).strip()
    return statuses


def results(module: str) -> dict[str, list[str]]:
    """status -> mutants: the module's verdicts file where a run wrote one, else mutmut's."""
    path = OUT / module / VERDICTS
    statuses = json.loads(path.read_text()) if path.exists() else _mutmut_statuses(module)
    verdicts: dict[str, list[str]] = {}
    for name, status in statuses.items():
        verdicts.setdefault(status, []).append(name)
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
    if len(minus) == 1 and not plus and _DEVICE.fullmatch(minus[0].strip().rstrip(",")):
        return "device"  # a device= argument on its own line, deleted
    if len(minus) != 1 or len(plus) != 1:
        return ""
    a, b = minus[0].strip(), plus[0].strip()
    if re.match(r"raise \w+\(None\)$", b) or (a.startswith("raise ") and b.startswith("raise ")):
        ta, tb = _tokens(a), _tokens(b)
        if b.endswith("(None)") or ta == tb:
            return "message"
    # a string literal's text changes where the diff shows an error or a warning being made
    # (a string elsewhere, an einsum's subscripts or a mode's name, is left to a reader)
    in_message = re.search(r"\braise\b|Error\(|warn\(", diff) is not None
    one_string = r'f?"[^"]*"\)?,?'
    context = [ln[1:].strip() for ln in diff.splitlines() if ln.startswith(" ")]
    # a line of a string spread over several (its neighbours strings too): a message's
    in_message = in_message or (
        re.fullmatch(one_string, a) is not None
        and sum(re.match(r'f?"', c) is not None for c in context) >= 2
    )
    if in_message and re.fullmatch(one_string, a) and re.fullmatch(one_string + "|None\\)?,?", b):
        return "message"  # one line of a message spread over several
    ta, tb = _tokens(a), _tokens(b)
    # ... or where it is the argument's name handed to a check that only reports it
    names_arg = re.search(r"\b(check_\w+|as_tensor)\(", a) is not None
    if (in_message or names_arg) and ta is not None and ta == tb:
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


# survivors read one by one and found equivalent: scripts/mutation_equivalent/<module>.json
# maps each mutant's name to why (one file per module, so each can be read and reviewed alone)
EQUIVALENT_DIR = ROOT / "scripts" / "mutation_equivalent"


def equivalent() -> dict[str, str]:
    out: dict[str, str] = {}
    for path in sorted(EQUIVALENT_DIR.glob("*.json")):
        out.update(json.loads(path.read_text()))
    return out


EQUIVALENT = equivalent()


def report(modules: list[str]) -> str:
    lines = [
        "# Mutation testing report (mutmut)",
        "",
        "Per module: mutants mutmut generated; killed (a test failed, timed out or crashed);",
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
        # a test process that crashed (segfault) detected the mutant as surely as a failure
        killed = sum(len(v.get(k, [])) for k in ("killed", "timeout", "segfault"))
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
    p.add_argument(
        "--recheck",
        action="store_true",
        help="re-run only the last run's survivors against today's tests (see recheck)",
    )
    p.add_argument(
        "--continue",
        dest="cont",
        action="store_true",
        help="the same as --recheck (which also finishes a partial run on an edited module)",
    )
    ARGS = p.parse_args()
    bad = [m for m in ARGS.modules if m not in SUBSETS]
    if bad:
        p.error(f"unknown modules {bad}; choose from {list(SUBSETS)}")
    if not ARGS.report_only:
        for mod in ARGS.modules:
            print(f"mutating eaip_torch/{mod}.py ...", flush=True)
            recheck(mod) if ARGS.recheck or ARGS.cont else run(mod)
    OUT.mkdir(parents=True, exist_ok=True)
    text = report(list(SUBSETS))
    (OUT / "report.md").write_text(text)
    print(text)
