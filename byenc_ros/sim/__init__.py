"""pybullet simulator of exploration trials with ground truth (optional: needs the `sim` extra, pybullet).

The method core never imports this subpackage; `simulate`, the tests and the benchmarks do.
"""
