"""Pictures of recorded and repaired paths in a scene (``pathmod demo``).

(About 410 lines: the demo's pictures in one place: the scene's geometry, the poses drawn, the views.)

Made to be looked at: the raw device stream in red with its colliding nodes marked, the proxy
in orange, the live repair in thick green, the repair service's in dotted blue; start and goal
marked; the agent's body drawn at a few poses (where the path passes each obstacle), so a
rigid body's orientation shows (Hook-Rigid's 90 degree roll); units on every axis.

- SE(3) scenes: a top view (x-y) and a side view (x-z) in which each obstacle is drawn as its
  cut by the plane the path passes it at (a window or slot shows as the gap it is; projecting the
  whole wall would hide it), a 3D overview, and the colliding nodes and invalid edges per path.
- Jointed arms: the end effector's trace in the workspace (top and side views, obstacles cut at
  its height where it passes them, the arm's links drawn at a few poses), and the joint values
  against time.

Obstacles and bodies are every geom's box (its own size for boxes, its local bounding box for
other shapes), posed by MuJoCo's kinematics.
"""

from __future__ import annotations

import itertools

import numpy as np

#: label -> how that path is drawn (the demo's four paths; any other label gets a grey line)
STYLE = {
    "raw": dict(color="#d62728", lw=1.5, ls=(0, (5, 2)), z=4.5, name="raw device stream"),
    "proxy": dict(color="#ff9f1c", lw=1.1, ls="-", z=4, name="proxy (held out of obstacles)"),  # under the raw dashes
    "live repair": dict(color="#2ca02c", lw=3.2, ls="-", z=5, name="live repair"),
    "service repair": dict(color="#1f3b99", lw=1.4, ls=(0, (1, 1.2)), z=6, name="service repair"),
}
#: the units of the built-in scenes' lengths (MuJoCo's convention, metres, for any other MJCF)
UNITS = {"hook_rigid": "scene units"}
_SIGNS = np.array(list(itertools.product((-1, 1), repeat=3)), dtype=float)
_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if np.sum(_SIGNS[a] != _SIGNS[b]) == 1]


def _style(label: str) -> dict:
    return STYLE.get(label, dict(color="0.4", lw=1.0, ls="-", z=2, name=label))


def _boxes(m, d, geoms) -> list[np.ndarray]:
    """8 x 3 world corners of each geom's box (posed by ``d``)."""
    out = []
    for g in geoms:
        c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        R = d.geom_xmat[g].reshape(3, 3)
        out.append(d.geom_xpos[g] + (c + _SIGNS * h) @ R.T)
    return out


def _hull(p: np.ndarray) -> np.ndarray:
    """Convex hull (monotone chain) of 2D points, counter-clockwise."""
    p = np.unique(np.round(p, 12), axis=0)
    if len(p) < 3:
        return p
    p = p[np.lexsort((p[:, 1], p[:, 0]))]

    def cross(o, a, b) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def half(pts):
        h = []
        for q in pts.tolist():
            while len(h) >= 2 and cross(h[-2], h[-1], q) <= 0:
                h.pop()
            h.append(q)
        return h[:-1]
    return np.array(half(p) + half(p[::-1]))


def _section(corners: np.ndarray, axis: int, v: float, keep: tuple[int, int]) -> np.ndarray | None:
    """The polygon (in the ``keep`` coordinates) where the plane ``x[axis] = v`` cuts a box."""
    lo, hi = corners[:, axis].min(), corners[:, axis].max()
    if not lo <= v <= hi:
        return None
    pts = [corners[i] for i in range(8) if abs(corners[i, axis] - v) < 1e-12]
    for a, b in _EDGES:
        pa, pb = corners[a, axis], corners[b, axis]
        if (pa - v) * (pb - v) < 0:
            t = (v - pa) / (pb - pa)
            pts.append(corners[a] + t * (corners[b] - corners[a]))
    if len(pts) < 3:
        return None
    return _hull(np.array(pts)[:, list(keep)])


