"""Render a PNG grid of procedural meshes: one row per class, a few seeded instances per row.

    python scripts/procedural_gallery.py --out gallery.png [--per-class 6] [--seed 0] [--classes chair table]

Views look at the object's front (-y) from the left and above, with flat shading by face normal.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402

from vfe.catalogue import MODELNET10_CLASSES  # noqa: E402
from vfe.meshes.procedural import generate, items  # noqa: E402


def draw(ax, mesh, title: str, elev: float, azim: float) -> None:
    normals = mesh.face_normals
    e, a = np.radians(elev), np.radians(azim)
    eye = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    front = normals @ eye > 0.0  # back-face culling: also shows inverted triangles as holes
    tris = mesh.vertices[mesh.faces[front]]
    normals = normals[front]
    light = np.array([-0.4, -0.7, 0.6])
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.clip(normals @ light, 0.0, 1.0)
    colours = np.column_stack([0.55 * shade, 0.65 * shade, 0.85 * shade, np.ones_like(shade)])
    ax.add_collection3d(Poly3DCollection(tris, facecolors=colours, edgecolors="none"))
    lo, hi = mesh.bounds
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()
    ax.set_title(title, fontsize=7)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="PNG path to write")
    ap.add_argument("--per-class", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--classes", nargs="*", default=list(MODELNET10_CLASSES))
    ap.add_argument("--elev", type=float, default=22.0)
    ap.add_argument("--azim", type=float, default=-60.0)
    ap.add_argument("--dpi", type=int, default=110)
    args = ap.parse_args(argv)

    rows = args.classes
    cols = args.per_class
    fig = plt.figure(figsize=(1.9 * cols, 1.9 * len(rows)))
    recs = items(n_per_class=cols + 1, test_per_class=1, seed=args.seed, classes=tuple(rows))
    for i, cls in enumerate(rows):
        mine = [it for it in recs if it.class_name == cls][:cols]
        for j, it in enumerate(mine):
            ax = fig.add_subplot(len(rows), cols, i * cols + j + 1, projection="3d")
            mesh = generate(it.class_name, it.seed)
            variant = mesh.metadata.get("variant", "")
            label = f"{it.name}\n{variant[:42]}"
            draw(ax, mesh, label, args.elev, args.azim)
    fig.subplots_adjust(left=0, right=1, bottom=0, top=0.97, wspace=0.02, hspace=0.25)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=args.dpi)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
