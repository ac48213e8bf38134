"""Sphinx configuration of the wmr-mpc documentation (``sphinx-build -W --keep-going docs <out>``)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import matplotlib

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))  # document this checkout's packages, whatever else is installed
sys.path.insert(0, str(DOCS / "_ext"))
os.environ.setdefault("MPLBACKEND", "Agg")
matplotlib.use("Agg")

project = "wmr-mpc"
author = "the wmr-mpc developers"
copyright = "the wmr-mpc developers"
release = version = "0.1.0"

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "numpydoc",
    "myst_parser",
    "sphinx_gallery.gen_gallery",
    "wmr_docs",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "measurements.md",
                    "auto_examples/*.ipynb", "auto_examples/**/*.ipynb",
                    "auto_examples/*.py", "auto_examples/**/*.py", "auto_examples/*.zip", "**/*.codeobj.json"]
templates_path = ["_templates"]

# every cross-reference of the project must resolve (wmr_docs leaves numpy's, casadi's, Python's as text)
nitpicky = True
suppress_warnings = ["config.cache"]  # the gallery's settings hold functions, which Sphinx cannot pickle

# autodoc / autosummary / numpydoc
autosummary_generate = True
autosummary_imported_members = True
autodoc_default_options = {"member-order": "bysource"}
autodoc_typehints = "signature"
autodoc_inherit_docstrings = True
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_attributes_as_param_list = True

# markdown pages
myst_enable_extensions = ["colon_fence", "deflist"]
myst_heading_anchors = 3

# the gallery: every script of examples/ executed at build time, its figures shown
sphinx_gallery_conf = {
    "examples_dirs": [str(ROOT / "examples")],
    "gallery_dirs": ["auto_examples"],
    "filename_pattern": r".*\.py$",
    "ignore_pattern": r"__init__\.py",
    "download_all_examples": False,
    "remove_config_comments": True,
    "abort_on_example_error": True,
    "plot_gallery": "True",
    "within_subsection_order": "FileNameSortKey",
    "matplotlib_animations": False,
    "image_scrapers": ("matplotlib",),
    "reset_modules": ("matplotlib",),
    "show_memory": False,
    "capture_repr": (),
    "min_reported_time": 10**9,
    "write_computation_times": False,
}

html_theme = "furo"
html_title = "wmr-mpc"
html_static_path: list[str] = []
html_show_sourcelink = False
html_copy_source = False
