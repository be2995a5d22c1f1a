"""A griffe extension for this site's API reference (mkdocs.yml loads it): the docstrings are
written to read well in ``help()``; this makes the rendered reference say the same things.

- A default that names a module constant holding a string (``noise_var=AUTO``) shows that
  string (``"auto"``), in the signature and in the parameter table.
- A docstring entry that documents several parameters at once (``alpha_y, beta_y: ...``) becomes
  one entry per parameter, each with its own type and default (rendered as one entry, it had
  none and read "required").
- reStructuredText that Markdown does not know: a simple table (``=====  =====`` rules) becomes a
  Markdown table, and a paragraph ending in ``::`` (a literal block follows) ends in ``:``.
"""

from __future__ import annotations

import ast
import re

import griffe

_RULE = re.compile(r"^(\s*)(=+)((?:\s+=+)+)\s*$")
_LITERAL = re.compile(r"(\S)::\s*$")


def _rst_tables(text: str) -> str:
    """Simple reST tables (a rule, a header row, a rule, rows, a rule) as Markdown tables; a row
    whose first column is blank continues the row above."""
    lines = text.splitlines()
    out, i = [], 0
    while i < len(lines):
        m = _RULE.match(lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent, rule = m.group(1), lines[i]
        spans = [(a.start(), a.end()) for a in re.finditer(r"=+", rule)]
        # the last column runs to the end of the line
        spans[-1] = (spans[-1][0], 10**6)
        rules = [i]
        j = i + 1
        while j < len(lines) and len(rules) < 3:
            if _RULE.match(lines[j]):
                rules.append(j)
            j += 1
        if len(rules) < 3:  # not a whole table: leave it as it is
            out.append(lines[i])
            i += 1
            continue

        def cells(line, spans=spans):
            return [line[a:b].strip() for a, b in spans]

        header = cells(lines[rules[0] + 1])
        rows: list[list[str]] = []
        for line in lines[rules[1] + 1 : rules[2]]:
            if not line.strip():
                continue
            c = cells(line)
            # a row goes on where its first column is blank, or where the row above lists names
            # ("human_names,") and this line only adds to that list
            listing = rows and rows[-1][0].endswith(",") and not any(c[1:])
            if (c[0] and not listing) or not rows:
                rows.append(c)
            else:
                rows[-1] = [f"{a} {b}".strip() for a, b in zip(rows[-1], c, strict=True)]
        out.append(indent + "| " + " | ".join(header) + " |")
        out.append(indent + "|" + "---|" * len(header))
        out += [indent + "| " + " | ".join(r) + " |" for r in rows]
        i = rules[2] + 1
    return "\n".join(out)


def _literal_blocks(text: str) -> str:
    """``text::`` (a reST literal block follows, indented) reads ``text:`` in Markdown, where the
    indented block is already code."""
    return "\n".join(
        line if line.strip().rstrip(":").isidentifier() else _LITERAL.sub(r"\1:", line)
        for line in text.splitlines()
    )


def _string_constant(obj, name_expr, collection) -> str | None:
    """The source of a string literal that ``name_expr`` (a bare name) refers to, else None."""
    if not isinstance(name_expr, griffe.ExprName):
        return None
    try:
        target = collection.get_member(name_expr.canonical_path)
    except (KeyError, ValueError, AttributeError):
        return None
    if isinstance(target, griffe.Alias):
        try:
            target = target.final_target
        except (griffe.AliasResolutionError, griffe.CyclicAliasError):
            return None
    value = getattr(target, "value", None)
    if value is None:
        return None
    try:
        literal = ast.literal_eval(str(value))
    except (ValueError, SyntaxError):
        return None
    return repr(literal) if isinstance(literal, str) else None


def _split_grouped(docstring: griffe.Docstring, parent) -> None:
    params = getattr(parent, "parameters", None)
    if params is None:
        return
    for section in docstring.parsed:
        if section.kind is not griffe.DocstringSectionKind.parameters:
            continue
        new = []
        for p in section.value:
            names = [n.strip() for n in p.name.split(",")]
            if len(names) < 2 or not all(n.isidentifier() for n in names):
                new.append(p)
                continue
            for n in names:
                sig = params[n] if n in params else None
                new.append(
                    griffe.DocstringParameter(
                        n,
                        description=p.description,
                        annotation=sig.annotation if sig is not None else p.annotation,
                        value=sig.default if sig is not None else None,
                    )
                )
        section.value = new


class EaipDocs(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs) -> None:
        collection = loader.modules_collection
        seen: set[int] = set()

        def walk(obj):
            if id(obj) in seen or obj.is_alias:
                return
            seen.add(id(obj))
            if obj.docstring is not None:
                obj.docstring.value = _literal_blocks(_rst_tables(obj.docstring.value))
            if obj.is_function:
                for p in obj.parameters:
                    shown = _string_constant(obj, p.default, collection)
                    if shown is not None:
                        p.default = shown
            for member in obj.members.values():
                walk(member)

        walk(pkg)
        # parse only once every default is fixed: the parameter tables read them
        seen.clear()

        def split(obj):
            if id(obj) in seen or obj.is_alias:
                return
            seen.add(id(obj))
            if obj.docstring is not None and (obj.is_function or obj.is_class):
                _split_grouped(obj.docstring, obj)
            for member in obj.members.values():
                split(member)

        split(pkg)
