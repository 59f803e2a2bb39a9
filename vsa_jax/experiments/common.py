"""Shared plumbing of the experiments: JSON result files, comparison tables and the record
of the machine a run ran on."""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .. import xla_tuning
from ..io import write_text


def to_jsonable(obj: Any) -> Any:
    """Convert numpy/JAX scalars and arrays (nested in dicts/lists) to plain JSON types."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):
        return to_jsonable(np.asarray(obj).tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(out_dir: Path, name: str, data: dict) -> Path:
    """Write ``data`` (numpy values converted) to ``out_dir/name.json`` atomically, so a
    reader or an interrupted run never sees a partial file; returns the path."""
    return write_text(Path(out_dir) / f"{name}.json", json.dumps(to_jsonable(data), indent=2) + "\n")


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        a = abs(float(v))
        if a != 0 and (a < 1e-3 or a >= 1e5):
            return f"{float(v):.3e}"
        return f"{float(v):.4g}"
    return str(v)


def comparison_table(rows: Sequence[Sequence], header: Sequence[str] = ("quantity", "ours", "thesis")) -> str:
    """A plain-text table; each row is (label, ours, thesis[, more...])."""
    cells = [list(map(str, header))] + [[_fmt(c) if i else str(c) for i, c in enumerate(r)] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    line = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))  # noqa: E731
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]])


def machine_record() -> dict:
    """What a run's compiled programs depend on besides the code: the JAX version, the CPU
    (model, cores and vector extensions, from /proc/cpuinfo where there is one) and the XLA
    flags and options in effect."""
    cpuinfo = Path("/proc/cpuinfo")
    lines = cpuinfo.read_text().splitlines() if cpuinfo.exists() else []

    def field(key: str) -> str:
        return next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith(key)), "")

    flags = field("flags").split()
    return {"jax": importlib.metadata.version("jax"), "jaxlib": importlib.metadata.version("jaxlib"),
            "cpu": field("model name") or platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
            "cpu_vector_extensions": [f for f in ("avx", "avx2", "fma", "avx512f") if f in flags],
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "xla_tuning": xla_tuning.status()}