class _Kin:
    """MuJoCo kinematics of a scene's states: geom boxes, body positions, the end effector."""

    def __init__(self, scene):
        import mujoco
        self.mj, self.scene, self.m = mujoco, scene, scene.model
        self.d = mujoco.MjData(self.m)
        m = self.m
        agent = set(int(g) for g in scene.agent_geoms)
        flat = (int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_HFIELD))
        self.agent_geoms = [g for g in range(m.ngeom) if g in agent and int(m.geom_type[g]) not in flat]
        self.world_geoms = [g for g in range(m.ngeom) if g not in agent and int(m.geom_type[g]) not in flat]
        self.bodies = [int(b) for b in scene.agent_bodies]
        # the end effector: the agent body deepest in the tree (an arm's hand)
        depth = lambda b: 0 if b == 0 else 1 + depth(int(m.body_parentid[b]))  # noqa: E731
        self.tip = max(self.bodies, key=depth)

    def pose(self, q) -> None:
        self.d.qpos[:] = self.scene.full_qpos(np.asarray(q, float))
        self.mj.mj_kinematics(self.m, self.d)

    def obstacles(self) -> list[np.ndarray]:
        self.pose(self.m.qpos0[self.scene.qpos_adr])  # static obstacles: any pose of the agent
        return _boxes(self.m, self.d, self.world_geoms)

    def body(self, q) -> list[np.ndarray]:
        self.pose(q)
        return _boxes(self.m, self.d, self.agent_geoms)

    def tips(self, states) -> np.ndarray:
        out = np.empty((len(states), 3))
        for i, q in enumerate(states):
            self.pose(q)
            out[i] = self.d.xpos[self.tip]
        return out


def _arc(p: np.ndarray) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    return s / s[-1] if s[-1] > 0 else np.linspace(0, 1, len(p))


def _pose_nodes(pos: np.ndarray, obstacles: list[np.ndarray], extra: int = 2) -> list[int]:
    """Nodes to draw the body at: where the path passes nearest each obstacle, and its ends."""
    idx = {0, len(pos) - 1}
    for c in obstacles:
        centre = c.mean(axis=0)
        idx.add(int(np.argmin(np.linalg.norm(pos - centre, axis=1))))
    s = _arc(pos)
    idx.update(int(np.searchsorted(s, f)) for f in np.linspace(0, 1, extra + 2)[1:-1])
    keep, last = [], -1.0
    for i in sorted(idx):  # at most one pose per 1/20 of the path
        if not keep or s[i] - last > 0.05 or i == len(pos) - 1:
            keep.append(min(i, len(pos) - 1))
            last = s[i]
    return keep


def _cut_plane(pos: np.ndarray, corners: np.ndarray, axis: int) -> float:
    """Where to cut an obstacle for a view along ``axis``: the path's coordinate where it passes it."""
    centre = corners.mean(axis=0)
    return float(pos[int(np.argmin(np.linalg.norm(pos - centre, axis=1))), axis])


def _draw_view(ax, kin, obstacles, traces, bodies, keep, axis, unit, colliding, ref, end_marks=True):
    """One 2D view (coordinates ``keep``, obstacles cut along ``axis`` at the reference path)."""
    from matplotlib.patches import Polygon
    for c in obstacles:
        poly = _section(c, axis, _cut_plane(ref, c, axis), keep)
        if poly is not None and len(poly) >= 3:
            ax.add_patch(Polygon(poly, closed=True, facecolor="#b59b7c", edgecolor="#6b5540", lw=0.8, alpha=0.85,
                                 zorder=1))
    for label, boxes in bodies:
        st = _style(label)
        for k, (corners, bad) in enumerate(boxes):
            hull = _hull(corners[:, list(keep)])
            if len(hull) >= 3:  # colliding poses light with a strong outline, valid ones filled above them
                ax.add_patch(Polygon(hull, closed=True, facecolor=st["color"], alpha=0.22 if bad else 0.4,
                                     edgecolor=st["color"], lw=1.2 if bad else 0.8, zorder=1.5 if bad else 2))
    for label, p in traces.items():
        st = _style(label)
        ax.plot(p[:, keep[0]], p[:, keep[1]], color=st["color"], lw=st["lw"], ls=st["ls"], zorder=st["z"],
                solid_capstyle="round")
        bad = colliding.get(label)
        if bad is not None and np.any(bad):
            c = p[np.asarray(bad)]
            ax.scatter(c[:, keep[0]], c[:, keep[1]], marker="x", s=28, lw=1.4, color="#8b0000", zorder=7)
    if end_marks:
        a, b = ref[0], ref[-1]
        ax.scatter([a[keep[0]]], [a[keep[1]]], s=90, marker="o", facecolor="white", edgecolor="black", lw=1.6, zorder=9)
        ax.scatter([b[keep[0]]], [b[keep[1]]], s=160, marker="*", facecolor="gold", edgecolor="black", lw=1.0, zorder=9)
        ax.annotate("start", (a[keep[0]], a[keep[1]]), textcoords="offset points", xytext=(-6, 9), ha="right",
                    fontsize=9, weight="bold")
        ax.annotate("goal", (b[keep[0]], b[keep[1]]), textcoords="offset points", xytext=(6, 9), fontsize=9,
                    weight="bold")
    names = "xyz"
    ax.set_xlabel(f"{names[keep[0]]} ({unit})")
    ax.set_ylabel(f"{names[keep[1]]} ({unit})")
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, lw=0.3, alpha=0.5)


