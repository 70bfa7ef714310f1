"""Matplotlib figures as Dagster metadata: an inline base64 PNG in Markdown, plus the file path."""

from __future__ import annotations

import base64
import io
from typing import Any

import dagster as dg
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def figure_png(fig: "plt.Figure", dpi: int = 80) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buffer.getvalue()


def plot_metadata(fig: "plt.Figure", name: str, store: Any = None) -> dict[str, dg.MetadataValue]:
    """Metadata entries for a figure: `plot/<name>` (Markdown image) and, if `store` is given,
    `plot/<name>_path` pointing at the PNG saved under the store's artifacts folder."""
    png = figure_png(fig)
    encoded = base64.b64encode(png).decode()
    out = {f"plot/{name}": dg.MetadataValue.md(f"![{name}](data:image/png;base64,{encoded})")}
    if store is not None:
        out[f"plot/{name}_path"] = dg.MetadataValue.path(str(store.write_artifact(f"{name}.png", png)))
    return out
