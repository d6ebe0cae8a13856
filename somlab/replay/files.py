"""A recorded episode written as an animated GIF and a self-contained HTML page.

Each frame is drawn once (:func:`somlab.replay.frames.draw_frames`) and serves both: the
GIF's writer hands back the image it grabbed, which the page inlines as a base64 PNG under
a step slider (no network needed to view it).
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

from somlab.replay.frames import draw_frames
from somlab.replay.record import Episode

FORMATS = ("gif", "html")
FPS = 2
DPI = 100


def _frame_writer():
    """matplotlib's PillowWriter, handing back each frame it grabs: one draw per frame
    serves both the GIF and the HTML page."""
    from matplotlib.animation import PillowWriter

    class FrameWriter(PillowWriter):
        def grab_frame(self, **savefig_kwargs: Any) -> Any:
            super().grab_frame(**savefig_kwargs)
            return self._frames[-1]

    return FrameWriter(fps=FPS)


def write_episode(ep: Episode, folder: Path, formats: tuple[str, ...] = FORMATS) -> list[Path]:
    """Writes ``ep`` as ``<game>-episode-NNN.gif`` and/or ``.html`` in ``folder``; returns
    the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stem = folder / f"{ep.game}-episode-{ep.index:03d}"
    gif = stem.with_suffix(".gif" if "gif" in formats else ".frames.gif")
    fig = plt.figure(figsize=(9.6, 5.4))
    pngs: list[str] = []
    try:
        writer = _frame_writer()
        with writer.saving(fig, str(gif), DPI):
            for _ in draw_frames(ep, fig):
                image = writer.grab_frame()
                if "html" in formats:
                    buf = io.BytesIO()
                    image.save(buf, format="png")
                    pngs.append(base64.b64encode(buf.getvalue()).decode("ascii"))
    finally:
        plt.close(fig)
    written = [gif] if "gif" in formats else []
    if "gif" not in formats:
        gif.unlink()
    if "html" in formats:
        page = stem.with_suffix(".html")
        page.write_text(_html(ep, pngs))
        written.append(page)
    return written


PAGE_CSS = (
    "html,body{height:100%;margin:0}"
    "body{display:flex;flex-direction:column;font-family:sans-serif;font-size:16px}"
    "#bar{flex:none;display:flex;align-items:center;gap:1em;padding:0.4em 1em}"
    "#bar h1{font-size:1.1em;margin:0}"
    "#step{flex:1;max-width:40em}"
    "#view{flex:1 1 0;min-height:0}"
    "#frame{display:block;width:100%;height:100%;object-fit:contain}"
)
"""The page's layout: the title and controls in one line on top, and the frame below,
scaled (up or down) to fit the rest of the window in width and height with its aspect
ratio kept (``object-fit: contain``), so the controls stay in view without scrolling."""


def _html(ep: Episode, pngs: list[str]) -> str:
    """A page with every frame inline (base64 PNG), a step slider and a little JS. Its
    title names the episode, not its outcome: each frame gives the outcome so far, and the
    final one only on the last frame."""
    title = html.escape(f"somlab replay: {ep.game} episode {ep.index} ({len(pngs)} steps)")
    frames = ",\n".join(f'"data:image/png;base64,{p}"' for p in pngs)
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>{title}</title>
<meta name="viewport" content="width=device-width, initial-scale=1">
<style>{PAGE_CSS}</style>
</head><body>
<div id="bar"><h1>{title}</h1><button id="play">play</button>
<input type="range" id="step" min="0" max="{len(pngs) - 1}" value="0">
<span id="label"></span></div>
<div id="view"><img id="frame" alt="step frame"></div>
<script>
const frames = [
{frames}
];
const slider = document.getElementById("step"), img = document.getElementById("frame");
const label = document.getElementById("label");
function show(i) {{ img.src = frames[i]; slider.value = i;
  label.textContent = "frame " + (Number(i) + 1) + " / " + frames.length; }}
slider.addEventListener("input", () => show(slider.value));
let timer = null;
document.getElementById("play").addEventListener("click", () => {{
  if (timer) {{ clearInterval(timer); timer = null; return; }}
  timer = setInterval(() => show((Number(slider.value) + 1) % frames.length), {1000 // FPS});
}});
document.addEventListener("keydown", (e) => {{
  if (e.key === "ArrowRight") show(Math.min(frames.length - 1, Number(slider.value) + 1));
  if (e.key === "ArrowLeft") show(Math.max(0, Number(slider.value) - 1));
}});
show(0);
</script></body></html>
"""
