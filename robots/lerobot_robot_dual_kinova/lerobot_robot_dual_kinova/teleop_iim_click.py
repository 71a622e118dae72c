"""Teleoperator ``iim_click``: a person picks the macro action on the top image (the paper's human
demonstrator).

The connected ``dual_kinova`` robot (sim or real, found through ``sim_backend.connected_robot``) supplies its
last top image, the top camera's calibration and a depth source. The person clicks grasp point(s) in an OpenCV
window and presses keys:

====  =====================================================================================================
key   meaning
====  =====================================================================================================
1     p1: the right arm grasps at the last click
2     p2: both arms grasp at the last two clicks (the click further right, in table x, goes to the right arm)
e     end (insert-and-lift): the last two clicks are the two ring centres (see ``action_from_state``)
a s d place after p1 / p2: left / stay / right
z x   turn the grasp yaw by -/+ ``yaw_step_deg``
r     forget the clicks and the choices
q Esc abort (raises ``KeyboardInterrupt``: lerobot-record then stops and keeps the finished episodes)
====  =====================================================================================================

The action is complete once a kind is chosen with enough clicks and, for p1 / p2, a place side. Pixels become
table points through the top calibration and a grasp depth: the 3-D point seen at the pixel (sim: the depth
render, i.e. the film under the pixel; real robot: the D435i depth of the top view), lowered by
``grasp_below`` as the expert does; without depth, the ray meets the plane ``z = fallback_grasp_z``.

Event handling is a pure function of scripted events (:func:`apply_event`, :func:`run_events`), so tests and
scripts drive it without a window (``IimClickTeleop.queue_events``). With a display (``DISPLAY``, e.g. a
virtual one from Xvfb) the top image is shown in an OpenCV HighGUI window when this OpenCV build has GUI
support, else in a Tk window drawn by the same OpenCV code (:func:`render_frame`). The fallback exists because
LeRobot pins ``opencv-python-headless``, which has no HighGUI, and installing ``opencv-python`` beside it
overwrites the same ``cv2`` package; Tk ships with Python. Both windows feed the same :func:`apply_event`.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from iim_lerobot.task import actions as A
from lerobot.teleoperators.config import TeleoperatorConfig

from .teleop_common import MacroActionTeleop

Event = tuple  # ("click", u, v) in top-image pixel coordinates, or ("key", "1")
KIND_KEYS = {"1": A.Primitive.P1, "2": A.Primitive.P2, "e": A.Primitive.END}
PLACE_KEYS = {"a": A.PlaceSide.LEFT, "s": A.PlaceSide.STAY, "d": A.PlaceSide.RIGHT}
CLICKS_NEEDED = {A.Primitive.P1: 1, A.Primitive.P2: 2, A.Primitive.END: 2}
MIN_GRASP_Z = 0.004  # m: the expert's lowest grasp (fingertips just above the table)
RING_DROP = 0.04  # m: from the handle's top edge (what a person clicks from above) to the ring centre


@dataclass(frozen=True)
class ClickState:
    """What the person has chosen so far."""

    clicks: tuple[tuple[float, float], ...] = ()
    kind: A.Primitive | None = None
    place: A.PlaceSide | None = None
    yaw: float = 0.0
    aborted: bool = False

    @property
    def complete(self) -> bool:
        if self.kind is None or len(self.clicks) < CLICKS_NEEDED[self.kind]:
            return False
        return self.kind is A.Primitive.END or self.place is not None


def apply_event(state: ClickState, event: Event, yaw_step_deg: float = 22.5) -> ClickState:
    """The state after one event (pure)."""
    if event[0] == "click":
        return replace(state, clicks=(*state.clicks, (float(event[1]), float(event[2]))))
    if event[0] != "key":
        raise ValueError(f"unknown event {event!r}; use ('click', u, v) or ('key', k)")
    k = str(event[1]).lower()
    if k in KIND_KEYS:
        return replace(state, kind=KIND_KEYS[k])
    if k in PLACE_KEYS:
        return replace(state, place=PLACE_KEYS[k])
    if k in ("z", "x"):
        step = np.radians(yaw_step_deg) * (1 if k == "x" else -1)
        return replace(state, yaw=float((state.yaw + step + np.pi) % (2 * np.pi) - np.pi))
    if k == "r":
        return ClickState()
    if k in ("q", "esc", "\x1b"):
        return replace(state, aborted=True)
    return state  # other keys are ignored


def action_from_state(state: ClickState, to_point: Callable[[tuple[float, float]], np.ndarray]) -> np.ndarray:
    """The macro-action vector of a complete state; ``to_point(uv)`` maps a pixel to its table point (m).
    End: the last two clicks are the ring centres (the one further right goes to the right gripper), each
    ``RING_DROP`` below the surface point clicked, and each gripper enters horizontally towards the other
    ring (a handle's opening faces the other handle)."""
    if not state.complete:
        raise ValueError(f"incomplete choice: {state}")
    kind = state.kind
    assert kind is not None
    n = CLICKS_NEEDED[kind]
    pts = [np.asarray(to_point(uv), float) for uv in state.clicks[-n:]]
    if kind is A.Primitive.P1:
        a = A.MacroAction(kind, R=pts[0], theta_R=state.yaw, place=state.place or A.PlaceSide.STAY)
    else:
        right, left = sorted(pts, key=lambda p: -p[0])
        if kind is A.Primitive.P2:
            a = A.MacroAction(kind, R=right, theta_R=state.yaw, L=left, theta_L=state.yaw,
                              place=state.place or A.PlaceSide.STAY)  # fmt: skip
        else:
            right = right - [0, 0, RING_DROP]
            left = left - [0, 0, RING_DROP]
            d = left[:2] - right[:2]
            d = d / max(np.linalg.norm(d), 1e-9)
            n_r = np.array([d[0], d[1], 0.0])
            a = A.MacroAction(kind, R=right, L=left, n_R=n_r, n_L=-n_r)
    v = A.encode(a)
    for sl in (A.R, A.L):
        v[sl] = np.clip(v[sl], A.WORKSPACE_LOW, A.WORKSPACE_HIGH)
    return v


def run_events(
    events: Iterable[Event],
    to_point: Callable[[tuple[float, float]], np.ndarray],
    state: ClickState | None = None,
    yaw_step_deg: float = 22.5,
) -> tuple[np.ndarray | None, ClickState]:
    """Fold events until the choice is complete: (action vector or None when the events ran out, state).
    Raises ``KeyboardInterrupt`` on abort."""
    s = state or ClickState()
    for ev in events:
        s = apply_event(s, ev, yaw_step_deg)
        if s.aborted:
            raise KeyboardInterrupt("iim_click: aborted by the person")
        if s.complete:
            return action_from_state(s, to_point), s
    return None, s


def pixel_to_table(
    uv: tuple[float, float],
    calibration: Any,
    surface_point: Callable[[tuple[float, float]], np.ndarray | None],
    grasp_below: float = 0.01,
    fallback_grasp_z: float = 0.02,
) -> np.ndarray:
    """Table point of a grasp at top-image pixel ``uv``: the surface seen there lowered by ``grasp_below``
    (never below ``MIN_GRASP_Z``), or without depth the pixel's ray at ``z = fallback_grasp_z``."""
    p = surface_point(uv)
    if p is not None and np.all(np.isfinite(p)):
        return np.array([p[0], p[1], max(float(p[2]) - grasp_below, MIN_GRASP_Z)])
    c = calibration.camera_center
    ray = calibration.backproject(np.array([uv], float), np.array([1.0]))[0] - c
    if abs(ray[2]) < 1e-9:
        raise ValueError(f"pixel {uv} looks parallel to the table")
    t = (fallback_grasp_z - c[2]) / ray[2]
    return c + t * ray


WINDOW_TITLE = "iim_click: click grasp points; 1/2/e kind, a/s/d place, z/x yaw, r reset, q quit"


def window_backend() -> str | None:
    """``"opencv"`` when a display exists and this OpenCV build can open windows, ``"tk"`` when a display
    exists but OpenCV is headless (the build LeRobot installs) and tkinter is there, else None."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return None
    try:
        import cv2

        cv2.namedWindow("iim_click probe")
        cv2.destroyWindow("iim_click probe")
        return "opencv"
    except Exception:  # noqa: BLE001 - headless OpenCV raises cv2.error
        pass
    if os.environ.get("DISPLAY") and importlib.util.find_spec("tkinter") is not None:
        return "tk"
    return None


def render_frame(image: np.ndarray, state: ClickState, scale: int) -> np.ndarray:
    """The window's BGR frame: the RGB top image enlarged ``scale`` times (nearest pixel, so a window pixel
    maps back to one image pixel), the last two clicks circled, and the current choice written on it."""
    import cv2

    big = cv2.resize(
        np.ascontiguousarray(image[..., ::-1]), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST
    )
    for u, v in state.clicks[-2:]:
        cv2.circle(big, (int(u * scale), int(v * scale)), 2 * scale, (0, 0, 255), 2)
    kind = state.kind.name if state.kind is not None else "-"
    place = state.place.name if state.place is not None else "-"
    text = f"kind {kind}  place {place}  yaw {np.degrees(state.yaw):.0f}"
    cv2.putText(big, text, (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
    return big


def window_click(x: int, y: int, scale: int) -> Event:
    """The click event of window pixel (x, y): the centre of that window pixel in top-image pixels."""
    return ("click", (x + 0.5) / scale, (y + 0.5) / scale)


@TeleoperatorConfig.register_subclass("iim_click")
@dataclass
class IimClickTeleopConfig(TeleoperatorConfig):
    """``--teleop.type=iim_click``.

    Args:
        robot_id: the ``--robot.id`` of the robot whose top view is clicked (``None``: the only
            connected one).
        grasp_below: m below the surface seen at the pixel where the jaws close (the expert's 1 cm).
        fallback_grasp_z: grasp height (m) when there is no depth.
        yaw_step_deg: yaw change per z / x key.
        window_scale: the top image is shown this many times larger.
    """

    robot_id: str | None = None
    grasp_below: float = 0.01
    fallback_grasp_z: float = 0.02
    yaw_step_deg: float = 22.5
    window_scale: int = 4


class IimClickTeleop(MacroActionTeleop):
    """A person clicks the action on the top view; see the module docstring."""

    config_class = IimClickTeleopConfig
    name = "iim_click"

    def __init__(self, config: IimClickTeleopConfig):
        super().__init__(config)
        self._queue: list[Event] = []
        self.last_state = ClickState()

    def queue_events(self, events: Iterable[Event]) -> None:
        """Scripted events for the next ``get_action`` calls (used instead of the window while queued)."""
        self._queue.extend(events)

    def _to_point(self, robot: Any, calibration: Any) -> Callable[[tuple[float, float]], np.ndarray]:
        c = self.config
        return lambda uv: pixel_to_table(
            uv, calibration, robot.surface_point, c.grasp_below, c.fallback_grasp_z
        )

    def get_action(self) -> dict[str, float]:
        self.require_connected()
        from .sim_backend import connected_robot

        robot = connected_robot(self.config.robot_id)
        image, cal = robot.top_view()
        to_point = self._to_point(robot, cal)
        vec = None
        if self._queue:
            events, self._queue = self._queue, []
            vec, self.last_state = run_events(events, to_point, yaw_step_deg=self.config.yaw_step_deg)
            if vec is None:
                raise ValueError(
                    f"iim_click: the scripted events did not complete an action ({self.last_state})"
                )
        else:
            backend = window_backend()
            if backend is None:
                raise RuntimeError(
                    "iim_click needs a display (DISPLAY; a virtual one: `Xvfb :99 &` and DISPLAY=:99) "
                    "or scripted events (queue_events)"
                )
            window = self._opencv_window if backend == "opencv" else self._tk_window
            vec, self.last_state = window(image, to_point)
        return self.as_action(vec)

    def _opencv_window(self, image: np.ndarray, to_point: Callable) -> tuple[np.ndarray, ClickState]:
        import cv2

        scale = max(1, int(self.config.window_scale))
        events: list[Event] = []

        def on_mouse(ev: int, x: int, y: int, flags: int, param: Any) -> None:
            if ev == cv2.EVENT_LBUTTONDOWN:
                events.append(window_click(x, y, scale))

        cv2.namedWindow(WINDOW_TITLE)
        cv2.setMouseCallback(WINDOW_TITLE, on_mouse)
        state = ClickState()
        try:
            while True:
                while events:
                    state = apply_event(state, events.pop(0), self.config.yaw_step_deg)
                cv2.imshow(WINDOW_TITLE, render_frame(image, state, scale))
                key = cv2.waitKey(30) & 0xFF
                if key != 255:
                    state = apply_event(
                        state, ("key", "esc" if key == 27 else chr(key)), self.config.yaw_step_deg
                    )
                if state.aborted:
                    raise KeyboardInterrupt("iim_click: aborted by the person")
                if state.complete:
                    return action_from_state(state, to_point), state
        finally:
            cv2.destroyWindow(WINDOW_TITLE)

    def _tk_window(self, image: np.ndarray, to_point: Callable) -> tuple[np.ndarray, ClickState]:
        import base64
        import tkinter as tk

        import cv2

        scale = max(1, int(self.config.window_scale))
        root = tk.Tk()
        root.title(WINDOW_TITLE)
        label = tk.Label(root, borderwidth=0, highlightthickness=0)
        label.pack()
        box: dict[str, Any] = {"state": ClickState()}

        def show() -> None:
            ok, png = cv2.imencode(".png", render_frame(image, box["state"], scale))
            photo = tk.PhotoImage(data=base64.b64encode(png.tobytes()), format="png")
            label.configure(image=photo)
            label.image = photo  # Tk drops an image that Python no longer references

        def on_event(ev: Event) -> None:
            box["state"] = apply_event(box["state"], ev, self.config.yaw_step_deg)
            if box["state"].aborted or box["state"].complete:
                root.quit()
            else:
                show()

        def on_key(e: Any) -> None:
            if e.keysym == "Escape":
                on_event(("key", "esc"))
            elif e.char:
                on_event(("key", e.char))

        label.bind("<Button-1>", lambda e: on_event(window_click(e.x, e.y, scale)))
        root.bind("<Key>", on_key)
        root.protocol("WM_DELETE_WINDOW", lambda: on_event(("key", "q")))
        show()
        root.focus_force()
        try:
            root.mainloop()
        finally:
            root.destroy()
        state = box["state"]
        if state.aborted:
            raise KeyboardInterrupt("iim_click: aborted by the person")
        return action_from_state(state, to_point), state


__all__ = [
    "ClickState",
    "IimClickTeleop",
    "IimClickTeleopConfig",
    "action_from_state",
    "apply_event",
    "render_frame",
    "window_backend",
    "window_click",
    "pixel_to_table",
    "run_events",
]
