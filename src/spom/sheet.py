"""The errors a person should look at first: the most confident wrong answers of an evaluation,
as an HTML page (self-contained: thumbnails inline) and a PNG contact sheet, each showing the
before and after images side by side with the instruction, the label, the failure mode and
P(success) (and, for an MLLM judge, its answer).
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from spom.atomic import atomic_write_bytes
from spom.data.images import load_rgb

THUMB = 128  # pixels a side of each image on the sheet
COLUMNS = 4


def hardest_errors(labels, probs, threshold: float, k: int) -> list[int]:
    """Indices of the k wrong answers farthest from the threshold (most confident first)."""
    probs = np.asarray(probs, dtype=np.float64)
    wrong = [i for i, y in enumerate(labels) if y is not None and (probs[i] >= threshold) != bool(y)]
    return sorted(wrong, key=lambda i: (-abs(probs[i] - threshold), i))[:k]


def _thumb(image) -> Image.Image:
    im = Image.fromarray(load_rgb(image))
    scale = THUMB / max(im.size)  # up or down: small robot frames are shown at a size to look at
    im = im.resize((max(1, round(im.width * scale)), max(1, round(im.height * scale))), Image.BICUBIC)
    canvas = Image.new("RGB", (THUMB, THUMB), "gray")
    canvas.paste(im, ((THUMB - im.width) // 2, (THUMB - im.height) // 2))
    return canvas


def _caption(e, p: float) -> list[str]:
    truth = "success" if e.label else (e.failure_mode or "failure")
    return [e.instruction[:40], f"label {truth}", f"P(success) {p:.3f}"]


def _png(rows: list[tuple], path: Path) -> None:
    line = 12
    cell_w, cell_h = 2 * THUMB + 8, THUMB + 4 * line + 8
    cols = min(COLUMNS, max(1, len(rows)))
    sheet = Image.new("RGB", (cols * cell_w, max(1, -(-len(rows) // cols)) * cell_h), "white")
    draw = ImageDraw.Draw(sheet)
    for n, (before, after, text) in enumerate(rows):
        x, y = (n % cols) * cell_w, (n // cols) * cell_h
        sheet.paste(before, (x + 2, y + 2))
        sheet.paste(after, (x + THUMB + 6, y + 2))
        for j, t in enumerate(text):
            draw.text((x + 4, y + THUMB + 6 + j * line), t, fill="black")
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    atomic_write_bytes(path, buf.getvalue())


def _data_url(im: Image.Image) -> str:
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def write_error_sheet(episodes, probs, threshold: float, stem: Path, k: int = 24,
                      answers: list[str] | None = None) -> dict:
    """stem_errors.html and stem_errors.png for the k most confident errors; returns what the
    report records of them."""
    stem = Path(stem)
    idx = hardest_errors([e.label for e in episodes], probs, threshold, k)
    n_wrong = len(hardest_errors([e.label for e in episodes], probs, threshold, len(episodes)))
    rows, cells = [], []
    for i in idx:
        e, p = episodes[i], float(probs[i])
        before, after = _thumb(e.before), _thumb(e.after)
        rows.append((before, after, _caption(e, p)))
        answer = f"<td>{html.escape(answers[i] or '(no answer)')}</td>" if answers is not None else ""
        cells.append(f"<tr><td>{html.escape(e.id)}</td><td><img src='{_data_url(before)}'></td>"
                     f"<td><img src='{_data_url(after)}'></td><td>{html.escape(e.instruction)}</td>"
                     f"<td>{'success' if e.label else 'failure'}</td><td>{html.escape(e.failure_mode or '')}</td>"
                     f"<td>{p:.3f}</td>{answer}</tr>")
    head = "<th>answer</th>" if answers is not None else ""
    page = (f"<!doctype html><meta charset='utf-8'><title>{html.escape(stem.name)}: hardest errors</title>"
            f"<h1>{len(idx)} most confident errors of {n_wrong} (threshold {threshold:.3f})</h1>"
            "<table border='1' cellpadding='4'><tr><th>episode</th><th>before</th><th>after</th>"
            f"<th>instruction</th><th>label</th><th>failure mode</th><th>P(success)</th>{head}</tr>"
            + "".join(cells) + "</table>")
    html_path, png_path = stem.with_name(f"{stem.name}_errors.html"), stem.with_name(f"{stem.name}_errors.png")
    atomic_write_bytes(html_path, page.encode())
    _png(rows, png_path)
    return {"html": str(html_path), "png": str(png_path), "errors": n_wrong, "shown": len(idx),
            "episodes": [episodes[i].id for i in idx]}
