"""Tests of the HTML report builder: self-contained page, escaped text, decodable images."""

from __future__ import annotations

import base64
import io
import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from PIL import Image
from solargonio.report import HtmlReport, needle_figure, normal_map_rgb


def test_report_is_self_contained_and_escaped(tmp_path):
    rep = HtmlReport("run <1>")
    rep.heading("Inputs")
    rep.table({"frames": 24, "note": "a<b"})
    rep.table([{"method": "thesis", "mae_deg": 2.5}, {"method": "lsq", "mae_deg": 1.25}])
    fig, ax = plt.subplots(figsize=(2, 1))
    ax.plot([0, 1], [0, 1])
    rep.figure(fig, caption="line")
    rep.json_block({"k": [1, 2]})
    out = rep.save(tmp_path / "report.html")
    text = out.read_text()
    assert "run &lt;1&gt;" in text and "a&lt;b" in text and "<b" not in text.replace("<body", "")
    assert "2.5" in text and "1.25" in text
    # No external references: every image is an inline data URI that decodes to a PNG.
    assert not re.search(r'src="(?!data:)', text)
    uris = re.findall(r'src="data:image/png;base64,([^"]+)"', text)
    assert len(uris) == 1
    img = Image.open(io.BytesIO(base64.b64decode(uris[0])))
    assert img.format == "PNG" and img.size[0] > 50
    assert not list(tmp_path.glob(".*"))  # no temporary file left beside it


def test_normal_map_rgb_and_needles():
    n = np.zeros((8, 10, 3), np.float32)
    n[..., 2] = -1.0
    n[0, 0] = np.nan
    rgb = normal_map_rgb(n)
    np.testing.assert_allclose(rgb[1, 1], [0.5, 0.5, 0.0])
    np.testing.assert_allclose(rgb[0, 0], [0.5, 0.5, 0.5])
    fig = needle_figure(n, step=2)
    assert len(fig.axes) == 1
    plt.close(fig)
