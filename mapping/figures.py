"""Map figure: node thumbnails in order, each framed in its region's colour."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from colonmapper.data import open_sequence
from colonmapper.errors import ColonMapperError
from colonmapper.outputs import atomic_path

REGION_COLORS = {  # RGB
    "rectum": (228, 26, 28),
    "sigmoid": (255, 127, 0),
    "descending": (255, 221, 51),
    "transverse": (77, 175, 74),
    "ascending": (55, 126, 184),
    "cecum": (152, 78, 163),
    "retroflexure": (166, 86, 40),
    "none": (150, 150, 150),
}


def map_figure(topomap, out_png: str | Path, thumb: int = 72, cols: int = 16, sequence=None) -> Path:
    """A tile per node (its middle image, framed in its region's colour); ``sequence``: the frames the map was
    built from (default: reopened from the map's recorded source)."""
    seq = sequence if sequence is not None else open_sequence(topomap.sequence_root)
    tiles = []
    for i in range(topomap.num_nodes):
        frames = topomap.node_frames(i)
        img = seq.read(int(frames[len(frames) // 2]))
        img = cv2.resize(img, (thumb - 8, thumb - 8), interpolation=cv2.INTER_AREA)
        col = REGION_COLORS.get(str(topomap.node_labels[i]), (150, 150, 150))
        tile = np.zeros((thumb, thumb, 3), np.uint8)
        tile[:] = col
        tile[4:-4, 4:-4] = img
        cv2.putText(tile, str(i), (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    while len(tiles) % cols:
        tiles.append(np.full((thumb, thumb, 3), 255, np.uint8))
    grid = np.concatenate([np.concatenate(tiles[r : r + cols], 1) for r in range(0, len(tiles), cols)], 0)
    legend = np.full((24, grid.shape[1], 3), 255, np.uint8)
    x = 4
    for name, col in REGION_COLORS.items():
        cv2.rectangle(legend, (x, 6), (x + 12, 18), col, -1)
        cv2.putText(legend, name, (x + 16, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        x += 16 + 9 * len(name) + 10
    fig = np.concatenate([legend, grid], 0)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(out_png) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(fig, cv2.COLOR_RGB2BGR)):  # OpenCV says False, not why
            raise ColonMapperError(f"{out_png}: figure could not be written")
    return out_png
