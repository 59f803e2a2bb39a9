"""Figures of the experiments, one module per domain (brachiation, reaching, hopper,
learning). Importing them leaves matplotlib's backend alone (notebooks keep their inline
backend; ``vsa-bench`` selects the non-interactive Agg backend for its own process).
Figures are written atomically in the format their file name's suffix names (PNG for the
experiments)."""


def save_figure(fig, path, dpi: int = 110):
    """Lay out, write ``fig`` at ``path`` (format from the suffix, e.g. ``.png``, ``.pdf``)
    atomically, close it (figures are written, not kept: experiments make many) and return
    the path."""
    from pathlib import Path

    import matplotlib.pyplot as plt

    from ..io import atomic_open

    path = Path(path)
    try:
        fig.tight_layout()
        # A file object carries no name, so matplotlib needs the format spelled out.
        with atomic_open(path, "wb") as f:
            fig.savefig(f, dpi=dpi, format=path.suffix[1:] or None)
    finally:
        plt.close(fig)
    return path
