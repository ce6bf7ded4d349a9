"""The benchmark areas behind ``benchmarks/run.py``: one module per area, each a set of
``case_*`` functions that return one JSON row."""
