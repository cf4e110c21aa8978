"""Griffe extension for the API reference: two conventions of infomarl that griffe does not know.

1. Equinox Modules are dataclasses made by a metaclass (``eqx.Module``), not by the
   ``@dataclass`` decorator that griffe's static analysis recognises, so their generated
   ``__init__`` is invisible and every documented constructor argument would be reported as
   "not in the signature". For each class deriving from ``equinox.Module`` without an
   ``__init__`` of its own (or of an ancestor), this builds the signature from the annotated
   fields, bases first, skipping ``ClassVar`` and ``field(init=False)``.
2. Google-style ``Args:`` entries naming several parameters on one line (``p, q: ...``)
   are split into one entry per name, each with the shared description.

Loaded by mkdocstrings through ``mkdocs.yml`` (``handlers.python.options.extensions``).
"""

from __future__ import annotations

import re
from typing import Any

import griffe

_EQX_MODULE = {"equinox.Module", "equinox._module.Module", "equinox._module._module.Module"}
_FIELD_CALLS = {"equinox.field", "dataclasses.field"}
_SECTION = re.compile(r"^(Args|Arguments|Parameters|Params|Attributes):\s*$")
_MULTI = re.compile(r"^(\s+)(\*{0,2}\w+(?:\s*,\s*\*{0,2}\w+)+)(\s*\([^)]*\))?:(.*)$")


def _bases(cls: griffe.Class) -> list[griffe.Class]:
    out = []
    for base in cls.bases:
        try:
            resolved = cls.modules_collection[base.canonical_path] if isinstance(
                base, griffe.Expr) else None
        except (KeyError, AttributeError):
            resolved = None
        if isinstance(resolved, griffe.Alias):
            try:
                resolved = resolved.final_target
            except griffe.AliasResolutionError:
                resolved = None
        if isinstance(resolved, griffe.Class):
            out.append(resolved)
    return out


def _is_equinox(cls: griffe.Class, seen: set[str] | None = None) -> bool:
    seen = set() if seen is None else seen
    if cls.path in seen:
        return False
    seen.add(cls.path)
    for base in cls.bases:
        path = base.canonical_path if isinstance(base, griffe.Expr) else str(base)
        if path in _EQX_MODULE:
            return True
    return any(_is_equinox(b, seen) for b in _bases(cls))


def _lineage(cls: griffe.Class) -> list[griffe.Class]:
    """``cls`` and its resolved ancestors, most basic first (single inheritance in practice)."""
    chain, todo = [], [cls]
    while todo:
        c = todo.pop()
        if c in chain:
            continue
        chain.append(c)
        todo.extend(_bases(c))
    return chain[::-1]


def _field_kwargs(value: Any) -> dict[str, Any] | None:
    if isinstance(value, griffe.ExprCall) and value.function.canonical_path in _FIELD_CALLS:
        return {a.name: a.value for a in value.arguments if isinstance(a, griffe.ExprKeyword)}
    return None


def _equinox_init(cls: griffe.Class) -> None:
    lineage = _lineage(cls)
    for c in lineage:
        init = c.members.get("__init__")
        if init is not None and (init.is_alias or "generated" not in init.labels):
            return  # a hand-written __init__ (here or inherited) has the real signature
    params: dict[str, griffe.Parameter] = {}
    for c in lineage:
        for name, attr in c.members.items():
            if attr.is_alias or not isinstance(attr, griffe.Attribute) or attr.annotation is None:
                continue
            if str(attr.annotation).split("[")[0] in ("ClassVar", "typing.ClassVar"):
                continue
            default = attr.value
            kwargs = _field_kwargs(default)
            if kwargs is not None:
                if str(kwargs.get("init", "True")) == "False":
                    continue
                default = kwargs.get("default")
            params.pop(name, None)
            params[name] = griffe.Parameter(name, annotation=attr.annotation,
                                            kind=griffe.ParameterKind.positional_or_keyword,
                                            default=default)
    init = griffe.Function("__init__", parent=cls, lineno=cls.lineno, endlineno=cls.lineno,
                           parameters=griffe.Parameters(
                               griffe.Parameter("self",
                                                kind=griffe.ParameterKind.positional_or_keyword),
                               *params.values()))
    init.labels.add("generated")
    cls.set_member("__init__", init)


def _split_multi_names(docstring: griffe.Docstring | None) -> None:
    if docstring is None:
        return
    lines, out, in_section, indent = docstring.value.splitlines(), [], False, None
    i = 0
    while i < len(lines):
        line = lines[i]
        if _SECTION.match(line.strip()):
            in_section, indent = True, None
            out.append(line)
            i += 1
            continue
        if in_section and line.strip() and indent is None:
            indent = len(line) - len(line.lstrip())
        if in_section and line.strip() and len(line) - len(line.lstrip()) < (indent or 0):
            in_section = False
        match = _MULTI.match(line) if in_section else None
        if match and len(match.group(1)) == indent:
            body = [match.group(4)]
            j = i + 1
            while j < len(lines) and (not lines[j].strip()
                                      or len(lines[j]) - len(lines[j].lstrip()) > indent):
                body.append(lines[j])
                j += 1
            while len(body) > 1 and not body[-1].strip():
                body.pop()
            for name in re.split(r"\s*,\s*", match.group(2)):
                out.append(f"{match.group(1)}{name}{match.group(3) or ''}:{body[0]}")
                out.extend(body[1:])
            i = j
            continue
        out.append(line)
        i += 1
    docstring.value = "\n".join(out)


def _objects(obj):
    for member in obj.members.values():
        if member.is_alias:
            continue
        yield member
        if isinstance(member, griffe.Module | griffe.Class):
            yield from _objects(member)


class InfomarlDocs(griffe.Extension):
    """Equinox ``__init__`` signatures and multi-name ``Args:`` entries (module docstring)."""

    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        for obj in _objects(pkg):
            _split_multi_names(obj.docstring)
            if isinstance(obj, griffe.Class) and _is_equinox(obj):
                _equinox_init(obj)
