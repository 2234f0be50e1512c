"""A small builder for self-contained HTML reports (used by the outdoor and indoor pipelines).

A `HtmlReport` collects headings, paragraphs, key-value tables, JSON blocks and matplotlib
figures; figures are rendered to PNG and embedded as base64 ``data:`` URIs, so the single
``report.html`` file opens anywhere without its directory. Writing goes through
`solargonio._atomic.atomic_write`.

Helpers for the plots both pipelines draw are here too: `normal_map_rgb` (normals to a colour
image) and `needle_figure` (a needle map).
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from solargonio._atomic import atomic_write

__all__ = ["HtmlReport", "figure_to_png", "fixed_layout", "needle_figure", "normal_map_rgb"]

_STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:2em auto;
padding:0 1em;color:#222}
h1{border-bottom:2px solid #ccc;padding-bottom:.2em}
h2{margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:.6em 0}
td,th{border:1px solid #ccc;padding:.25em .6em;text-align:left;vertical-align:top;font-size:.92em}
th{background:#f3f3f3}
figure{margin:1em 0}
figcaption{font-size:.9em;color:#555}
img{max-width:100%}
pre{background:#f7f7f7;padding:.6em;overflow:auto;font-size:.85em}
.warn{color:#a40}
"""


def figure_to_png(fig, dpi: int = 96) -> bytes:
    """Render a matplotlib figure to PNG bytes and close it.

    A figure placed by `fixed_layout` or with a layout engine (``layout="constrained"``) is
    saved as laid out; only one with neither gets ``bbox_inches="tight"``, which draws the
    figure once more to measure it (a quarter of the outdoor report's time).
    """
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    placed = fig in _PLACED or fig.get_layout_engine() is not None
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches=None if placed else "tight")
    plt.close(fig)
    return buf.getvalue()


#: Figures placed by `fixed_layout` (saved as they are: no tight bounding box).
_PLACED: weakref.WeakSet = weakref.WeakSet()


def fixed_layout(
    fig,
    *,
    left: float = 0.55,
    right: float = 0.15,
    bottom: float = 0.5,
    top: float = 0.35,
    wspace: float = 0.25,
    hspace: float = 0.4,
):
    """Place a figure's subplots with fixed margins instead of a layout engine.

    The constrained layout measures every title, tick label and colorbar on each draw: it was
    half of the outdoor report's drawing (1 MP run: report CPU 3.0 -> 1.4 s without it, same
    PNG sizes). Fixed margins do for figures whose labels are known in advance.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        A figure with subplots (and no layout engine, or one to drop).
    left, right, bottom, top : float
        Margins between the subplot grid and the figure's edges [inches].
    wspace, hspace : float
        Gaps between subplots [fraction of the mean axes width / height]
        (`matplotlib.figure.Figure.subplots_adjust`).

    Returns
    -------
    matplotlib.figure.Figure
        ``fig``, which `figure_to_png` saves as placed.
    """
    width, height = fig.get_size_inches()
    fig.set_layout_engine("none")
    fig.subplots_adjust(
        left=left / width,
        right=1.0 - right / width,
        bottom=bottom / height,
        top=1.0 - top / height,
        wspace=wspace,
        hspace=hspace,
    )
    _PLACED.add(fig)
    return fig


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, (list, tuple)) and len(v) <= 6 and all(isinstance(x, (int, float)) for x in v):
        return ", ".join(_fmt(x) for x in v)
    if isinstance(v, (dict, list, tuple)):
        return json.dumps(v, default=str)
    return str(v)


