"""The final bird's-eye view of a recording as a PNG, drawn with matplotlib (Agg backend) from
the recording's data only (:class:`~marl_edit.record.reader.Recording`): lanes, undrivable
regions, agent boxes in their recorded colours, anchors green / red, the AV's driven path."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from marl_edit.errors import InputError
from marl_edit.files import atomic_with
from marl_edit.record import palette as C
from marl_edit.record.reader import Recording

AROUND = 25.0
"""Metres drawn around the AV, its anchors and its driven path [m]."""
SOFTWARE = "marl-edit recordings png"
"""The PNG's ``Software`` text: marks a picture this module drew (:func:`drawn_here`)."""


def drawn_here(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a PNG that :func:`render_png` wrote (its ``Software`` text)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.format == "PNG" and im.info.get("Software") == SOFTWARE
    except (OSError, UnidentifiedImageError, ValueError):
        return False


def _rgb(c: tuple[int, int, int, int]) -> tuple[float, float, float, float]:
    return tuple(x / 255 for x in c)


def render_png(rec: Recording, out: str | os.PathLike, *, dpi: int = 120) -> Path:
    """Write the bird's-eye view of ``rec`` to ``out`` (folder created; atomically, marked as
    drawn here: :func:`drawn_here`); returns the path.

    The y axis points down (the project's y-right frame drawn as on a screen)."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(12, 5), dpi=dpi)
    try:
        for lane in rec.lanes:
            ax.plot(lane[:, 0], lane[:, 1], color=_rgb(C.LANE), lw=0.8, ls="--", zorder=1)
        for poly in rec.regions:
            ax.fill(poly[:, 0], poly[:, 1], color=_rgb(C.REGION), alpha=0.6, zorder=2)
        for m, path in rec.anchors.items():
            ax.plot(path[:, 0], path[:, 1], color=_rgb(rec.anchor_colors[m]), lw=1.0, zorder=3)
        if rec.driven is not None:
            ax.plot(
                rec.driven[:, 0],
                rec.driven[:, 1],
                color=_rgb(C.DRIVEN),
                lw=1.6,
                zorder=4,
                label="driven",
            )
        for slot, box in rec.boxes.items():
            color = rec.box_colors[slot]
            lw = 2.5 if color == C.HIT else 1.2
            ax.fill(box[:, 0], box[:, 1], color=_rgb(color), alpha=0.35, zorder=5)
            ax.plot(box[:, 0], box[:, 1], color=_rgb(color), lw=lw, zorder=6)
            if slot == 0:
                ax.annotate("AV", box[:4].mean(0), fontsize=7, ha="center", va="center", zorder=7)
        # the view: around the AV (its box, anchors, driven path) plus AROUND metres; the
        # whole scene only when there is no AV to centre on
        drv = () if rec.driven is None else (rec.driven,)
        av = [rec.boxes[0]] if 0 in rec.boxes else []
        focus = [a for a in (*av, *rec.anchors.values(), *drv) if len(a)]
        pts = focus or [a for a in rec.boxes.values() if len(a)]
        if pts:
            allp = np.concatenate(pts)
            margin = AROUND if focus else 5.0
            lo, hi = allp.min(0) - margin, allp.max(0) + margin
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(hi[1], lo[1])
        ax.set_aspect("equal", adjustable="box")
        o = rec.outcome.label if rec.outcome is not None else "no drive"
        ax.set_title(
            f"{rec.scenario_id}  episode {rec.episode or '?'}  edits {len(rec.edits)}  {o}",
            fontsize=9,
        )
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        try:
            atomic_with(
                out,
                lambda tmp: fig.savefig(
                    tmp, format="png", bbox_inches="tight", metadata={"Software": SOFTWARE}
                ),
            )
        except OSError as e:
            raise InputError(f"png {out}: cannot write ({e.strerror or e})") from None
    finally:
        plt.close(fig)
    return out
