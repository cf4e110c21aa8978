"""MkDocs hook: links between notebooks that work both on GitHub / in Jupyter and on the site.

A notebook in ``notebooks/`` links its siblings as ``02_decentralized.ipynb`` and the reference
as ``../docs/reference/plumes.md``; on the site a notebook is the page ``tutorials/<name>/``, so
those become ``../02_decentralized/`` and ``../../reference/plumes/``.
"""

from __future__ import annotations

import re

_SIBLING = re.compile(r'href="(?:\./)?([\w-]+)\.ipynb(#[^"]*)?"')
_REFERENCE = re.compile(r'href="\.\./docs/([\w./-]+?)(?:index)?\.md(#[^"]*)?"')


def on_page_content(html: str, page, config, files) -> str:
    if not page.file.src_uri.endswith(".ipynb"):
        return html
    html = _SIBLING.sub(lambda m: f'href="../{m.group(1)}/{m.group(2) or ""}"', html)
    return _REFERENCE.sub(lambda m: f'href="../../{m.group(1)}/{m.group(2) or ""}"', html)
