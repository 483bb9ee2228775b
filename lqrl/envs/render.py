"""The scene as a picture: a headless Pygame top view of the lane, ego and lead to scale.

`Renderer.draw(row)` paints one instant from the quantities a log or the Gymnasium env has:
t, the gap d, the speeds, u, V_dot, the ego's distance travelled x_e and the flags. Beside the
cars it draws a legend (ego, lead, desired gap), the desired gap d_des = d0 + h v_e as a marker
ahead of the ego (eq. 1), a 10 m scale bar (the same length in metres in every video) and, while
the shield changes the control, a red badge (SHIELD, or EMERGENCY BRAKE beyond u_min). The video
writer (`lqrl.sim.video`) and `ACCEnv.render` both draw with it. `PlatoonRenderer` draws strings
of vehicles the same way, one lane per string, each vehicle in its controller's colour (the
platoon video of `lqrl platoon`). Pygame draws on an off-screen Surface: no window, no display
(the SDL video driver defaults to `dummy`).
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np

# Before pygame is imported: no window, and no banner on stdout.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
import pygame

__all__ = [
    "ALERT",
    "CAR_LENGTH",
    "CONTROLLER_COLORS",
    "DESIRED_COLOR",
    "EGO_COLOR",
    "LEAD_COLOR",
    "MIN_SPAN",
    "SCALE_BAR",
    "PlatoonRenderer",
    "Renderer",
]

EGO_COLOR = (30, 90, 230)
"""The ego car's RGB colour (blue)."""
LEAD_COLOR = (30, 170, 60)
"""The lead car's RGB colour (green)."""
CAR_LENGTH = 4.5
"""Drawn length of both cars [m]."""
CAR_WIDTH = 1.8
LANE_WIDTH = 3.7
DASH, DASH_PERIOD = 3.0, 12.0  # lane-marking dash and its repeat [m]
MIN_SPAN = 20.0
"""The smallest gap the view is sized for [m], so close following is not a zoom-in."""

SCALE_BAR = 10.0
"""The scale bar's length [m], the same in every video."""
DESIRED_COLOR = (245, 170, 0)
"""The desired-gap marker's RGB colour (amber)."""
ALERT = (200, 30, 30)
"""The shield badge's RGB colour (red)."""

BACKGROUND = (236, 236, 232)
ROAD = (72, 72, 76)
MARKING = (245, 245, 245)
TEXT = (25, 25, 25)
WHITE = (255, 255, 255)


