"""A griffe extension (mkdocs.yml, mkdocstrings ``extensions:``): the docstrings' Sphinx roles
(``:func:`name```, ``:class:`~pkg.mod.Name```) rendered as code spans, as a reader of the
source reads them (a ``~`` keeps the last dotted part)."""

from __future__ import annotations

import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:func|class|meth|data|attr|mod|obj|exc):`(~?)([^`]+)`")


def _code(match: re.Match) -> str:
    tilde, name = match.groups()
    return f"`{name.rsplit('.', 1)[-1] if tilde else name}`"


class SphinxRoles(griffe.Extension):
    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(_code, obj.docstring.value)
