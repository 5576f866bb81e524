"""The figures of ``graspq report`` (matplotlib, drawn off screen): quality and forces over time,
the grasp wrench space of one set with its largest-resisted-wrench ball, and its contacts with
their friction pyramids. Each function takes plain arrays and returns the Figure; report.py saves it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon
from matplotlib.ticker import MaxNLocator
from mpl_toolkits.mplot3d import Axes3D
from mpl_toolkits.mplot3d.art3d import Poly3DCollection
from numpy.typing import NDArray
from scipy.spatial import ConvexHull, QhullError

from services.quality.core.reference_enumeration import minkowski_points
from services.quality.core.wrenches import primitive_wrenches, pyramid_forces, pyramid_frames, wrench_maps

Array = NDArray[np.float64]
CASES = {"unit": ("case A", "unit primitive forces"), "measured": ("case B", "measured force magnitudes")}
#: above this many segments their names stand upright, so that they do not run into each other
UPRIGHT_LABELS = 12
#: the Minkowski sum is drawn from its (edges + 1)^contacts enumerated points; beyond this many
#: the drawing would take minutes (the quality itself never enumerates them)
MAX_GWS_POINTS = 200_000
FORCE_AXES = ("f_x", "f_y", "f_z")
TORQUE_AXES = ("ρτ_x", "ρτ_y", "ρτ_z")
PAIRS = ((0, 1), (0, 2), (1, 2))


@dataclass(frozen=True)
class Shade:
    """A segment as the time plots shade it: s from the recording's start."""

    label: str
    start: float
    end: float
    valid: bool


def new_figure(width: float, height: float) -> Figure:
    figure = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(figure)  # off screen, whatever backend pyplot would pick
    return figure


def shade(ax: Axes, shades: Sequence[Shade], labelled: bool) -> None:
    """Each segment as a band (green valid, red invalid), named above the axes when ``labelled``."""
    rotation = 90 if len(shades) > UPRIGHT_LABELS else 0
    for s in shades:
        colour = "tab:green" if s.valid else "tab:red"
        ax.axvspan(s.start, s.end, color=colour, alpha=0.15, lw=0, gid=f"segment:{s.label}")
        if labelled:
            text = s.label if s.valid else f"{s.label} (invalid)"
            ax.text((s.start + s.end) / 2, 1.01, text, transform=ax.get_xaxis_transform(), ha="center",
                    va="bottom", fontsize=8, color=colour, rotation=rotation, gid=f"label:{s.label}")  # fmt: skip


def quality_figure(
    t: Array, sets: Mapping[str, Array], shades: Sequence[Shade], marks: Sequence[float], title: str
) -> Figure:
    """Q_LRW and Q'_LRW of every set over time, case A above case B; the sets not in force closure
    crossed, the segments shaded, ``marks`` (run start and end) dashed."""
    figure = new_figure(11, 6.5)
    axes = figure.subplots(2, 1, sharex=True)
    for ax, (case, (short, name)) in zip(axes, CASES.items(), strict=True):
        q = sets[f"{case}.q_lrw"]
        ax.plot(t, q, lw=1.0, label="Q_LRW", gid=f"{case}.q_lrw")
        ax.plot(t, sets[f"{case}.q_lrw_sum"], lw=0.8, ls="--", label="Q'_LRW", gid=f"{case}.q_lrw_sum")
        closure = sets[f"{case}.force_closure"]
        missed = closure == 0.0  # NaN (no case B in that set) is not a miss
        ax.scatter(t[missed], q[missed], marker="x", s=14, color="tab:red", lw=0.8, label="not in force closure",
                   gid=f"{case}.not_force_closure")  # fmt: skip
        shade(ax, shades, labelled=ax is axes[0])
        for mark in marks:
            ax.axvline(mark, color="0.4", ls=":", lw=0.8, gid="run")
        ax.set_ylabel(f"{short}: quality (N)")
        ax.legend(loc="upper right", fontsize=8, title=f"{short}: {name}", title_fontsize=8)
    axes[-1].set_xlabel("time (s)")
    figure.suptitle(title)
    return figure


def forces_figure(forces: Mapping[str, tuple[Array, Array]], shades: Sequence[Shade], title: str) -> Figure:
    """Each finger's force magnitude over time (``forces``: finger -> times, magnitudes)."""
    figure = new_figure(11, 4.0)
    ax = figure.add_subplot()
    for finger, (t, magnitude) in forces.items():
        ax.plot(t, magnitude, lw=0.8, label=finger, gid=f"force:{finger}")
    shade(ax, shades, labelled=True)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("force magnitude |f| (N)")
    if forces:
        ax.legend(loc="upper right", fontsize=8)
    figure.suptitle(title)
    return figure


# ------------------------------------------------------------------------- one set's geometry


def primitives(forces: Array, mu: float, edges: int) -> Array:
    """(n, edges, 3) unit primitive forces of each contact's friction pyramid, around its measured
    force (the service's own pyramid, wrenches.py)."""
    return pyramid_forces(pyramid_frames(forces), mu, edges)


def wrenches(positions: Array, forces: Array, mu: float, edges: int, rho: float, reference: Array) -> Array:
    """(n, edges, 6) primitive wrenches of case A (unit primitives), as the quality core builds them."""
    return primitive_wrenches(wrench_maps(positions, reference, rho), primitives(forces, mu, edges))


def outline(points: Array) -> Array | None:
    """The convex polygon of 2-D points, counter-clockwise; None when they are flat (a line or a point)."""
    try:
        return points[ConvexHull(points).vertices]
    except (QhullError, ValueError):
        return None


