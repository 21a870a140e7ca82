"""Griffe extension for the docs build: load folders of ``toolbox`` that have no ``__init__.py``.

Griffe, by design, skips a folder without an ``__init__.py`` inside a regular package, so
``toolbox.belief`` and ``toolbox.dynamics`` (PEP 420 namespace folders today) would not be found
by mkdocstrings. This extension attaches such folders to the ``toolbox`` package as namespace
subpackages and visits their modules statically (nothing is imported). It does nothing for a
folder that has an ``__init__.py``, so it becomes a no-op once the packages gain one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import griffe


class NamespaceSubpackages(griffe.Extension):
    """Attach ``toolbox/<folder>/*.py`` for folders without ``__init__.py``."""

    def __init__(self, package: str = "toolbox") -> None:
        super().__init__()
        self.package = package

    def on_package(self, *, pkg: griffe.Module, loader: griffe.GriffeLoader, **kwargs: Any) -> None:
        if pkg.path != self.package or pkg.filepath is None or isinstance(pkg.filepath, list):
            return
        root = Path(pkg.filepath).parent
        for folder in sorted(p for p in root.iterdir() if p.is_dir()):
            modules = sorted(f for f in folder.glob("*.py") if "." not in f.stem)
            if (folder / "__init__.py").exists() or not modules or folder.name in pkg.members:
                continue
            namespace = griffe.Module(folder.name, filepath=[folder], parent=pkg)
            pkg.set_member(folder.name, namespace)
            for path in modules:
                module = griffe.visit(
                    path.stem,
                    filepath=path,
                    code=path.read_text(encoding="utf-8"),
                    extensions=loader.extensions,
                    parent=namespace,
                    docstring_parser=loader.docstring_parser,
                    docstring_options=loader.docstring_options,
                    lines_collection=loader.lines_collection,
                    modules_collection=loader.modules_collection,
                )
                namespace.set_member(path.stem, module)
