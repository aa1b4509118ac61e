"""A 3D view of the arm from above: the upper arm at θ, a ghost at θ_ref, the deltoids and the
reachable range.

Seen from above, the shoulder is the origin and the upper arm moves in the horizontal (x, y)
plane: θ = 0 points along +x and θ grows counter-clockwise, towards +y. Muscle 1, the anterior
deltoid, pulls towards positive θ (adduction) and sits on the +y side of the arm; muscle 2,
the posterior deltoid, on the −y side. Each deltoid is coloured by its measured recruitment
λ̂ (grey relaxed, red fully recruited). The safe angle range of the session (its snapshot's
``angle_range_rad``) is drawn as an arc between two radial lines at its limits.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import viser

from web.panel_context import LiveFrame, PanelContext
from web.panels.live_values import newest
from web.panels.session_facts import SessionFacts

UPPER_ARM_M = 0.30
"""Length of the drawn upper arm (shoulder to elbow), an adult's."""
ARM_WIDTH_M = 0.07
DELTOID_RADIUS_M = 0.035
DELTOID_OFFSET_M = (0.07, 0.045)
"""Where a deltoid sits on the arm: along it from the shoulder, and to its side."""
RANGE_RADIUS_M = UPPER_ARM_M + 0.05
"""The reachable range's arc, just beyond the elbow."""
RANGE_POINTS = 33

RELAXED = (190, 190, 190)
RECRUITED = (220, 30, 30)
ARM_COLOUR = (230, 200, 170)
GHOST_COLOUR = (120, 160, 230)
RANGE_COLOUR = (40, 160, 60)

ROOT = "/arm_view"
CAMERA_POSITION = (0.15, -0.05, 1.0)
"""The tab's camera, about a metre above the arm's range; the small offset along −y keeps the
view's up direction (+z, viser's default) from being parallel to the line of sight."""
CAMERA_LOOK_AT = (0.15, 0.0, 0.0)

MOVE_PERIOD_S = 1.0
"""The scene moves at most this often (the ticks' session time): once a second, a choice.
After every change of its scene viser's client redraws the 3D view continuously for 250 ms,
and a browser without a GPU draws it in software (about a quarter of a second of one core per
change): moved at every poll (13.9 Hz), the view was never idle and three such tabs took both
of a 2-CPU machine's cores. Moved twice a second, chromium's GPU process drew three tabs' views
with 42-50 % of a core, once a second with 36-44 % (it also draws each view once a second
unasked). The live plots and numbers show θ at every poll; the view shows where the arm is at
a glance."""

VISIBLE_STEP_RAD = 0.003
"""The arm or its ghost moves only by this much or more: about a pixel at the elbow in a
1280 × 800 page, so an arm held still does not redraw the view for changes no one sees."""


def arm_direction(theta_rad: float) -> tuple[float, float, float]:
    """The unit vector from the shoulder along the upper arm at ``theta_rad``."""
    return (math.cos(theta_rad), math.sin(theta_rad), 0.0)


def arm_tip(theta_rad: float, length_m: float = UPPER_ARM_M) -> tuple[float, float, float]:
    """Where the elbow is at ``theta_rad`` (metres from the shoulder)."""
    x, y, z = arm_direction(theta_rad)
    return (length_m * x, length_m * y, z)


def yaw(theta_rad: float) -> tuple[float, float, float, float]:
    """The rotation by ``theta_rad`` about the vertical (z) axis, as viser's wxyz quaternion."""
    half = 0.5 * theta_rad
    return (math.cos(half), 0.0, 0.0, math.sin(half))


def recruitment_colour(recruitment: float | None) -> tuple[int, int, int]:
    """:data:`RELAXED` at 0 (or unknown), :data:`RECRUITED` at 1, linear between, clamped."""
    level = 0.0 if recruitment is None else min(max(recruitment, 0.0), 1.0)
    return (
        round(RELAXED[0] + level * (RECRUITED[0] - RELAXED[0])),
        round(RELAXED[1] + level * (RECRUITED[1] - RELAXED[1])),
        round(RELAXED[2] + level * (RECRUITED[2] - RELAXED[2])),
    )


def range_arc(
    low_rad: float, high_rad: float, radius_m: float = RANGE_RADIUS_M, points: int = RANGE_POINTS
) -> np.ndarray:
    """``points`` points (x, y, 0) on the arc of ``radius_m`` from ``low_rad`` to ``high_rad``."""
    angles = np.linspace(low_rad, high_rad, points)
    return np.stack(
        [radius_m * np.cos(angles), radius_m * np.sin(angles), np.zeros(points)], axis=1
    ).astype(np.float32)


