"""A tiny dependency-free RGB canvas for ``render_mode="rgb_array"``.

The environments draw simple shapes (rectangles, discs, crosses) in world coordinates; the
canvas maps them to pixels with the y axis pointing up. Pure numpy, so rendering needs no
display, no pygame and works the same on every machine.
"""

from __future__ import annotations

import numpy as np

Color = tuple[int, int, int]

WHITE: Color = (245, 245, 245)
GREY: Color = (120, 120, 120)
DARK: Color = (40, 40, 40)
BLACK: Color = (0, 0, 0)
PINK: Color = (230, 60, 160)
CYAN: Color = (40, 200, 220)
PURPLE: Color = (120, 60, 200)
YELLOW: Color = (235, 200, 30)
ORANGE: Color = (240, 140, 30)
GREEN: Color = (80, 190, 90)
BLUE: Color = (60, 110, 230)
RED: Color = (220, 50, 50)
LIGHT_GREEN: Color = (200, 235, 200)
BROWN: Color = (140, 90, 40)


class Canvas:
    """An RGB image over the world rectangle ``[x0, x1] x [y0, y1]``.

    Args:
        x_range: (x0, x1) world extent shown horizontally.
        y_range: (y0, y1) world extent shown vertically.
        pixels_per_unit: image resolution.
        background: fill colour.
    """

    def __init__(
        self,
        x_range: tuple[float, float],
        y_range: tuple[float, float],
        pixels_per_unit: int = 100,
        background: Color = WHITE,
    ):
        self.x0, self.x1 = x_range
        self.y0, self.y1 = y_range
        self.scale = pixels_per_unit
        self.width = int(round((self.x1 - self.x0) * pixels_per_unit))
        self.height = int(round((self.y1 - self.y0) * pixels_per_unit))
        self.image = np.empty((self.height, self.width, 3), dtype=np.uint8)
        self.image[:] = background
        cols = (np.arange(self.width) + 0.5) / pixels_per_unit + self.x0
        rows = self.y1 - (np.arange(self.height) + 0.5) / pixels_per_unit
        self._x, self._y = np.meshgrid(cols, rows)  # world coordinates of each pixel centre

    def rect(self, x0: float, y0: float, x1: float, y1: float, color: Color) -> None:
        """Fill the axis-aligned rectangle with corners (x0, y0) and (x1, y1)."""
        mask = (self._x >= x0) & (self._x <= x1) & (self._y >= y0) & (self._y <= y1)
        self.image[mask] = color

    def frame(self, x0: float, y0: float, x1: float, y1: float, color: Color, width=0.02) -> None:
        """Draw the outline of a rectangle with a line ``width`` in world units."""
        self.rect(x0 - width, y0 - width, x1 + width, y0, color)
        self.rect(x0 - width, y1, x1 + width, y1 + width, color)
        self.rect(x0 - width, y0, x0, y1, color)
        self.rect(x1, y0, x1 + width, y1, color)

    def disc(self, x: float, y: float, radius: float, color: Color) -> None:
        """Fill a disc of ``radius`` world units centred at (x, y)."""
        mask = (self._x - x) ** 2 + (self._y - y) ** 2 <= radius**2
        self.image[mask] = color

    def ring(self, x: float, y: float, radius: float, color: Color, width: float = 0.015) -> None:
        """Draw a circle outline."""
        d2 = (self._x - x) ** 2 + (self._y - y) ** 2
        self.image[(d2 <= (radius + width) ** 2) & (d2 >= (radius - width) ** 2)] = color

    def cross(self, x: float, y: float, size: float, color: Color, width: float = 0.02) -> None:
        """Draw a plus sign (+) marker."""
        self.rect(x - size, y - width / 2, x + size, y + width / 2, color)
        self.rect(x - width / 2, y - size, x + width / 2, y + size, color)
