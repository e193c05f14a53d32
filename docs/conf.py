"""Sphinx configuration of the sb3-memo docs (MyST Markdown pages, autodoc API, furo theme)."""

import os
import sys

sys.path.insert(0, os.path.abspath(".."))  # the package, also without an install

from sb3_memo.version import __version__

project = "sb3-memo"
author = "sb3-memo contributors"
copyright = "2026, sb3-memo contributors"
version = release = __version__

extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.viewcode"]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build"]

# Docstrings use reST field lists (``:param x:``), as in Stable-Baselines3, so napoleon is not needed.
autodoc_member_order = "bysource"
autodoc_default_options = {"members": True, "show-inheritance": True}

myst_heading_anchors = 3

# Nitpicky: every cross-reference must resolve, so a broken ``sb3_memo.*`` reference fails the ``-W`` build.
nitpicky = True
# The docs build offline (no intersphinx), so references to other packages' objects, which autodoc writes
# for annotations and inherited signatures, cannot resolve: they stay plain text. Only those are ignored
# (the dependencies, and the standard library by qualified name, ``typing`` included), never ``sb3_memo``.
_DEPENDENCIES = "stable_baselines3|sb3_contrib|gymnasium|torch|th|numpy|np|optuna|rl_zoo3|rich|matplotlib"
_STDLIB = "|".join(sorted(sys.stdlib_module_names))
nitpick_ignore_regex = [
    (r"py:.*", rf"(?:{_DEPENDENCIES})(?:\..+)?"),
    (r"py:.*", rf"(?:{_STDLIB})\..+"),
]

html_theme = "furo"
html_title = f"sb3-memo {release}"