def range_limits(low_rad: float, high_rad: float, radius_m: float = RANGE_RADIUS_M) -> np.ndarray:
    """The two radial lines from the shoulder to the arc's ends, as viser's (2, 2, 3) segments."""
    return np.array(
        [[(0.0, 0.0, 0.0), arm_tip(angle, radius_m)] for angle in (low_rad, high_rad)],
        dtype=np.float32,
    )


class ArmView:
    """The arm of one tab's scene."""

    def __init__(self, context: PanelContext) -> None:
        self._client = context.client
        self._scene = context.client.scene
        self._facts = SessionFacts(context.services)
        camera = context.client.camera
        camera.position = CAMERA_POSITION
        camera.look_at = CAMERA_LOOK_AT
        scene = self._scene
        # Lit by viser's default lights alone, with no shadows nor environment map: seen from
        # above they add nothing, and a browser without a GPU spends most of a frame on them.
        scene.configure_default_lights(cast_shadow=False)
        scene.configure_environment_map(hdri=None)
        scene.add_icosphere(f"{ROOT}/shoulder", radius=0.04, color=ARM_COLOUR)
        self._arm = scene.add_frame(f"{ROOT}/arm", show_axes=False)
        self._ghost = scene.add_frame(f"{ROOT}/ghost", show_axes=False)
        for frame, opacity in ((f"{ROOT}/arm", None), (f"{ROOT}/ghost", 0.3)):
            scene.add_box(
                f"{frame}/upper_arm",
                color=ARM_COLOUR if opacity is None else GHOST_COLOUR,
                dimensions=(UPPER_ARM_M, ARM_WIDTH_M, ARM_WIDTH_M),
                position=(UPPER_ARM_M / 2, 0.0, 0.0),
                opacity=opacity,
            )
        along, side = DELTOID_OFFSET_M
        self._deltoids = tuple(
            scene.add_icosphere(
                f"{ROOT}/arm/{name}",
                radius=DELTOID_RADIUS_M,
                color=RELAXED,
                position=(along, sign * side, 0.0),
            )
            for name, sign in (("anterior_deltoid", 1.0), ("posterior_deltoid", -1.0))
        )
        self._range: tuple[viser.SceneNodeHandle, ...] = ()
        self._range_of: tuple[float, float] | None = None
        self._shown: dict[str, float] = {}
        self._colours = [RELAXED, RELAXED]
        self._moved_at: float | None = None

    def refresh(self, frame: LiveFrame) -> None:
        t = newest(frame.window, "t")
        if (
            t is not None
            and self._moved_at is not None
            and 0.0 <= t - self._moved_at < MOVE_PERIOD_S
        ):
            return  # moved less than a period ago (a new session's ticks start again from 0)
        self._moved_at = t
        with self._client.atomic():  # the arm, its ghost and colours move together
            self._update(frame)

    def _update(self, frame: LiveFrame) -> None:
        fact = self._facts.of(frame)
        if fact is not None and fact.angle_range_rad != self._range_of:
            self._draw_range(*fact.angle_range_rad)
        window = frame.window
        theta = self._changed(window, "theta")
        if theta is not None:
            self._arm.wxyz = yaw(theta)
        theta_ref = self._changed(window, "theta_ref")
        if theta_ref is not None:
            self._ghost.wxyz = yaw(theta_ref)
        for muscle, deltoid in enumerate(self._deltoids, start=1):
            colour = recruitment_colour(newest(window, f"lambda_hat{muscle}"))
            if colour != self._colours[muscle - 1]:  # sent only when it shows a change
                self._colours[muscle - 1] = colour
                deltoid.color = colour

    def _changed(self, window: Mapping[str, np.ndarray], field: str) -> float | None:
        """The newest value of ``field`` if it differs from the one shown by
        :data:`VISIBLE_STEP_RAD` or more (else None)."""
        value = newest(window, field)
        shown = self._shown.get(field)
        if value is None or (shown is not None and abs(value - shown) < VISIBLE_STEP_RAD):
            return None
        self._shown[field] = value
        return value

    def _draw_range(self, low: float, high: float) -> None:
        for handle in self._range:
            handle.remove()
        self._range = (
            self._scene.add_spline_catmull_rom(
                f"{ROOT}/range/arc", points=range_arc(low, high), color=RANGE_COLOUR,
                thickness=0.006,
            ),
            self._scene.add_line_segments(
                f"{ROOT}/range/limits", points=range_limits(low, high), colors=RANGE_COLOUR,
                thickness=0.004,
            ),
        )  # fmt: skip
        self._range_of = (low, high)


def build(context: PanelContext) -> ArmView:
    return ArmView(context)
