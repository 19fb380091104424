"""`spom bench`: the paper's tables on any dataset (docs/bench.md). A table (tables.py) is rows,
each a model (a preset + ablation overrides) or a baseline; the runner (runner.py) runs every
(row, seed) cell on the dataset's fixed splits, keeping finished cells so a rerun resumes; stats.py
holds the paired statistics and report.py writes the Markdown, CSV, JSON and PNG.

Importing the package loads no model and reads no file."""
