"""Griffe extension: the reST bits of our Google-style docstrings, rendered as Markdown on the API pages.

The docstrings are read by humans in editors and by ``help()`` as well, so they keep their reST forms; only the
site rewrites them, at load time:

* ``.. math::`` blocks → ``$$ … $$`` display math (one block per paragraph; MathJax renders it);
* Sphinx roles ``:class:`~a.b.C``` / ``:func:`a.b.f``` → inline code `` `C` `` / `` `a.b.f` `` (no link: a target
  outside the documented names would break the strict build).
"""

from __future__ import annotations

import re

import griffe

_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|exc|obj|const):`(~?)([^`]+)`")


def _role(m: re.Match) -> str:
    target = m.group(2).strip()
    if m.group(1):
        target = target.rsplit(".", 1)[-1]
    return f"`{target}`"


def _math_blocks(text: str) -> str:
    lines = text.splitlines()
    out: list[str] = []
    i = 0
    while i < len(lines):
        m = re.match(r"^(\s*)\.\. math::\s*(.*)$", lines[i])
        if not m:
            out.append(lines[i])
            i += 1
            continue
        indent = m.group(1)
        body: list[str] = [m.group(2)] if m.group(2).strip() else []
        i += 1
        while i < len(lines) and (
            not lines[i].strip() or len(lines[i]) - len(lines[i].lstrip()) > len(indent)
        ):
            body.append(lines[i].strip())
            i += 1
        while body and not body[-1]:
            body.pop()
        paragraphs: list[list[str]] = [[]]
        for line in body:
            if line:
                paragraphs[-1].append(line)
            elif paragraphs[-1]:
                paragraphs.append([])
        for para in paragraphs:
            if para:
                out += [indent + "$$", *(indent + p for p in para), indent + "$$", ""]
    return "\n".join(out)


def rewrite(text: str) -> str:
    return _ROLE.sub(_role, _math_blocks(text))


class SphinxToMarkdown(griffe.Extension):
    """Rewrite every docstring once the object tree is complete."""

    def on_object(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None and not obj.is_alias:
            obj.docstring.value = rewrite(obj.docstring.value)
