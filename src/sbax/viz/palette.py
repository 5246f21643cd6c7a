"""Colours shared by the HTML viewer and the PNG figures, so a cluster looks the same in both."""

from __future__ import annotations

import numpy as np

NO_VALUE_COLOUR = "#a0a0a0"  # points with no error / no observation / no cluster
CAMERA_COLOUR = "#d62728"  # frusta when they are not coloured by cluster
ERROR_COLOURSCALE = "Viridis"


def cluster_palette() -> list[str]:
    """Twenty distinct colours (matplotlib's tab20, dark shades first), cycled for more clusters."""
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    colours = [to_hex(c) for c in colormaps["tab20"].colors]
    return colours[0::2] + colours[1::2]


def cluster_colour_index(labels: np.ndarray, num_colours: int) -> np.ndarray:
    """Palette index per label: label mod palette size (−1, no cluster, stays −1)."""
    labels = np.asarray(labels, dtype=np.int64)
    return np.where(labels < 0, -1, labels % num_colours)


def discrete_colourscale(colours: list[str]) -> list[list]:
    """A plotly colourscale that maps the integers 0..k-1 (with cmin=-0.5, cmax=k-0.5) to ``colours``."""
    k = len(colours)
    scale = []
    for i, c in enumerate(colours):
        scale.append([i / k, c])
        scale.append([(i + 1) / k, c])
    return scale
