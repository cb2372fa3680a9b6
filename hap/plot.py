"""A picture of a roadmap: pose positions in 3D coloured by subspace, with the obstacles.

Each dot is a grid position of the roadmap (the largest subspace). Its size grows with
the number of orientations the roadmap holds there. Positions of the other subspaces are
crosses in their own colour, and poses in no subspace are grey crosses. Obstacles are
translucent boxes (the table pale).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from cbl_core.atomic import atomic_path

from .roadmap import Roadmap


def _box_faces(centre, half, rot):
    c, h, R = np.asarray(centre), np.asarray(half), np.asarray(rot)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    v = corners @ R.T + c
    idx = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    return [[v[i] for i in f] for f in idx]


def plot_roadmap(rm: Roadmap, out_file) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(9, 7), dpi=110)
    ax = fig.add_subplot(projection="3d")
    colours = plt.get_cmap("tab10")
    n_sub = int(rm.subspace.max()) + 1 if (rm.subspace >= 0).any() else 0
    n_orient = max(1, len(rm.meta["space"]["orientations"]))
    order = [rm.roadmap_subspace] + [s for s in range(n_sub) if s != rm.roadmap_subspace] + [-1]
    for s in order:
        m = rm.subspace == s
        if not m.any():
            continue
        pos, counts = np.unique(np.round(rm.poses[m, :3], 6), axis=0, return_counts=True)
        label = "no subspace" if s < 0 else f"subspace {s}" + (" (roadmap)" if s == rm.roadmap_subspace else "")
        main = s == rm.roadmap_subspace
        ax.scatter(*pos.T, s=(6 + 30 * counts / n_orient) if main else 25,
                   marker="o" if main else "x", color="0.5" if s < 0 else colours(s % 10),
                   alpha=0.75 if main else 1.0, label=f"{label}: {int(m.sum())} poses", depthshade=False)
    for b in rm.meta["space"]["obstacles"]:
        faces = _box_faces(b["centre"], b["half"], b["rot"])
        table = b["name"] == "table"
        ax.add_collection3d(Poly3DCollection(faces, alpha=0.06 if table else 0.3,
                                             facecolor="tan" if table else "tab:red", edgecolor="0.5"))
    pos = rm.poses[:, :3]
    lo = np.minimum(pos.min(0), 0) - 0.05
    hi = pos.max(0) + 0.05
    ax.set_xlim(lo[0], hi[0]), ax.set_ylim(-max(abs(lo[1]), hi[1]), max(abs(lo[1]), hi[1]))
    ax.set_zlim(0, hi[2])
    ax.set_xlabel("x (m)"), ax.set_ylabel("y (m)"), ax.set_zlabel("z (m)")
    ax.scatter([0], [0], [0], marker="^", s=80, color="k", label="robot base")
    ax.set_title(f"HAP roadmap, {rm.task}: {len(rm.poses)} poses, eps {rm.meta['params']['epsilon']} rad, "
                 f"{rm.meta['space']['resolution']} m grid", fontsize=10)
    ax.legend(loc="upper left", fontsize=8)
    ax.view_init(elev=22, azim=-60)
    out_file = Path(out_file)
    with atomic_path(out_file) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    plt.close(fig)
