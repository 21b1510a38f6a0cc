"""``python -m roacompare.tables``: the paper's tables and figures as CSV, for every estimator.

The command line lives in :mod:`roacompare.pipeline.cli`; this module is its entry point.
"""

from .pipeline.cli import main

__all__ = ["main"]

if __name__ == "__main__":
    raise SystemExit(main())