def gws_figure(w: Array, q_lrw: float, q_lrw_sum: float, title: str) -> Figure:
    """The grasp wrench space of primitive wrenches ``w`` (n, m, 6), like the paper's Fig. 1: in
    the force subspace (top) and the torque subspace (bottom), each as its three 2-D
    projections; the Minkowski sum (each |f_i| <= 1) filled, the union (sum |f_i| <= 1) dashed,
    and the balls of radius Q_LRW and Q'_LRW. A 6-D ball about the origin projects onto the same
    radius, and inside the projection of any set that holds it."""
    n, m = w.shape[0], w.shape[1]
    if (m + 1) ** n > MAX_GWS_POINTS:
        raise ValueError(f"{n} contacts of {m} edges: too many Minkowski points to draw ({m + 1}^{n})")
    summed = minkowski_points(w)
    union = np.vstack([np.zeros((1, 6)), w.reshape(-1, 6)])
    figure = new_figure(12, 7.5)
    grid = figure.subplots(2, 3)
    for row, (offset, names, space) in enumerate(((0, FORCE_AXES, "force"), (3, TORQUE_AXES, "torque"))):
        for col, (a, b) in enumerate(PAIRS):
            ax = grid[row, col]
            dims = [offset + a, offset + b]
            draw_projection(ax, summed[:, dims], union[:, dims], q_lrw, q_lrw_sum)
            ax.set_xlabel(f"{names[a]} (N)")
            ax.set_ylabel(f"{names[b]} (N)")
            ax.set_title(f"{space} subspace", fontsize=9)
    handles, labels = grid[0, 0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside lower center", ncols=4, fontsize=8)
    figure.suptitle(title)
    return figure


def draw_projection(ax: Axes, summed: Array, union: Array, q_lrw: float, q_lrw_sum: float) -> None:
    for points, style in ((summed, "minkowski"), (union, "union")):
        polygon = outline(points)
        if polygon is None:
            ax.scatter(points[:, 0], points[:, 1], s=4, color="0.3")
        elif style == "minkowski":
            ax.add_patch(Polygon(polygon, closed=True, facecolor="tab:blue", alpha=0.25, edgecolor="tab:blue",
                                 label="GWS, each |f_i| ≤ 1", gid="gws:minkowski"))  # fmt: skip
        else:
            ax.add_patch(Polygon(polygon, closed=True, fill=False, edgecolor="tab:orange", ls="--",
                                 label="GWS, Σ|f_i| ≤ 1", gid="gws:union"))  # fmt: skip
    ax.add_patch(Circle((0.0, 0.0), q_lrw, fill=False, edgecolor="tab:red", lw=1.5,
                        label=f"Q_LRW = {q_lrw:.5f} N", gid="ball:q_lrw"))  # fmt: skip
    ax.add_patch(Circle((0.0, 0.0), q_lrw_sum, fill=False, edgecolor="tab:purple", lw=1.2, ls=":",
                        label=f"Q'_LRW = {q_lrw_sum:.5f} N", gid="ball:q_lrw_sum"))  # fmt: skip
    ax.plot([0.0], [0.0], "k+", ms=6)
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()


def contacts_figure(
    fingers: Sequence[str], positions: Array, forces: Array, mu: float, edges: int, reference: Array, title: str
) -> Figure:
    """The contacts in the object frame (3-D): each point, its measured force and its friction
    pyramid (the primitive forces from the point, as the quality core builds them)."""
    figure = new_figure(8, 7)
    ax = cast(Axes3D, figure.add_subplot(projection="3d"))
    directions = primitives(forces, mu, edges)
    span = float(np.ptp(positions, axis=0).max())
    length = 0.3 * max(span, 0.02)  # a third of the grasp's size: visible, not hiding the other contacts
    corners = [reference[None]]
    for i, finger in enumerate(fingers):
        colour = f"C{i}"
        apex = positions[i]
        base = apex + length * directions[i]
        faces = [[apex, base[j], base[(j + 1) % edges]] for j in range(edges)]
        ax.add_collection3d(Poly3DCollection(faces, facecolor=colour, edgecolor=colour, alpha=0.2, lw=0.5,
                                             gid=f"pyramid:{finger}"))  # fmt: skip
        size = float(np.linalg.norm(forces[i]))
        arrow = 1.3 * length * forces[i] / size
        ax.quiver(*apex, *arrow, color=colour, lw=1.5, label=f"{finger}: |f| = {size:.2f} N")
        ax.scatter(*apex, color=colour, s=20)
        ax.text(*(apex + 1.4 * arrow), finger, fontsize=8, color=colour)
        corners += [apex[None], base, (apex + 1.4 * arrow)[None]]
    ax.scatter(*reference, marker="+", color="k", s=60, label="torque reference")
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.set_major_locator(MaxNLocator(4))  # a grasp spans centimetres: fewer ticks, not overlapping
    ax.set_xlabel("x (m)", labelpad=8)
    ax.set_ylabel("y (m)", labelpad=8)
    ax.set_zlabel("z (m)", labelpad=10)
    everything = np.vstack(corners)
    ax.auto_scale_xyz(everything[:, 0], everything[:, 1], everything[:, 2])
    # metres alike on the three axes (pyramids undistorted), a little smaller than the figure: a
    # 3-D axes leaves no room of its own for its labels
    ax.set_box_aspect(tuple(np.ptp(everything, axis=0)), zoom=0.85)
    ax.legend(loc="upper left", fontsize=8)
    figure.suptitle(title)
    return figure