def _limits(ax, pts: np.ndarray, keep, pad: float):
    lo, hi = pts[:, keep].min(axis=0) - pad, pts[:, keep].max(axis=0) + pad
    if hi[1] - lo[1] > hi[0] - lo[0]:  # taller than wide (an arm's views): as it is
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        return
    # at least a sixth of the long side across: the obstacles' edges beside a path that runs
    # straight (a window's or slot's sides) stay in view
    mid, half = (lo[1] + hi[1]) / 2, max((hi[1] - lo[1]) / 2, (hi[0] - lo[0]) / 12)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(mid - half, mid + half)


def _legend_handles(paths: dict, metrics: dict):
    from matplotlib.lines import Line2D
    h = []
    for label in paths:
        st = _style(label)
        m = metrics.get(label)
        extra = ""
        if m is not None:
            ok = m.colliding_nodes == 0 and m.invalid_edges == 0
            extra = (f": valid, length {m.length:.3g}" if ok else
                     f": {m.colliding_nodes} colliding nodes, {m.invalid_edges} invalid edges")
        h.append(Line2D([], [], color=st["color"], lw=max(st["lw"], 1.5), ls=st["ls"], label=st["name"] + extra))
    h.append(Line2D([], [], color="#8b0000", marker="x", ls="none", markersize=7, mew=1.5,
                    label="node in collision"))
    h.append(Line2D([], [], marker="o", ls="none", markerfacecolor="white", markeredgecolor="black", label="start"))
    h.append(Line2D([], [], marker="*", ls="none", markerfacecolor="gold", markeredgecolor="black", markersize=11,
                    label="goal"))
    return h


