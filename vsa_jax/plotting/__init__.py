"""Figures of the experiments, one module per domain (brachiation, reaching, hopper,
learning). Everything uses matplotlib's non-interactive Agg backend and writes PNG."""

import matplotlib

matplotlib.use("Agg")


def save_figure(fig, path, dpi: int = 110):
    """Lay out, write ``fig`` as a PNG at ``path``, close it (figures are written, not
    kept: experiments make many) and return the path."""
    from pathlib import Path

    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(Path(path), dpi=dpi)
    plt.close(fig)
    return Path(path)
