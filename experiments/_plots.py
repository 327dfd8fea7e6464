"""Matplotlib helpers only the experiments need (Gaussians, state keys and reproductions are in
:mod:`torchhsmm.plot`)."""

from __future__ import annotations


def agg():
    """pyplot on the Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def structure_graph(ax, structure, title: str = "", colors=None):
    """Draw a :class:`torchhsmm.structure.Structure` as Fig. 14: nodes = visited states, arrows =
    transitions with p ≥ the structure's threshold (width ∝ p, labelled with p); end states
    (``structure.end_states``) get a second ring."""
    from matplotlib.patches import Circle, FancyArrowPatch

    pos = structure.layout()
    r = 0.32
    for i, j, p in structure.edges:
        if i not in pos or j not in pos:
            continue
        arrow = FancyArrowPatch(pos[i], pos[j], arrowstyle="-|>", mutation_scale=12, lw=0.6 + 2.0 * p,
                                color="0.3", shrinkA=14, shrinkB=14, connectionstyle="arc3,rad=0.15")
        ax.add_patch(arrow)
        (x0, y0), (x1, y1) = pos[i], pos[j]
        ax.text(0.5 * (x0 + x1) + 0.12 * (y1 - y0), 0.5 * (y0 + y1) - 0.12 * (x1 - x0), f"{p:.2f}", fontsize=6,
                ha="center", va="center", color="0.35")
    for k, (x, y) in pos.items():
        color = colors[k % len(colors)] if colors is not None else "C0"
        ax.add_patch(Circle((x, y), r, color=color, alpha=0.85, zorder=3))
        if k in getattr(structure, "end_states", ()):
            ax.add_patch(Circle((x, y), 1.3 * r, fill=False, ec=color, lw=1.2, zorder=3))
        ax.text(x, y, str(k), ha="center", va="center", fontsize=9, color="white", zorder=4)
    if pos:
        xs = [p[0] for p in pos.values()]
        ys = [p[1] for p in pos.values()]
        ax.set_xlim(min(xs) - 1, max(xs) + 1)
        ax.set_ylim(min(ys) - 1, max(ys) + 1)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title(title, fontsize=9)