@dataclass
class HtmlReport:
    """Build a single self-contained HTML page.

    Parameters
    ----------
    title : str
        Page title and top heading.

    Examples
    --------
    >>> rep = HtmlReport("run")
    >>> rep.heading("Inputs"); rep.table({"frames": 24})
    >>> html_text = rep.to_html()
    """

    title: str
    _parts: list[str] = field(default_factory=list)

    def heading(self, text: str, level: int = 2) -> None:
        """A section heading (``level`` 2..4)."""
        level = min(max(int(level), 2), 4)
        self._parts.append(f"<h{level}>{html.escape(text)}</h{level}>")

    def paragraph(self, text: str, css_class: str | None = None) -> None:
        """A paragraph of plain text (escaped)."""
        cls = f' class="{html.escape(css_class)}"' if css_class else ""
        self._parts.append(f"<p{cls}>{html.escape(text)}</p>")

    def table(self, rows, header: list[str] | None = None) -> None:
        """A table from a mapping (key, value rows) or a list of rows (lists or dicts)."""
        out = ["<table>"]
        if isinstance(rows, dict):
            for k, v in rows.items():
                out.append(
                    f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(_fmt(v))}</td></tr>"
                )
        else:
            rows = list(rows)
            if rows and isinstance(rows[0], dict) and header is None:
                header = list(rows[0].keys())
            if header:
                out.append(
                    "<tr>" + "".join(f"<th>{html.escape(str(h))}</th>" for h in header) + "</tr>"
                )
            for r in rows:
                cells = [r.get(h, "") for h in header] if isinstance(r, dict) else list(r)
                out.append(
                    "<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in cells) + "</tr>"
                )
        out.append("</table>")
        self._parts.append("".join(out))

    def json_block(self, obj) -> None:
        """A pretty-printed JSON block."""
        text = json.dumps(obj, indent=2, default=str)
        self._parts.append(f"<pre>{html.escape(text)}</pre>")

    def image_png(self, png: bytes, caption: str = "") -> None:
        """Embed PNG bytes as a base64 image."""
        data = base64.b64encode(png).decode("ascii")
        cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
        self._parts.append(
            f'<figure><img alt="{html.escape(caption)}" src="data:image/png;base64,{data}">{cap}</figure>'
        )

    def figure(self, fig, caption: str = "", dpi: int = 96) -> None:
        """Embed a matplotlib figure (rendered to PNG and closed)."""
        self.image_png(figure_to_png(fig, dpi=dpi), caption)

    def to_html(self) -> str:
        """The whole page as a string."""
        body = "\n".join(self._parts)
        t = html.escape(self.title)
        return (
            '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{t}</title><style>{_STYLE}</style></head>\n<body><h1>{t}</h1>\n{body}\n"
            "</body></html>\n"
        )

    def save(self, path: str | os.PathLike) -> Path:
        """Write the page atomically; returns the path."""
        path = Path(path)
        with atomic_write(path) as tmp:
            tmp.write_text(self.to_html(), encoding="utf-8")
        return path


def normal_map_rgb(normals) -> np.ndarray:
    """Normals (H, W, 3), camera frame, to an RGB image in [0, 1]: ``(n + 1)/2``, grey where NaN."""
    n = np.asarray(normals, dtype=np.float32)
    rgb = 0.5 * (n + 1.0)
    bad = ~np.all(np.isfinite(n), axis=-1)
    rgb[bad] = 0.5
    return np.clip(rgb, 0.0, 1.0)


def needle_figure(normals, step: int | None = None, title: str = "needle map", background=None):
    """A matplotlib figure of a needle map: each arrow is the normal's image-plane part (x, y).

    Parameters
    ----------
    normals : (H, W, 3) float
        Unit normals, OpenCV camera frame (x right, y down), NaN unknown.
    step : int, optional
        Sampling step [pixels]; default about 32 needles across.
    background : (H, W) or (H, W, 3) array, optional
        Image drawn underneath.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    n = np.asarray(normals, dtype=np.float32)
    H, W, _ = n.shape
    step = step or max(1, max(H, W) // 32)
    ys, xs = np.mgrid[step // 2 : H : step, step // 2 : W : step]
    sub = n[ys, xs]
    ok = np.all(np.isfinite(sub), axis=-1)
    fig, ax = plt.subplots(figsize=(6, 6 * H / max(W, 1)))
    fixed_layout(fig, left=0.05, right=0.05, bottom=0.05, top=0.3)
    if background is not None:
        ax.imshow(background, cmap="gray", interpolation="nearest")
    else:
        ax.imshow(np.where(np.all(np.isfinite(n), -1), 1.0, 0.85), cmap="gray", vmin=0, vmax=1)
    ax.quiver(
        xs[ok],
        ys[ok],
        sub[..., 0][ok],
        sub[..., 1][ok],
        angles="xy",
        scale_units="xy",
        scale=1.0 / (0.9 * step),
        color="tab:red",
        width=0.003,
    )
    ax.set_title(title)
    ax.set_axis_off()
    return fig