def plot_paths(scene, paths: dict, filename: str, title: str = "", colliding: dict | None = None,
               metrics: dict | None = None, bodies: tuple = ("raw", "live repair"), times: dict | None = None) -> str:
    """``paths``: label -> N x D states (labels of ``STYLE`` are drawn as the demo's paths);
    ``colliding``: label -> boolean mask of that path's nodes in collision (marked with crosses);
    ``metrics``: label -> PathMetrics (in the legend and the bar chart); ``bodies``: the paths
    whose body is drawn at a few poses; ``times``: label -> seconds per node (arms' joint plot;
    default: the path's progress spread over the episode). Writes a PNG whose ``Description``
    text chunk names each path drawn and its node count."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    colliding, metrics = colliding or {}, metrics or {}
    paths = {k: np.asarray(v, float) for k, v in paths.items() if v is not None}
    kin = _Kin(scene)
    obstacles = kin.obstacles()
    se3 = scene.space.kind == "se3"
    unit = UNITS.get(scene.name, "m")
    ref_label = next((k for k in ("live repair", "service repair") if k in paths), next(iter(paths)))
    if se3:
        traces = {k: p[:, :3] for k, p in paths.items()}
    else:
        traces = {k: kin.tips(p) for k, p in paths.items()}
    ref = traces[ref_label]
    drawn_bodies = []
    for label in bodies:
        if label not in paths:
            continue
        q = paths[label]
        bad = np.asarray(colliding.get(label, np.zeros(len(q), bool)))
        if np.any(bad):  # the body where it is in trouble: a few of its colliding nodes
            hits = np.flatnonzero(bad)
            nodes = sorted(set(hits[np.linspace(0, len(hits) - 1, min(4, len(hits))).astype(int)].tolist()))
            states, flags = q[nodes], [True] * len(nodes)
        elif label == "raw":  # a raw path that does not collide: its line says enough
            continue
        else:  # a valid path's long edges: poses on its edges, where it passes each obstacle
            from pathmod.path import arc_lengths, resample
            dense = resample(q, scene.space, float(arc_lengths(q, scene.space)[-1]) / 300 + 1e-12)
            dense_tr = dense[:, :3] if se3 else kin.tips(dense)
            # an arm: start, two poses between, goal (its links at every obstacle would cover the view)
            states = dense[_pose_nodes(dense_tr, obstacles) if se3 else _pose_nodes(dense_tr, [], 2)]
            flags = [False] * len(states)
        drawn_bodies.append((label, [(c, f) for x, f in zip(states, flags) for c in kin.body(x)]))
    allpts = np.concatenate(list(traces.values()))
    body_pts = [c for _, bl in drawn_bodies for c, _ in bl]
    span = np.concatenate([allpts] + body_pts) if body_pts else allpts
    pad = 0.04 * float(np.max(span.max(axis=0) - span.min(axis=0)))

    fig = plt.figure(figsize=(15, 10.5 if se3 else 12))
    gs = fig.add_gridspec(3 if se3 else 2, 2, height_ratios=[1.0, 1.0, 1.1] if se3 else [1.4, 1.0],
                          width_ratios=[1.3, 1.0] if se3 else [1.0, 1.0], hspace=0.32, wspace=0.18,
                          top=0.88 if se3 else 0.85, bottom=0.05)
    fig.legend(handles=_legend_handles(paths, metrics), loc="upper center", bbox_to_anchor=(0.5, 0.955), ncol=4,
               fontsize=10, frameon=True)
    views = [((0, 1), 2, "top view (x-y), looking down"), ((0, 2), 1, "side view (x-z), looking along y")]
    for row, (keep, axis, name) in enumerate(views):
        ax = fig.add_subplot(gs[row, :] if se3 else gs[0, row])
        _draw_view(ax, kin, obstacles, traces, drawn_bodies, keep, axis, unit, colliding, ref)
        _limits(ax, span, list(keep), pad)
        if se3:
            ax.set_title(f"{name}: obstacles cut where the path passes them; the agent's body at a few poses",
                         fontsize=10)
        else:
            ax.set_title(f"{name}: the end effector's trace, the arm's links at a few poses;\n"
                         "obstacles cut at the height (depth) where the end effector passes them", fontsize=10)
        ax.xaxis.set_major_locator(MaxNLocator(12 if se3 else 6))
        ax.yaxis.set_major_locator(MaxNLocator(5 if se3 else 6))

    if se3:
        _overview_3d(fig, gs[2, 0], obstacles, traces, colliding, unit, span)
    else:
        _joints(fig, gs[1, 0], scene, paths, times)
    _bars(fig.add_subplot(gs[2 if se3 else 1, 1]), paths, metrics)
    if title:
        fig.suptitle(title, fontsize=13, weight="bold", y=0.985)
    overlaps = tick_overlaps(fig)
    # what was drawn, readable from the file (PNG text chunk "Description"): a test can check it
    drawn = "; ".join(f"{label}: {len(q)} nodes" for label, q in paths.items())
    marked = ", ".join(f"{label} {int(np.sum(colliding[label]))}" for label in paths if label in colliding)
    bodies_txt = ", ".join(f"{label} {len(bl)}" for label, bl in drawn_bodies)
    fig.savefig(filename, dpi=100, bbox_inches="tight",
                metadata={"Description": f"paths: {drawn}" + (f" | colliding nodes marked: {marked}" if marked else "")
                          + (f" | body boxes drawn: {bodies_txt}" if bodies_txt else "")
                          + f" | tick labels overlapping: {overlaps}"})
    plt.close(fig)
    return filename


def tick_overlaps(fig, pad: float = 1.0) -> int:
    """Pairs of tick labels of one axes (x, y and z together) whose boxes, grown by ``pad``
    pixels, overlap once drawn: 0 in a picture whose ticks can be read (the old 3D view's y ticks
    ran into each other and into the x axis's)."""
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    n = 0
    for ax in fig.axes:
        axes = [ax.xaxis, ax.yaxis] + ([ax.zaxis] if hasattr(ax, "zaxis") else [])
        boxes = []
        for a in axes:  # the labels drawn: ticks inside the axis's view (matplotlib keeps a few outside)
            lo, hi = sorted(a.get_view_interval())
            eps = 1e-9 * max(1.0, hi - lo)
            boxes += [t.label1.get_window_extent(r).padded(pad) for t in a.get_major_ticks()
                      if lo - eps <= t.get_loc() <= hi + eps and t.label1.get_visible() and t.label1.get_text()]
        n += sum(1 for i in range(len(boxes)) for j in range(i + 1, len(boxes)) if boxes[i].overlaps(boxes[j]))
    return n


def _overview_3d(fig, where, obstacles, traces, colliding, unit, span):
    from matplotlib.ticker import MaxNLocator
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    ax = fig.add_subplot(where, projection="3d")
    faces = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
    lo, hi = span.min(axis=0), span.max(axis=0)
    for c in obstacles:  # clipped to the paths' box: matplotlib's 3D axes do not clip
        c = np.clip(c, lo, hi)
        if np.any(np.ptp(c, axis=0) <= 0):
            continue
        ax.add_collection3d(Poly3DCollection([c[list(f)] for f in faces], facecolor=(0.7, 0.6, 0.5, 0.18),
                                             edgecolor=(0.45, 0.35, 0.25, 0.35), linewidth=0.3))
    for label, p in traces.items():
        st = _style(label)
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=st["color"], lw=min(st["lw"], 2.2), ls=st["ls"])
        bad = colliding.get(label)
        if bad is not None and np.any(bad):
            c = p[np.asarray(bad)]
            ax.scatter(c[:, 0], c[:, 1], c[:, 2], marker="x", s=14, color="#8b0000")
    mid, half = (lo + hi) / 2, (hi - lo) / 2 + 1e-9
    ax.set_xlim(mid[0] - half[0], mid[0] + half[0])
    ax.set_ylim(mid[1] - half[1], mid[1] + half[1])
    ax.set_zlim(mid[2] - half[2], mid[2] + half[2])
    ax.set_box_aspect((3, 1, 1))
    # few ticks: the short axes' labels ran into each other (tick_overlaps counts them)
    for a, n in ((ax.xaxis, 6), (ax.yaxis, 2), (ax.zaxis, 3)):
        a.set_major_locator(MaxNLocator(n))
    ax.tick_params(labelsize=7, pad=0)
    ax.set_xlabel(f"x ({unit})", fontsize=8, labelpad=6)
    ax.set_ylabel(f"y ({unit})", fontsize=8, labelpad=2)
    ax.set_zlabel(f"z ({unit})", fontsize=8, labelpad=0)
    ax.set_title("3D overview (zoomed to the paths)", fontsize=10)
    ax.view_init(elev=22, azim=-62)


