"""somlab: Self Other-Modeling (Raileanu et al., ICML 2018) as a research platform."""

from __future__ import annotations

__version__ = "0.1.0"


def load_run(run_id: str, device: str = "cpu"):
    """The config and trained networks of an MLflow run (see :func:`somlab.tracking.load_run`)."""
    from somlab.tracking import load_run as _load

    return _load(run_id, device=device)


__all__ = ["load_run", "__version__"]
