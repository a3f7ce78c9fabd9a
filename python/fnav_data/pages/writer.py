"""A self-contained HTML page, ``DIR/index.html`` with its images in ``DIR/images/``: what
``fnav-data view`` (a dataset) and ``fnav-train report`` (a run) write.

It opens from the file system in any browser and asks nothing of the network: the styles and
the script are inline, the images are files beside the page, and a Content-Security-Policy
forbids every other source. Episodes are cards whose figures are ``data-`` attributes; the
controls above them (:func:`controls`) filter and sort them with the page's own few lines of
script, without a server.

>>> page = Page("out/view", "dataset datasets/mix")                       # doctest: +SKIP
>>> strip = page.strip(frames, ["MOVE_FORWARD", "STOP"], "episode-7")      # doctest: +SKIP
>>> page.section("Episodes", card({"outcome": "solved"}, strip)); page.write()  # doctest: +SKIP
"""

from __future__ import annotations

import html
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from fnav_data.errors import OptionError

PAGE = "index.html"
IMAGES = "images"
_TEMPORARY = f".{PAGE}.tmp"
_OWN = {PAGE, IMAGES, _TEMPORARY}  # what a page's directory holds
#: Frames are shown this many pixels high (small ones enlarged by a whole factor, so pixels stay sharp).
FRAME_HEIGHT = 96
#: Frames per row of a strip's sprite sheet (one image file per strip, whatever its length).
SPRITE_COLUMNS = 16

# Nothing but this page's own inline style and script, and images from the file system.
_POLICY = "default-src 'none'; img-src 'self' file: data:; style-src 'unsafe-inline'; script-src 'unsafe-inline'"

_STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 0; color: #1d1d1f; background: #f5f5f7; }
header.page { padding: 16px 24px; background: #fff; border-bottom: 1px solid #ddd; }
header.page h1 { margin: 0; font-size: 20px; } header.page p { margin: 4px 0 0; color: #555; }
main { padding: 8px 24px 32px; }
section { margin-top: 20px; } h2 { font-size: 17px; margin: 0 0 8px; } h3 { font-size: 15px; margin: 12px 0 6px; }
table { border-collapse: collapse; background: #fff; margin: 4px 0 8px; }
th, td { border: 1px solid #ddd; padding: 3px 8px; } th { background: #eef; text-align: left; }
td.number { text-align: right; font-variant-numeric: tabular-nums; }
.side-by-side { display: flex; flex-wrap: wrap; gap: 16px; align-items: flex-start; }
.side-by-side > div { flex: 1 1 440px; min-width: 0; overflow-x: auto; } h4 { font-size: 14px; margin: 6px 0 4px; }
img.curves { width: 100%; max-width: 760px; }
dl.facts { display: grid; grid-template-columns: max-content auto; gap: 2px 12px; margin: 4px 0; }
dl.facts dt { color: #555; } dl.facts dd { margin: 0; overflow-wrap: anywhere; }
.controls { position: sticky; top: 0; z-index: 1; background: #f5f5f7; padding: 8px 0;
            display: flex; flex-wrap: wrap; gap: 12px; align-items: center; }
.cards { display: grid; grid-template-columns: repeat(auto-fill, minmax(560px, 1fr)); gap: 12px; }
.card { background: #fff; border: 1px solid #ddd; border-left: 5px solid #999; border-radius: 4px;
        padding: 8px 12px; min-width: 0; content-visibility: auto; contain-intrinsic-size: auto 640px; }
.card[data-outcome="solved"] { border-left-color: #2a9d4b; }
.card[data-outcome="failed"] { border-left-color: #d1453b; }
.card h3 { margin: 0 0 6px; } .card .body { display: flex; gap: 12px; align-items: flex-start; }
.card img.map { max-width: 45%; height: auto; image-rendering: pixelated; }
.instruction { font-style: italic; margin: 0 0 6px; }
.strip { display: flex; flex-wrap: wrap; gap: 3px; margin-top: 8px; }
.frame { margin: 0; text-align: center; font-size: 9px; }
.frame img { display: block; object-fit: none; object-position: 0 0; image-rendering: pixelated; }
.frame figcaption { overflow: hidden; white-space: nowrap; text-overflow: ellipsis; }
.scroll { overflow-x: auto; } .card table { font-size: 12px; }
.problem { background: #fde8e6; border: 1px solid #d1453b; color: #8a1c13; padding: 6px 10px; margin: 6px 0;
           white-space: pre-wrap; }
.tokens { font: 12px/1.7 ui-monospace, monospace; white-space: pre-wrap; word-break: break-all; }
.tokens span { border: 1px solid #ccd; border-radius: 3px; margin: 0 1px; padding: 0 2px; }
.tokens span.special { background: #eef; } .tokens span.image { background: #efe; }
.tokens span.label { background: #fec; border-color: #d90; font-weight: bold; }
.solved { color: #2a9d4b; } .failed { color: #d1453b; }
[hidden] { display: none !important; }
"""

# Filters keep the cards whose data-KEY equals every chosen value; the sort orders by a numeric
# data-KEY ("-KEY": descending), ties by their written order.
_SCRIPT = """
document.querySelectorAll('.controls').forEach(function (controls) {
  var box = document.getElementById(controls.dataset.for);
  var cards = Array.prototype.slice.call(box.children);
  function number(card, key) { var v = parseFloat(card.dataset[key]); return isNaN(v) ? Infinity : v; }
  function update() {
    var shown = 0;
    var filters = controls.querySelectorAll('select[data-filter]');
    cards.forEach(function (card) {
      var keep = true;
      filters.forEach(function (f) { if (f.value && card.dataset[f.dataset.filter] !== f.value) keep = false; });
      card.hidden = !keep;
      if (keep) shown++;
    });
    var sort = controls.querySelector('select[data-sort]');
    if (sort) {
      var key = sort.value.replace(/^-/, ''), sign = sort.value.charAt(0) === '-' ? -1 : 1;
      cards.slice().sort(function (a, b) {
        return sign * (number(a, key) - number(b, key)) || number(a, 'order') - number(b, 'order');
      }).forEach(function (card) { box.appendChild(card); });
    }
    controls.querySelector('.shown').textContent = shown + ' of ' + cards.length + ' shown';
  }
  controls.addEventListener('change', update);
  update();
});
"""


def esc(value: object) -> str:
    """Text (or a number) as HTML."""
    return html.escape(str(value), quote=True)


def _attributes(values: Mapping[str, object]) -> str:
    return "".join(f' {name}="{esc(value)}"' for name, value in values.items() if value is not None)


def table(header: Sequence[str], rows: Iterable[Sequence[object]], *, row_data: Sequence[Mapping] | None = None,
          data: Mapping[str, object] | None = None, text_columns: int = 1, css: str | None = None) -> str:
    """A table; the cells after the first ``text_columns`` are right-aligned figures. ``data``:
    the table's ``data-`` attributes, ``row_data`` each row's (e.g. ``{"agent": "random"}``)."""
    own = {"class": css, **{f"data-{key}": value for key, value in (data or {}).items()}}
    lines = [f"<table{_attributes(own)}><thead><tr>" + "".join(f"<th>{esc(h)}</th>" for h in header)
             + "</tr></thead><tbody>"]
    for k, row in enumerate(rows):
        marks = {f"data-{key}": value for key, value in (row_data[k] if row_data else {}).items()}
        cells = "".join(f"<td>{esc(cell)}</td>" if c < text_columns else f'<td class="number">{esc(cell)}</td>'
                        for c, cell in enumerate(row))
        lines.append(f"<tr{_attributes(marks)}>{cells}</tr>")
    return "".join(lines) + "</tbody></table>"


def facts(items: Iterable[tuple[str, object]]) -> str:
    """Name-value pairs, one to a line."""
    return '<dl class="facts">' + "".join(f"<dt>{esc(k)}</dt><dd>{esc(v)}</dd>" for k, v in items) + "</dl>"


def problem(message: str) -> str:
    """An error, as the page shows it (``class="problem"``)."""
    return f'<div class="problem">{esc(message)}</div>'


def card(data: Mapping[str, object], body: str) -> str:
    """One episode's card; ``data`` becomes its ``data-`` attributes, which the controls filter
    and sort by."""
    return f'<article class="card"{_attributes({f"data-{k}": v for k, v in data.items()})}>{body}</article>'


def controls(target: str, filters: Sequence[tuple[str, str, Sequence[tuple[str, str]]]],
             sorts: Sequence[tuple[str, str]] = ()) -> str:
    """Filter and sort controls for the cards inside the element ``id=target``. ``filters``:
    ``(data key, label, [(value, text), ...])``, "all" added first; ``sorts``: ``(data key, text)``,
    ``-key`` for descending."""
    parts = []
    for key, label, options in filters:
        choices = '<option value="">all</option>' + "".join(
            f'<option value="{esc(value)}">{esc(text)}</option>' for value, text in options)
        parts.append(f'<label>{esc(label)} <select data-filter="{esc(key)}">{choices}</select></label>')
    if sorts:
        choices = "".join(f'<option value="{esc(key)}">{esc(text)}</option>' for key, text in sorts)
        parts.append(f"<label>sort by <select data-sort>{choices}</select></label>")
    parts.append('<span class="shown"></span>')
    return f'<div class="controls" data-for="{esc(target)}">' + "".join(parts) + "</div>"


def _thumbnail(frame: np.ndarray, height: int) -> Image.Image:
    image = Image.fromarray(np.asarray(frame, dtype=np.uint8)).convert("RGB")
    if image.height <= height:
        factor = max(1, height // image.height)
        return image.resize((image.width * factor, image.height * factor), Image.NEAREST)
    return image.resize((max(1, round(image.width * height / image.height)), height), Image.BILINEAR)


class Page:
    """The page being written to ``out_dir``. A directory that holds a page already (or what an
    interrupted one left: its ``images/``) is written over, its old images removed; one that holds
    anything else is refused, so a mistyped ``--out`` loses nothing."""

    def __init__(self, out_dir: str | os.PathLike, title: str, subtitle: str = ""):
        self.out = Path(out_dir)
        self.title, self.subtitle = title, subtitle
        self._sections: list[str] = []
        self._names: set[str] = set()
        others = sorted(p.name for p in self.out.iterdir() if p.name not in _OWN) if self.out.is_dir() else []
        if others:
            raise OptionError.invalid("out", f"{self.out} holds {others[:3]}, not only a page's files: give an empty "
                                             "or new directory")
        if (self.out / IMAGES).is_dir():
            shutil.rmtree(self.out / IMAGES)
        (self.out / IMAGES).mkdir(parents=True)

    def reserve(self, stem: str) -> tuple[Path, str]:
        """A new image's file, ``images/STEM.png``, for a writer of its own: (its path, its path
        relative to the page)."""
        name = f"{IMAGES}/{stem}.png"
        if name in self._names:
            raise ValueError(f"{name}: written twice on one page")
        self._names.add(name)
        return self.out / name, name

    def image(self, image: Image.Image | np.ndarray, stem: str) -> str:
        """Writes ``image`` as ``images/STEM.png``; returns its path relative to the page."""
        path, name = self.reserve(stem)
        picture = image if isinstance(image, Image.Image) else Image.fromarray(np.asarray(image, dtype=np.uint8))
        picture.save(path, "PNG")
        return name

    def strip(self, frames: Sequence[np.ndarray], captions: Sequence[str], stem: str, *,
              height: int = FRAME_HEIGHT) -> str:
        """The frames side by side, each with its caption under it (``class="frame"``, one per
        frame). They are stored as one sprite sheet; each frame shows its cell of it."""
        if len(frames) != len(captions):
            raise ValueError(f"{len(frames)} frames but {len(captions)} captions")
        if not frames:
            return '<div class="strip"></div>'
        thumbs = [_thumbnail(frame, height) for frame in frames]
        width, tall = max(t.width for t in thumbs), max(t.height for t in thumbs)
        columns = min(SPRITE_COLUMNS, len(thumbs))
        sheet = Image.new("RGB", (columns * width, -(-len(thumbs) // columns) * tall), (255, 255, 255))
        for k, thumb in enumerate(thumbs):
            sheet.paste(thumb, ((k % columns) * width, (k // columns) * tall))
        source = self.image(sheet, stem)
        figures = []
        for k, (thumb, caption) in enumerate(zip(thumbs, captions)):
            x, y = (k % columns) * width, (k // columns) * tall
            figures.append(
                f'<figure class="frame" style="width:{thumb.width}px"><img src="{esc(source)}" loading="lazy" '
                f'alt="frame {k}" width="{thumb.width}" height="{thumb.height}" style="object-position:-{x}px -{y}px">'
                f'<figcaption title="{esc(caption)}">{esc(caption)}</figcaption></figure>')
        return '<div class="strip">' + "".join(figures) + "</div>"

    def section(self, heading: str, body: str, *, anchor: str | None = None) -> None:
        self._sections.append(f"<section{_attributes({'id': anchor})}><h2>{esc(heading)}</h2>{body}</section>")

    def write(self) -> Path:
        """``index.html``, written last and renamed into place: a page is there whole, or the old one."""
        text = (f'<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
                f'<meta http-equiv="Content-Security-Policy" content="{_POLICY}">'
                f'<meta name="viewport" content="width=device-width, initial-scale=1">'
                f"<title>{esc(self.title)}</title><style>{_STYLE}</style></head>\n"
                f'<body><header class="page"><h1>{esc(self.title)}</h1>'
                + (f"<p>{esc(self.subtitle)}</p>" if self.subtitle else "") + "</header><main>\n"
                + "\n".join(self._sections) + f"\n</main><script>{_SCRIPT}</script></body></html>\n")
        path = self.out / PAGE
        temporary = self.out / _TEMPORARY
        temporary.write_text(text, encoding="utf-8")
        os.replace(temporary, path)
        return path
