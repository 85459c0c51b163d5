"""``v2x-ahd-benchmark``: every fusion method trained and evaluated, Tables 2-4, Fig. 6 and the
robustness study written to docs/results.md / docs/results.json (see ``cli.py``)."""
