"""mkdocs hooks: the configuration reference is generated from snnctl's typed schemas when the
site is built (the page holds a marker where the tables go)."""

from __future__ import annotations

from typing import Any

MARKER = "<!-- configuration reference: generated -->"
"""Where the generated tables go in ``configuration.md``."""


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    if MARKER not in markdown:
        return markdown
    from snnctl.cli.reference import config_reference

    return markdown.replace(MARKER, config_reference())
