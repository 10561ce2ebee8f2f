"""The exact solvers as they were before the self-checking rewrite (commit bcd1838), kept verbatim (imports
adjusted) so that ``benchmarks/tabular.py`` can measure old and new side by side in one run.
Not used by the package."""
