"""Procedural chair and table library: parametric, seeded, written as object folders.

`python -m scenegen.library generate|check|catalogue --help`; see docs/objects.md.
"""
LIBRARY_VERSION = "1.0"
