"""Sphinx configuration of the documentation site (``make docs`` builds it into ``site/``)."""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE / "_ext"))
sys.path.insert(0, str(HERE.parent))  # the checkout's crop_marl, also without an install

import crop_marl  # noqa: E402

project = "crop_marl"
author = "the crop_marl authors"
copyright = "the crop_marl authors"
release = version = crop_marl.__version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "crop_docs",
]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
myst_enable_extensions = ["colon_fence"]
myst_heading_anchors = 3
exclude_patterns = ["_build", "README.md"]
suppress_warnings = ["myst.header"]

autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_class_signature = "separated"
autodoc_default_options = {"exclude-members": "__init__, __new__"}
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True  # "Attributes:" as fields, not as a second entry of each attribute

html_theme = "furo"
html_title = f"crop_marl {release}"
html_static_path: list[str] = []
html_show_sourcelink = False
