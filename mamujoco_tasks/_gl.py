"""Picks MuJoCo's OpenGL backend for headless rendering.

MuJoCo reads `MUJOCO_GL` once, when `mujoco` is first imported, so the
choice has to be made before that: `mamujoco_tasks/__init__.py` imports this
module first. With `MUJOCO_GL` unset and no display (`DISPLAY` and
`WAYLAND_DISPLAY` both unset) it sets `MUJOCO_GL=osmesa` (software GL,
Debian package `libosmesa6`); set `MUJOCO_GL=egl` yourself for a GPU.
Where `mujoco` was imported before this package, `render.Renderer` creates
the context of this choice itself.
"""

from __future__ import annotations

import os

HEADLESS_DEFAULT = "osmesa"


def choose() -> str:
    """The GL backend in force (lower case; "" for MuJoCo's own default),
    setting `MUJOCO_GL` to `HEADLESS_DEFAULT` when it is unset and there is
    no display."""
    gl = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not gl and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ["MUJOCO_GL"] = gl = HEADLESS_DEFAULT
    return gl


choose()