class Renderer:
    """Draws one frame of the scene onto an off-screen Surface; `draw(row)` returns RGB pixels.

    `max_gap` [m] sizes the scale (px per m, `scale`) so that gap fits between the cars; the
    ego's rear sits at `ego_x` px, the cars centred on the lane. `spacing` = (d0 [m], h [s])
    places the desired-gap marker at d0 + h v_e ahead of the ego (None: no marker).
    """

    def __init__(
        self,
        width: int,
        height: int,
        max_gap: float,
        spacing: tuple[float, float] | None = None,
    ) -> None:
        if width < 64 or height < 48:
            raise ValueError(f"frame {width}x{height} px is too small (at least 64x48)")
        pygame.font.init()
        self.width, self.height = width, height
        self.surface = pygame.Surface((width, height))
        self.font = pygame.font.Font(None, max(12, height // 9))
        margin = max(4, width // 40)
        self.scale = (width - 2 * margin) / (max(max_gap, MIN_SPAN) + 2 * CAR_LENGTH)
        self.ego_x = margin
        self.line_height = self.font.get_linesize()
        text_bottom = 2 * self.line_height + 4
        room = height - text_bottom - self.line_height - 4  # between readout and scale bar
        # Two lanes, the cars in the lower one. Lengths are to scale; widths too where the scale
        # allows, but never under 6 px, so the cars stay visible when a long gap shrinks it.
        car_w = max(6.0, CAR_WIDTH * self.scale)
        self.lane_px = min(max(LANE_WIDTH * self.scale, 1.6 * car_w), room / 2)
        self.car_px = (max(3, round(CAR_LENGTH * self.scale)), round(min(car_w, self.lane_px - 2)))
        self.road_y = text_bottom + (room - 2 * self.lane_px) / 2
        self.spacing = spacing
        # The scale bar's length [px]: SCALE_BAR m at this video's scale.
        self.bar_px = round(SCALE_BAR * self.scale)

    def _car(self, rear_px: float, color: tuple[int, int, int]) -> None:
        length, width = self.car_px
        top = self.road_y + self.lane_px + (self.lane_px - width) / 2
        rect = pygame.Rect(round(rear_px), round(top), length, width)
        pygame.draw.rect(self.surface, color, rect, border_radius=max(1, width // 4))

    def _text(
        self,
        text: str,
        x: int,
        y: int,
        color: tuple[int, int, int] = TEXT,
        background: tuple[int, int, int] = BACKGROUND,
    ) -> int:
        image = self.font.render(text, True, color, background)
        self.surface.blit(image, (x, y))
        return x + image.get_width()

    def _badge(self, text: str) -> None:
        """A red box with white `text` in the top-right corner (the shield acts)."""
        image = self.font.render(text, True, WHITE, ALERT)
        pad = 3
        box = pygame.Rect(0, 0, image.get_width() + 2 * pad, image.get_height() + 2 * pad)
        box.topright = (self.width - 2, 2)
        pygame.draw.rect(self.surface, ALERT, box)
        self.surface.blit(image, (box.x + pad, box.y + pad))

    def _legend(self, y: int) -> None:
        """Ego, lead and the desired gap's marker, right-aligned on the scale bar's line."""
        entries = [("ego", EGO_COLOR), ("lead", LEAD_COLOR)]
        if self.spacing is not None:
            entries.append(("desired gap d0 + h v_e", DESIRED_COLOR))
        swatch = max(6, self.line_height // 2)
        images = [self.font.render(f" {label}   ", True, TEXT, BACKGROUND) for label, _ in entries]
        x = self.width - sum(swatch + image.get_width() for image in images)
        for (_, color), image in zip(entries, images, strict=True):
            rect = pygame.Rect(x, y + (image.get_height() - swatch) // 2, swatch, swatch)
            pygame.draw.rect(self.surface, color, rect)
            self.surface.blit(image, (x + swatch, y))
            x += swatch + image.get_width()

    def draw(self, row: Any) -> np.ndarray:
        """The frame [height, width, 3] uint8 of one row of `resample` (any object with its
        columns as attributes, e.g. from `DataFrame.itertuples`)."""
        s, surface = self.scale, self.surface
        surface.fill(BACKGROUND)
        top, bottom = round(self.road_y), round(self.road_y + 2 * self.lane_px)
        pygame.draw.rect(surface, ROAD, pygame.Rect(0, top, self.width, bottom - top))
        for y in (top + 2, bottom - 3):
            pygame.draw.line(surface, MARKING, (0, y), (self.width, y), 2)
        # Dashes fixed on the road, so they drift left at the ego's speed.
        middle = round(self.road_y + self.lane_px)
        first = math.floor((row.x_e - self.ego_x / s) / DASH_PERIOD) * DASH_PERIOD
        for start in np.arange(first, row.x_e + self.width / s, DASH_PERIOD):
            x0 = self.ego_x + (start - row.x_e) * s
            pygame.draw.line(surface, MARKING, (x0, middle), (x0 + DASH * s, middle), 2)
        ego_front = self.ego_x + CAR_LENGTH * s
        if self.spacing is not None:
            # Across the lane, so it shows above and below a lead that sits on it.
            d0, h = self.spacing
            x = round(ego_front + (d0 + h * row.v_e) * s)
            pygame.draw.line(surface, DESIRED_COLOR, (x, middle + 1), (x, bottom - 4), 3)
        self._car(self.ego_x, EGO_COLOR)
        self._car(ego_front + max(row.d, 0.0) * s, LEAD_COLOR)

        pad = 4
        self._text(
            f"t {row.t:6.2f} s   gap {row.d:6.1f} m   v_e {row.v_e:5.1f} m/s   "
            f"v_l {row.v_l:5.1f} m/s",
            pad,
            2,
        )
        x = self._text(f"u {row.u:+5.2f} m/s^2   V_dot {row.V_dot:+.3g}", pad, 2 + self.line_height)
        if row.collided:
            self._text("   COLLISION", x, 2 + self.line_height, ALERT)
        if row.shield_emergency:
            self._badge("EMERGENCY BRAKE")
        elif row.shield_active:
            self._badge("SHIELD")
        y = self.height - self.line_height // 2 - 2
        pygame.draw.line(surface, TEXT, (pad, y), (pad + self.bar_px - 1, y), 2)
        self._text(f"{SCALE_BAR:g} m", pad + self.bar_px + 4, y - self.line_height // 2)
        self._legend(y - self.line_height // 2)
        pixels = pygame.image.tobytes(surface, "RGB")
        return np.frombuffer(pixels, np.uint8).reshape(self.height, self.width, 3)


CONTROLLER_COLORS = (
    EGO_COLOR,
    (230, 130, 20),
    (150, 70, 190),
    (140, 90, 50),
    (220, 90, 160),
    (120, 130, 30),
)
"""The colours of a platoon's controllers, in the order of its legend (the leader is green)."""


class PlatoonRenderer:
    """Strings of vehicles on parallel lanes, one lane per string, to one scale: `span` [m] of
    road across the frame, the camera at `right` [m] (the frame's right edge, in road
    coordinates) given per frame. Each vehicle is drawn at its front position in its
    controller's colour (`legend`: label per colour index, `CONTROLLER_COLORS`), the leader in
    green, its index above it and its speed below where the scale leaves room; a red outline
    when its shield acts, a red fill when it brakes beyond the comfort limit, a black cross
    when it has collided."""

    def __init__(
        self, width: int, height: int, span: float, legend: list[str], titles: list[str]
    ) -> None:
        if width < 64 or height < 48 * len(titles):
            raise ValueError(f"frame {width}x{height} px is too small for {len(titles)} lane(s)")
        pygame.font.init()
        self.width, self.height = width, height
        self.surface = pygame.Surface((width, height))
        self.font = pygame.font.Font(None, 16)
        self.legend, self.titles = legend, titles
        self.scale = width / max(span, MIN_SPAN)
        self.line_height = self.font.get_linesize()
        header = self.line_height + 6
        self.lane_height = (height - header) / len(titles)
        self.header = header
        self.car_px = (
            max(3, round(CAR_LENGTH * self.scale)),
            max(5, round(min(CAR_WIDTH * self.scale, self.lane_height / 4))),
        )

    def _text(self, text: str, x: float, y: float, color: tuple[int, int, int] = TEXT) -> int:
        image = self.font.render(text, True, color)
        self.surface.blit(image, (round(x), round(y)))
        return round(x) + image.get_width()

    def draw(
        self,
        t: float,
        right: float,
        fronts: np.ndarray,
        speeds: np.ndarray,
        kinds: np.ndarray,
        flags: np.ndarray,
    ) -> np.ndarray:
        """The frame [height, width, 3] uint8 at time t [s] with the frame's right edge at
        `right` [m]: per lane and vehicle (leader first) the front position [m] (NaN: none
        there), the speed [m/s], the colour index (`legend`; -1 for the leader) and the flags
        (shield acts, brakes beyond u_min, collided), arrays [lanes, V] ([lanes, V, 3] for the
        flags)."""
        surface, s = self.surface, self.scale
        surface.fill(BACKGROUND)
        x = self._text(f"t {t:6.2f} s", 4, 3)
        x = self._text("   leader", x, 3, LEAD_COLOR)
        for i, label in enumerate(self.legend):
            x = self._text(f"   {label}", x, 3, CONTROLLER_COLORS[i % len(CONTROLLER_COLORS)])
        length, width = self.car_px
        left = right - self.width / s
        for lane, title in enumerate(self.titles):
            top = self.header + lane * self.lane_height
            road = top + self.lane_height * 0.3
            road_px = self.lane_height * 0.45
            pygame.draw.rect(surface, ROAD, pygame.Rect(0, round(road), self.width, round(road_px)))
            first = math.floor(left / DASH_PERIOD) * DASH_PERIOD
            middle = round(road + road_px / 2)
            for start in np.arange(first, right, DASH_PERIOD):
                x0 = (start - left) * s
                pygame.draw.line(surface, (110, 110, 114), (x0, middle), (x0 + DASH * s, middle), 1)
            self._text(title, 4, top + 1)
            car_top = road + (road_px - width) / 2
            for j in range(fronts.shape[1]):
                if not math.isfinite(fronts[lane, j]):
                    continue
                rear_px = (fronts[lane, j] - CAR_LENGTH - left) * s
                if rear_px > self.width or rear_px + length < 0:
                    continue
                kind = int(kinds[lane, j])
                color = LEAD_COLOR if kind < 0 else CONTROLLER_COLORS[kind % len(CONTROLLER_COLORS)]
                active, emergency, collided = (bool(f) for f in flags[lane, j])
                rect = pygame.Rect(round(rear_px), round(car_top), length, width)
                pygame.draw.rect(surface, ALERT if emergency else color, rect, border_radius=2)
                if active and not emergency:
                    pygame.draw.rect(surface, ALERT, rect, width=2, border_radius=2)
                if collided:
                    pygame.draw.line(surface, TEXT, rect.topleft, rect.bottomright, 2)
                    pygame.draw.line(surface, TEXT, rect.bottomleft, rect.topright, 2)
                if length >= 18:
                    self._text(str(j), rear_px, road - self.line_height + 2)
                    self._text(f"{speeds[lane, j]:.1f}", rear_px, road + road_px)
        bar = 10.0 if 10.0 * s >= 20 else 50.0 if 50.0 * s >= 20 else 200.0
        y = self.height - 4
        pygame.draw.line(surface, TEXT, (4, y), (4 + bar * s, y), 2)
        self._text(f"{bar:g} m", 8 + bar * s, y - self.line_height + 2)
        pixels = pygame.image.tobytes(surface, "RGB")
        return np.frombuffer(pixels, np.uint8).reshape(self.height, self.width, 3)