def _joints(fig, where, scene, paths, times):
    sub = where.subgridspec(1, 1)
    ax = fig.add_subplot(sub[0])
    dim = scene.space.dim
    cmap = [f"C{j}" for j in range(dim)]
    dur = None
    if times and "proxy" in times:
        dur = float(times["proxy"][-1])
    for label, q in paths.items():
        st = _style(label)
        t = times.get(label) if times else None
        if t is None:
            t = _arc(q) * (dur if dur else 1.0)
        for j in range(dim):
            ax.plot(t, q[:, j], color=cmap[j], lw=max(0.8, st["lw"] * 0.6), ls=st["ls"], alpha=0.9)
    for j in range(dim):
        ax.plot([], [], color=cmap[j], lw=2, label=f"joint {j + 1}")
    ax.legend(loc="upper right", fontsize=8, ncol=min(dim, 4))
    ax.set_xlabel("time (s)" if dur else "progress along the path")
    ax.set_ylabel("joint value (rad)")
    ax.set_title("joints against time (line style: which path; repaired paths at constant speed over the "
                 "episode)", fontsize=9)
    ax.grid(True, lw=0.3, alpha=0.5)


def _bars(ax, paths, metrics):
    labels = [k for k in paths if k in metrics]
    x = np.arange(len(labels))
    cn = [metrics[k].colliding_nodes for k in labels]
    ie = [metrics[k].invalid_edges for k in labels]
    ax.bar(x - 0.2, cn, 0.38, color=[_style(k)["color"] for k in labels], edgecolor="black", lw=0.6,
           label="colliding nodes")
    ax.bar(x + 0.2, ie, 0.38, color=[_style(k)["color"] for k in labels], edgecolor="black", lw=0.6, hatch="//",
           alpha=0.6, label="invalid edges")
    top = max([1] + cn + ie)
    for i, k in enumerate(labels):
        ok = cn[i] == 0 and ie[i] == 0
        ax.text(x[i], top * 0.06 if ok else max(cn[i], ie[i]) + top * 0.03,
                "valid" if ok else f"{cn[i]} / {ie[i]}", ha="center", fontsize=10,
                weight="bold", color="#1a7f1a" if ok else "#8b0000")
    ax.set_xticks(x, [_style(k)["name"].split(" (")[0].replace(" device stream", "") for k in labels], fontsize=9)
    ax.set_ylim(0, top * 1.25)
    ax.set_ylabel("count")
    ax.set_title("colliding nodes / invalid edges per path", fontsize=10)
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(True, axis="y", lw=0.3, alpha=0.5)
