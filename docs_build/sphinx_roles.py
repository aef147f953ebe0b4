"""A griffe extension: the docstrings' reStructuredText markup, rendered by mkdocstrings.

The package's docstrings cross-reference in Sphinx's roles (``:func:`name```,
``:class:`~package.module.Name```, ``:meth:``, ``:attr:``, ``:mod:``, ``:data:``, ``:exc:``)
and mark formulas with ``.. math::``. Each role becomes a link to the object's API entry
where the name resolves inside the package (relative to the docstring's class, module and
package, as Sphinx resolves it), else inline code; ``~`` shows the last component only, as in
Sphinx. ``.. math::`` blocks and ``::`` literal blocks stay indented, so they render as\npreformatted text.
"""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(func|class|meth|attr|mod|data|exc|obj|const):`(~?)([^`<>]+?)(?:\s*<([^`>]+)>)?`")
MATH = re.compile(r"^(\s*)\.\. math::\s*$", flags=re.M)
LITERAL = re.compile(r"(\S)::[ \t]*$", flags=re.M)  # "Example::" before an indented literal block


def _scopes(obj: griffe.Object) -> list[str]:
    """The paths a name in ``obj``'s docstring is looked up in, innermost first."""
    scopes: list[str] = []
    node: Any = obj
    while node is not None:
        if node.is_class or node.is_module:
            scopes.append(node.path)
        node = node.parent
    return scopes


def _resolve(package: griffe.Module, obj: griffe.Object, name: str) -> str | None:
    """The canonical path of ``name`` as seen from ``obj``, or None when it is not in ``package``."""
    name = name.strip().lstrip(".").removesuffix("()")
    candidates = [name] + [f"{scope}.{name}" for scope in _scopes(obj)]
    for candidate in candidates:
        if candidate != package.path and not candidate.startswith(package.path + "."):
            continue
        try:
            found = package[candidate[len(package.path) + 1 :]] if candidate != package.path else package
            return found.final_target.path if found.is_alias else found.path
        except Exception:  # not a member, or an alias into another package: inline code instead
            continue
    return None


class SphinxRoles(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, **kwargs: Any) -> None:
        for obj in _walk(pkg):
            docstring = obj.docstring
            if docstring is None or not docstring.value:
                continue
            docstring.value = self.convert(pkg, obj, docstring.value)

    @staticmethod
    def convert(package: griffe.Module, obj: griffe.Object, text: str) -> str:
        def role(match: re.Match) -> str:
            _, tilde, title, target = match.groups()
            target = (target or title).strip()
            shown = title.strip().lstrip(".")
            if target == shown and tilde:
                shown = shown.rsplit(".", 1)[-1]
            code = f"<code>{shown}</code>"
            path = _resolve(package, obj, target)
            return code if path is None else f'<autoref identifier="{path}" optional>{code}</autoref>'

        return LITERAL.sub(r"\1:", MATH.sub(r"\1Formula:", ROLE.sub(role, text)))


def _walk(obj: griffe.Object):
    yield obj
    for member in obj.members.values():
        if member.is_alias:
            continue
        yield from _walk(member)
