"""What a reader of a figure written by harness/output/svg.py can see, read back from the SVG
alone: each axes' polylines with their colour and dash pattern, and the legend's samples."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np

SVG = "{http://www.w3.org/2000/svg}"


def axes_lines(doc: str) -> list[list[tuple[str, str | None, np.ndarray]]]:
    """Per axes (each clipped group), its polylines as (stroke, dasharray, points)."""
    root = ET.fromstring(doc)
    out = []
    for g in root.iter(SVG + "g"):
        if g.get("clip-path"):
            out.append([(pl.get("stroke"), pl.get("stroke-dasharray"),
                         np.array([tuple(map(float, p.split(","))) for p in pl.get("points").split()]))
                        for pl in g.iter(SVG + "polyline")])
    return out


def legend_samples(doc: str) -> list[tuple[str, str | None]]:
    """The line samples of the legends: (stroke, dasharray) of each 'M x y h w' path."""
    root = ET.fromstring(doc)
    return [(p.get("stroke"), p.get("stroke-dasharray")) for p in root.iter(SVG + "path")
            if p.get("stroke") not in (None, "black", "#b0b0b0") and p.get("d", "").count("h") == 1
            and not any(c in p.get("d", "") for c in "VHLaZ")]


def hidden(doc: str, share: float = 0.9, tol: float = 1.0) -> list[str]:
    """The polylines that a later one of the same colour pattern covers (within tol px) over at
    least share of their points: a reader cannot see them."""
    found = []
    for n, lines in enumerate(axes_lines(doc)):
        for i, (ci, di, pi) in enumerate(lines):
            for cj, dj, pj in lines[i + 1:]:
                if di != dj or len(pi) < 2 or len(pj) < 2 or np.any(np.diff(pj[:, 0]) < 0):
                    continue
                inside = (pi[:, 0] >= pj[0, 0]) & (pi[:, 0] <= pj[-1, 0])
                near = inside & (np.abs(pi[:, 1] - np.interp(pi[:, 0], pj[:, 0], pj[:, 1])) <= tol)
                if np.mean(near) >= share:
                    found.append(f"axes {n}: the {ci} line ({di or 'solid'}) lies under the {cj} one")
    return found


def assert_every_line_visible(doc: str) -> None:
    """No polyline hidden under a later one, and every legend sample's style is drawn."""
    bad = hidden(doc)
    assert not bad, "\n".join(bad)
    drawn = {(c, d) for lines in axes_lines(doc) for c, d, _ in lines}
    missing = [s for s in legend_samples(doc) if s not in drawn]
    assert not missing, f"legend entries of styles no line has: {missing}"
