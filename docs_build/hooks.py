"""mkdocs hooks of the documentation site (``hooks:`` in mkdocs.yml).

The nav names pages that other branches add (a MuJoCo tutorial, the cluster how-to, ...).
An entry whose file is not in ``docs/`` yet is dropped from the nav, with an INFO line, so
``mkdocs build --strict`` passes before and after the page lands; a link to such a page from
another page would still fail the strict build.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

log = logging.getLogger("mkdocs.hooks.nav")


def _present(entry: Any, docs_dir: Path) -> Any:
    """``entry`` without the pages that are not in ``docs_dir`` (None when nothing is left)."""
    if isinstance(entry, str):
        if entry.startswith(("http://", "https://")) or (docs_dir / entry).is_file():
            return entry
        log.info("nav: %s is not in docs/ (yet): left out of the nav", entry)
        return None
    if isinstance(entry, dict):
        kept = {title: _present(value, docs_dir) for title, value in entry.items()}
        kept = {title: value for title, value in kept.items() if value is not None}
        return kept or None
    if isinstance(entry, list):
        kept = [value for value in (_present(item, docs_dir) for item in entry) if value is not None]
        return kept or None
    return entry


def on_config(config: Any) -> Any:
    if config.nav is not None:
        config.nav = _present(config.nav, Path(config.docs_dir)) or []
    return config
