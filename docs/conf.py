"""Sphinx configuration of the roacompare documentation.

Build: ``.venv/bin/sphinx-build -W -b html docs docs/_build/html`` (CI builds it the same
way, warnings as errors). Nothing here reaches the network: no intersphinx mapping.
"""

import roacompare

project = "roacompare"
author = "The roacompare developers"
copyright = "2026, The roacompare developers (MIT License)"
release = roacompare.__version__
version = ".".join(release.split(".")[:2])

extensions = [
    "sphinx.ext.autodoc",
    "numpydoc",
    "myst_parser",
]

source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
# x' and theta' are derivatives, not quotes
smartquotes = False

# Markdown: heading anchors for links such as ../getting_started.md#vocabulary
myst_heading_anchors = 3
myst_enable_extensions = ["colon_fence", "deflist"]

# API reference: members in source order; numpydoc renders the sections, the class
# members are listed by autodoc itself (numpydoc's own tables would need autosummary)
autodoc_member_order = "bysource"
autodoc_typehints = "none"
autodoc_default_options = {"members": True, "show-inheritance": True}
numpydoc_show_class_members = False
numpydoc_xref_param_type = False

html_theme = "pydata_sphinx_theme"
html_title = f"roacompare {release}"
html_theme_options = {
    "navigation_depth": 2,
    "show_toc_level": 2,
    "navbar_align": "left",
}
html_static_path = []
