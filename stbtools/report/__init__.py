"""Batch evaluation reports: ``stbtools report RESULTS OUT [--baseline OTHER]``.

:func:`~stbtools.report.assemble.assemble` reads a results folder (any tree of stbtools outputs,
each with its ``manifest.json``) into one JSON-ready dict, recomputing every number from the
per-sample files; :mod:`~stbtools.report.plots` draws the distributions and the renders of the
best and worst samples; :func:`~stbtools.report.write.write_report` writes ``report.json``,
``report.md`` and ``index.html`` (Jinja2 templates in the top-level ``templates/`` folder).
"""

from stbtools.report.write import write_report

__all__ = ["write_report"]
