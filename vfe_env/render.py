"""``render_mode="rgb_array"``: the camera image beside a top-down map of the room.

The map shows the room and its interior walls (dark grey, doorways open), every object's footprint
filled in its class colour (the target class outlined in black), the robot's true path and pose, and
the mapper's landmarks: each a pie of its class belief b_j(c) (one slice per class with belief above
2 %, in the class colours, so a landmark torn between a table and a desk shows both), inside a black
ring whose thickness grows with the belief that the landmark is the target. Drawn with Pillow (fast
enough for video: a few ms per frame).
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

from vfe_env.colours import class_colour


def compose_frame(env, map_size: int = 288) -> np.ndarray:
    """(H, W, 3) uint8: camera RGB (scaled to the map's height) | top-down map | legend strip."""
    cam = Image.fromarray(env._rgb)
    scale = map_size / cam.height
    cam = cam.resize((max(1, int(round(cam.width * scale))), map_size), Image.NEAREST)
    top = _top_down(env, map_size)
    legend = _legend(env, map_size)
    out = Image.new("RGB", (cam.width + top.width + legend.width, map_size), (255, 255, 255))
    out.paste(cam, (0, 0))
    out.paste(top, (cam.width, 0))
    out.paste(legend, (cam.width + top.width, 0))
    return np.asarray(out)


def _top_down(env, size: int) -> Image.Image:
    room = env.room
    w, d = room.size
    margin = 8
    s = (size - 2 * margin) / max(w, d)
    img = Image.new("RGB", (size, size), (250, 250, 248))
    dr = ImageDraw.Draw(img)

    def px(xy):
        xy = np.atleast_2d(xy)
        return [(margin + x * s, size - margin - y * s) for x, y in xy]

    dr.rectangle([margin, size - margin - d * s, margin + w * s, size - margin], outline=(60, 60, 60), width=2)
    for x0, y0, x1, y1 in getattr(room, "walls", ()):
        (ax, ay), (bx, by) = px([[x0, y1], [x1, y0]])
        dr.rectangle([ax, ay, max(bx, ax + 1), max(by, ay + 1)], fill=(60, 60, 60))
    for obj in room.objects:
        outline = (0, 0, 0) if obj.class_id == env.target else (90, 90, 90)
        dr.polygon(px(obj.corners()), fill=class_colour(obj.class_id), outline=outline,
                   width=3 if obj.class_id == env.target else 1)
    if len(env._path) > 1:
        dr.line(px(np.array(env._path)), fill=(40, 40, 40), width=1)
    # landmarks (mapper frame -> world)
    for lm in env.mapper.landmarks:
        (cx, cy), = px(env.world_from_map(lm.position[None]))
        r = 4 + 3 * min(1.0, lm.n_obs / 5.0)
        colour = class_colour(lm.label) if lm.label >= 0 else (120, 120, 120)
        belief = np.exp(lm.class_logbelief) if lm.class_logbelief is not None else None
        p_target = float(belief[env.target]) if belief is not None else 0.0
        ring = 1 + int(round(3 * p_target))
        dr.ellipse([cx - r - ring, cy - r - ring, cx + r + ring, cy + r + ring], fill=(0, 0, 0))
        dr.ellipse([cx - r, cy - r, cx + r, cy + r], fill=colour)
        if belief is not None:  # the class belief as a pie, from 12 o'clock clockwise
            start = -90.0
            for c in np.flatnonzero(belief > 0.02):
                extent = 360.0 * float(belief[c]) / float(belief[belief > 0.02].sum())
                dr.pieslice([cx - r, cy - r, cx + r, cy + r], start, start + extent, fill=class_colour(int(c)))
                start += extent
    # robot: disc + heading + field of view
    x, y, yaw = env._pose
    (rx, ry), = px([x, y])
    rr = env.cfg.robot.radius * s
    half = math.radians(env.camera.fov_x) / 2
    for a in (yaw - half, yaw + half):
        (fx, fy), = px([x + 1.5 * math.cos(a), y + 1.5 * math.sin(a)])
        dr.line([(rx, ry), (fx, fy)], fill=(200, 200, 200), width=1)
    dr.ellipse([rx - rr, ry - rr, rx + rr, ry + rr], fill=(30, 30, 30))
    (hx, hy), = px([x + 0.35 * math.cos(yaw), y + 0.35 * math.sin(yaw)])
    dr.line([(rx, ry), (hx, hy)], fill=(255, 60, 60), width=3)
    return img


def _legend(env, height: int) -> Image.Image:
    img = Image.new("RGB", (120, height), (255, 255, 255))
    dr = ImageDraw.Draw(img)
    dr.text((6, 4), f"target: {env.classes[env.target]}", fill=(0, 0, 0))
    dr.text((6, 18), f"step {env._steps}", fill=(0, 0, 0))
    for i, name in enumerate(env.classes):
        y0 = 38 + 16 * i
        dr.rectangle([6, y0, 18, y0 + 12], fill=class_colour(i))
        dr.text((24, y0), name, fill=(0, 0, 0))
    return img
