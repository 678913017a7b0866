"""Griffe extension for the docs site: the docstrings' Sphinx roles as mkdocstrings cross-references.

The docstrings write ``:class:`~kbm_torch.robots.Robot```, ``:meth:`fit```, ``:mod:`.joint_types```
and so on, which Markdown would show literally. Before mkdocstrings renders a docstring, each role is
rewritten into

- a cross-reference ``[`Robot`][kbm_torch.robots.robot.Robot]`` when its target resolves (from the
  scope of the documented object, as Python would resolve the name there) to an object that the site
  renders: a name exported by a module that a ``::: module`` line of ``docs/`` shows, or a public
  member of such a class; the identifier is the canonical path, which mkdocstrings registers for every
  rendered object, so the link resolves whichever page shows it;
- plain code (`` `Robot` ``) otherwise (private helpers, names outside the package, ``MemoryError``).

So every link this emits resolves, and a broken hand-written ``[x][y]`` reference still fails
``mkdocs build --strict``. ``~`` keeps the last component as the title, ``title <target>`` gives the
title explicitly, as in Sphinx.

The docstrings' ``Example:`` sections (the doctests that ``python -m pytest`` runs) also become
``Examples:``, the Google-style section that griffe renders as highlighted ``>>>`` code; its
singular is an admonition, whose ``>>>`` lines Markdown would show as nested quotes.
"""

from __future__ import annotations

import pathlib
import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|attr|mod|data|exc|obj|const):`([^`]+)`")
EXAMPLE = re.compile(r"^(\s*)Example:\s*$", re.MULTILINE)
DIRECTIVE = re.compile(r"^:::\s+(\S+)\s*$")
MEMBERS_OFF = re.compile(r"^\s+members:\s*(false|\[\])\s*$")


def documented_modules(docs_dir: pathlib.Path) -> list[str]:
    """The modules that ``::: module`` lines of the docs render with their members."""
    found = []
    for page in sorted(docs_dir.rglob("*.md")):
        lines = page.read_text(encoding="utf-8").splitlines()
        for i, line in enumerate(lines):
            match = DIRECTIVE.match(line)
            if not match:
                continue
            options = []
            for nxt in lines[i + 1 :]:
                if nxt.strip() and not nxt.startswith(" "):
                    break
                options.append(nxt)
            if not any(MEMBERS_OFF.match(o) for o in options):
                found.append(match.group(1))
    return found


def _canonical(obj: Any) -> str | None:
    try:
        return obj.canonical_path
    except (griffe.AliasResolutionError, griffe.CyclicAliasError):
        return None


def _exported(module: Any) -> list[Any]:
    """The members mkdocstrings renders: ``__all__``, or else the public names the module defines."""
    if module.exports is None:
        return [m for n, m in module.members.items() if not n.startswith("_") and not m.is_alias]
    names = module.exports
    out = []
    for name in names:
        name = name if isinstance(name, str) else getattr(name, "name", str(name))
        if name in module.members:
            out.append(module.members[name])
    return out


class SphinxRoles(griffe.Extension):
    """Rewrite the Sphinx roles of every docstring of the loaded package (see the module docstring)."""

    def __init__(self, docs_dir: str | None = None) -> None:
        super().__init__()
        self.modules = documented_modules(pathlib.Path(docs_dir) if docs_dir else pathlib.Path(__file__).parent)

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs: Any) -> None:
        self.collection = loader.modules_collection
        self.rendered = self._rendered(pkg)
        for obj in self._walk(pkg):
            doc = obj.docstring
            if doc is not None and ":" in doc.value:
                value = ROLE.sub(lambda m, o=obj: self._rewrite(m.group(1), o), doc.value)
                doc.value = EXAMPLE.sub(r"\1Examples:", value)

    def _walk(self, obj: Any, seen: set[str] | None = None):
        seen = set() if seen is None else seen
        if obj.path in seen:
            return
        seen.add(obj.path)
        yield obj
        for member in obj.members.values():
            if not member.is_alias:
                yield from self._walk(member, seen)

    def _rendered(self, pkg: griffe.Module) -> set[str]:
        """Canonical paths of the objects the docs render."""
        out: set[str] = set()
        for path in self.modules:
            if path.split(".")[0] != pkg.name:
                continue
            try:
                module = self.collection[path]
            except KeyError:
                continue
            out.add(path)
            for member in _exported(module):
                try:
                    target = member.final_target if member.is_alias else member
                except (griffe.AliasResolutionError, griffe.CyclicAliasError):
                    continue
                out.add(target.path)
                if target.is_class:
                    for name, sub in target.members.items():
                        if not name.startswith("_") and not sub.is_alias:
                            out.add(sub.path)
        return out

    def _resolve(self, target: str, obj: Any) -> str | None:
        """The canonical path of ``target`` seen from ``obj``'s scope, or None."""
        if target.startswith("."):  # relative module, as in :mod:`.joint_types`
            level = len(target) - len(target.lstrip("."))
            base = obj.module.path.split(".")
            base = base[: len(base) - level] if obj.module.is_package is False else base[: len(base) - level + 1]
            candidates = [".".join([*base, target.lstrip(".")])]
        elif target.startswith(obj.package.name + "."):
            candidates = [target]
        else:
            head, _, rest = target.partition(".")
            candidates = []
            scope = obj
            while scope is not None:  # Python's scoping, then the class a method belongs to
                try:
                    resolved = scope.resolve(head)
                except (griffe.NameResolutionError, griffe.AliasResolutionError, griffe.CyclicAliasError):
                    resolved = None
                if resolved:
                    candidates.append(f"{resolved}.{rest}" if rest else resolved)
                    break
                scope = scope.parent
        for path in candidates:
            try:
                found = self.collection[path]
            except (KeyError, griffe.AliasResolutionError, griffe.CyclicAliasError):
                continue
            return _canonical(found)
        return None

    def _rewrite(self, text: str, obj: Any) -> str:
        title, target = text, text
        explicit = re.fullmatch(r"(.+?)\s*<([^>]+)>", text)
        if explicit:
            title, target = explicit.groups()
        elif text.startswith("~"):
            target = text[1:]
            title = target.rsplit(".", 1)[-1]
        path = self._resolve(target, obj)
        if path is not None and path in self.rendered:
            return f"[`{title}`][{path}]"
        return f"`{title}`"
