"""toapos: timing-based radio positioning with realistic, non-Gaussian NLOS errors.

The curated public API; see DESIGN.md section 5.
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
