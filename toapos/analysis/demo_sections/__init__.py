"""Sections of the ``toapos demo`` report, one module each with ``add_section(report, ctx)``.

The demo (:mod:`toapos.analysis.demo`) calls them in the order of ``demo.SECTIONS``: errors,
mixtures, positioning, tracking; a missing module is skipped.
"""
