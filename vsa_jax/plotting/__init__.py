"""Figures of the experiments, one module per domain (brachiation, reaching, hopper,
learning). Everything uses matplotlib's non-interactive Agg backend and writes PNG."""

import matplotlib

matplotlib.use("Agg")
