"""No error message names one of the package's own variables where the caller's argument was
the cause: every message raised in eaip_torch, and every argument name handed to the input
checks, is read from the source (the probes of test_fuzz check the messages that bad inputs
actually meet on their way through)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import eaip_torch

PACKAGE = Path(eaip_torch.__file__).parent
# the package's own names: the maths' (lam, eta: an information term; chol: a factor; info:
# the term itself) and any _-prefixed one (an attribute or helper of the package's). Words
# inside a path, a dotted name or a quoted key (preceded by a letter, '.', '/' or a quote)
# are not these.
INTERNAL = re.compile(r"(?<![\w.'\"/-])(lam|info|chol|eta|_[A-Za-z]\w*)\b")
# where the caller's argument is itself an information term: Prediction.condition_on(info)
# hands `info`, an eaip_torch.evidence.Information whose fields are lam and eta, to
# conditioning.condition_on, and these messages are raised only for that argument (a via-point
# or the robot's state gives its own name, see test_fuzz's noise probes)
ALLOWED = {("conditioning.py", "condition_on"): {"info", "lam", "eta"}}
# the checks that name their input in their messages: the name (and a layout or unit) are their
# str arguments after the value, or a name= keyword
CHECKS = re.compile(r"^(as_tensor|check|check_\w+)$")


def _literal(node) -> str | None:
    """The text of a str literal or an f-string's literal parts (its {fields} left out)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr):
        return " {} ".join(v.value for v in node.values if isinstance(v, ast.Constant))
    return None


def _sites(tree: ast.AST):
    """(function, line, text) of every raised message and every name handed to a check."""
    stack = []

    def visit(node, fn):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            fn = node.name
        if isinstance(node, ast.Raise) and isinstance(node.exc, ast.Call) and node.exc.args:
            text = _literal(node.exc.args[0])
            if text is not None:
                stack.append((fn, node.lineno, text))
        if isinstance(node, ast.Call):
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else getattr(f, "id", "")
            if CHECKS.match(name):
                given = node.args[1:] + [k.value for k in node.keywords if k.arg == "name"]
                stack.extend((fn, node.lineno, t) for a in given if (t := _literal(a)) is not None)
        for child in ast.iter_child_nodes(node):
            visit(child, fn)

    visit(tree, "<module>")
    return stack


def test_the_internal_name_pattern_finds_what_it_must_and_nothing_else():
    found = INTERNAL.findall(
        "lam must be PSD; info.lam; chol failed; _LinAlgError; eta; state '_config' of "
        "/tmp/_x.pt; theta_mean, beta_y, noise_var, robot_noise_var, eaip_torch.evidence"
    )
    assert found == ["lam", "info", "chol", "_LinAlgError", "eta"]


def test_no_message_names_an_internal_variable():
    files = sorted(PACKAGE.rglob("*.py"))
    assert len(files) > 20
    found = []
    n_sites = 0
    for path in files:
        for fn, line, text in _sites(ast.parse(path.read_text(encoding="utf-8"))):
            n_sites += 1
            names = set(INTERNAL.findall(text)) - ALLOWED.get((path.name, fn), set())
            if names:
                found.append(
                    f"{path.relative_to(PACKAGE)}:{line} in {fn}: {sorted(names)}: {text[:90]!r}"
                )
    assert n_sites > 300  # every raise site and check of the package was read
    assert not found, "\n".join(found)
