"""TouchWalker study analysis (issue 18): reads a recording's study tables and task marks and writes the
paper's tests and box plots as a report. `touchwalker-study analyze RECORDING --out DIR`; see
docs/study-analysis.md.
"""

__version__ = "0.1.0"
