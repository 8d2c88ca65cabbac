"""A picture of paths in a scene: 3D view and top view, obstacles drawn from the MJCF boxes."""

from __future__ import annotations

import itertools

import numpy as np

from pathmod.space import quat_to_matrix


def _world_boxes(scene):
    """(corners 8x3) of every box geom not on the agent."""
    import mujoco
    m = scene.model
    out = []
    agent = set(int(g) for g in scene.agent_geoms)
    for g in range(m.ngeom):
        if g in agent or m.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
            continue
        R = quat_to_matrix(m.geom_quat[g])
        if m.geom_bodyid[g] != 0:  # static bodies: compose with the body's pose
            b = m.geom_bodyid[g]
            Rb = quat_to_matrix(m.body_quat[b])
            pos, R = m.body_pos[b] + Rb @ m.geom_pos[g], Rb @ R
        else:
            pos = m.geom_pos[g]
        signs = np.array(list(itertools.product((-1, 1), repeat=3)), dtype=float)
        out.append(pos + (signs * m.geom_size[g]) @ R.T)
    return out


def plot_paths(scene, paths: dict, filename: str, title: str = "", colliding: dict | None = None) -> str:
    """``paths``: label -> N x 7 states (SE(3)); writes a PNG with a 3D and a top view (its
    ``Description`` text names each path drawn and its node count).
    ``colliding``: label -> boolean mask of that path's nodes in collision (drawn as crosses)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(13, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    faces_idx = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    for c in _world_boxes(scene):
        ax3.add_collection3d(Poly3DCollection([c[list(f)] for f in faces_idx], facecolor=(0.7, 0.6, 0.5, 0.12),
                                              edgecolor=(0.5, 0.4, 0.3, 0.3), linewidth=0.3))
        xy = c[:, :2]
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        ax2.add_patch(Polygon([lo, (hi[0], lo[1]), hi, (lo[0], hi[1])], closed=True,
                              facecolor=(0.7, 0.6, 0.5, 0.25), edgecolor=(0.5, 0.4, 0.3, 0.6), linewidth=0.5))
    colors = ["tab:red", "tab:green", "tab:blue", "tab:purple"]
    widths = [2.6, 1.0, 1.0, 1.0]  # the first path wide and light underneath, so both show
    alphas = [0.45, 1.0, 1.0, 1.0]
    for k, ((label, q), col) in enumerate(zip(paths.items(), colors)):
        q = np.asarray(q)
        kw = dict(color=col, linewidth=widths[k], alpha=alphas[k], label=label)
        ax3.plot(q[:, 0], q[:, 1], q[:, 2], **kw)
        ax2.plot(q[:, 0], q[:, 1], **kw)
        bad = (colliding or {}).get(label)
        if bad is not None and np.any(bad):
            c = q[np.asarray(bad)]
            ax3.scatter(c[:, 0], c[:, 1], c[:, 2], marker="x", s=12, color=col, label=f"{label}: in collision")
            ax2.scatter(c[:, 0], c[:, 1], marker="x", s=12, color=col, label=f"{label}: in collision")
    for ax in (ax2,):
        ax.set_xlabel("x"); ax.set_ylabel("y"); ax.set_title("top view (x-y)")
        ax.legend(loc="upper right", fontsize=8)
        ax.autoscale_view()
    lo, hi = np.asarray(scene.space.low), np.asarray(scene.space.high)
    ax3.set_xlim(lo[0], hi[0]); ax3.set_ylim(lo[1], hi[1]); ax3.set_zlim(lo[2], hi[2])
    ax3.set_box_aspect(np.maximum(hi - lo, 1e-9) / np.max(hi - lo) + [0, 0.15, 0.15])
    ax3.set_xlabel("x"); ax3.set_ylabel("y"); ax3.set_zlabel("z")
    ax3.set_title("3D")
    ax3.legend(loc="upper left", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    # what was drawn, readable from the file (PNG text chunk "Description"): a test can check it
    drawn = "; ".join(f"{label}: {len(q)} nodes" for label, q in paths.items())
    fig.savefig(filename, dpi=110, metadata={"Description": f"paths: {drawn}"})
    plt.close(fig)
    return filename
