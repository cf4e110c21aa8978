"""MkDocs hooks for the tutorials (``docs/tutorials`` is a link to ``notebooks/``).

* ``on_config``: the "Tutorials" section of the nav lists every notebook, in file-name order:
  the titled entries of ``mkdocs.yml`` where given, any other notebook by its own title (its
  first heading), so a new notebook appears without editing ``mkdocs.yml``.
* ``on_page_content``: links between notebooks that work on GitHub / in Jupyter also work on
  the site. A notebook links its siblings as ``02_decentralized.ipynb`` and the reference as
  ``../docs/reference/plumes.md``; on the site a notebook is the page ``tutorials/<name>/``, so
  those become ``../02_decentralized/`` and ``../../reference/plumes/``.
"""

from __future__ import annotations

import re
from pathlib import Path

_SECTION = "Tutorials"
_SIBLING = re.compile(r'href="(?:\./)?([\w-]+)\.ipynb(#[^"]*)?"')
_REFERENCE = re.compile(r'href="\.\./docs/([\w./-]+?)(?:index)?\.md(#[^"]*)?"')


def _entry_path(entry) -> str | None:
    if isinstance(entry, str):
        return entry
    if isinstance(entry, dict) and len(entry) == 1:
        value = next(iter(entry.values()))
        return value if isinstance(value, str) else None
    return None


def on_config(config):
    folder = Path(config["docs_dir"]) / "tutorials"
    for item in config["nav"] or []:
        if not (isinstance(item, dict) and isinstance(item.get(_SECTION), list)):
            continue
        listed = {_entry_path(e): e for e in item[_SECTION]}
        found = sorted(f"tutorials/{p.name}" for p in folder.glob("*.ipynb"))
        item[_SECTION] = [listed.get(path, path) for path in found]
        item[_SECTION] += [e for p, e in listed.items() if p not in found]  # let mkdocs report
    return config


def on_page_content(html: str, page, config, files) -> str:
    if not page.file.src_uri.endswith(".ipynb"):
        return html
    html = _SIBLING.sub(lambda m: f'href="../{m.group(1)}/{m.group(2) or ""}"', html)
    return _REFERENCE.sub(lambda m: f'href="../../{m.group(1)}/{m.group(2) or ""}"', html)
