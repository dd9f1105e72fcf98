"""Shared helpers of the benchmarks: machine facts, tables, JSON output."""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path


def machine() -> dict:
    info = {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count(),
            "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    try:
        import pyopencl as cl

        info["opencl"] = [f"{p.name} {p.version} / {d.name}" for p in cl.get_platforms() for d in p.get_devices()]
    except Exception as e:  # benchmarks still run on the NumPy backend
        info["opencl"] = f"unavailable: {e}"
    return info


def data_cache() -> Path:
    """Where the benchmarks keep their downloads: ``$AAMTRACK_DATA``, else ``~/.cache/aamtrack-data``."""
    return Path(os.environ.get("AAMTRACK_DATA", Path.home() / ".cache" / "aamtrack-data"))


def table(headers, rows) -> str:
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(headers)]
    line = "| " + " | ".join(str(h).ljust(w) for h, w in zip(headers, widths)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    body = ["| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths)) + " |" for r in rows]
    return "\n".join([line, sep, *body])


def write_json(name: str, data: dict, out_dir=None) -> Path:
    d = Path(out_dir or Path(__file__).parent / "results")
    d.mkdir(parents=True, exist_ok=True)
    p = d / f"{name}.json"
    p.write_text(json.dumps({"machine": machine(), **data}, indent=2, default=float))
    return p
