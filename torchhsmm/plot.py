"""Figures of a skill: Gaussians as ellipses, state sequences with a colour key, reproductions.

The only module of the library that uses matplotlib, and only inside its functions: ``import
torchhsmm.plot`` works without it. Every function draws on a given matplotlib ``Axes`` and
returns it; lengths are plotted in the units they come in (metres for the library's tensors).
Tensors or arrays are accepted alike. Colours: state k gets ``state_colors(K)[k]`` everywhere, so
ellipses, sequences and forward variables of one model match.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

__all__ = ["state_colors", "ellipse", "gaussians", "state_key", "state_sequences", "forward_variable",
           "reproduction"]


def _array(value, name: str, ndim: Optional[int] = None) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    out = np.asarray(value, dtype=float)
    if ndim is not None and out.ndim != ndim:
        raise ValueError(f"{name} has shape {out.shape}; expected {ndim} dimensions")
    return out


def state_colors(n_states: int) -> list:
    """One matplotlib colour per state (tab10 up to 10 states, tab20 up to 20, then repeated)."""
    import matplotlib

    if isinstance(n_states, bool) or not isinstance(n_states, int) or n_states < 1:
        raise ValueError(f"n_states must be an int >= 1; got {n_states!r}")
    cmap = matplotlib.colormaps["tab10" if n_states <= 10 else "tab20"]
    return [cmap(k % cmap.N) for k in range(n_states)]


def ellipse(ax, mean, cov, color="C0", alpha: float = 0.3, n_std: float = 2.0, **kwargs):
    """A Gaussian as its ``n_std``-standard-deviation ellipse. Shapes: mean (2,), cov (2, 2)."""
    from matplotlib.patches import Ellipse

    mean, cov = _array(mean, "mean"), _array(cov, "cov")
    if mean.shape != (2,) or cov.shape != (2, 2):
        raise ValueError(f"mean has shape {mean.shape} and cov {cov.shape}; expected (2,) and (2, 2): "
                         "pick two dimensions first")
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    angle = float(np.degrees(np.arctan2(vecs[1, -1], vecs[0, -1])))
    w, h = 2 * n_std * np.sqrt(np.clip(vals[::-1], 0, None))
    ax.add_patch(Ellipse(tuple(mean), w, h, angle=angle, facecolor=color, alpha=alpha, lw=0, **kwargs))
    ax.update_datalim([mean - n_std * np.sqrt(np.diag(cov)), mean + n_std * np.sqrt(np.diag(cov))])
    return ax


def gaussians(ax, means, covs, dims: Sequence[int] = (0, 1), colors=None, n_std: float = 2.0, alpha=0.3,
              numbers: bool = True):
    """Every state's Gaussian restricted to two dimensions, numbered at its mean.

    Shapes: means (K, n), covs (K, n, n); ``dims`` two indices into n; ``alpha`` a float or (K,)
    values (e.g. how likely each state is under the current sensory reading).
    """
    means, covs = _array(means, "means", 2), _array(covs, "covs", 3)
    K = means.shape[0]
    if covs.shape[:1] != (K,) or covs.shape[1:] != (means.shape[1],) * 2:
        raise ValueError(f"covs has shape {covs.shape}; expected ({K}, {means.shape[1]}, {means.shape[1]}) like means")
    dims = list(dims)
    if len(dims) != 2 or not all(0 <= i < means.shape[1] for i in dims):
        raise ValueError(f"dims must be two indices in 0..{means.shape[1] - 1}; got {dims}")
    colors = state_colors(K) if colors is None else colors
    alphas = np.broadcast_to(_array(alpha, "alpha"), (K,))
    for k in range(K):
        m, c = means[k, dims], covs[k][np.ix_(dims, dims)]
        ellipse(ax, m, c, colors[k], alpha=float(alphas[k]), n_std=n_std)
        if numbers:
            ax.annotate(str(k), m, color=colors[k], ha="center", va="center", fontsize=8, weight="bold")
    ax.autoscale_view()
    return ax


def state_key(ax, n_states: int, colors=None, **legend_kwargs):
    """A legend of coloured patches, "state 0" … "state K−1" (the colour key of the other plots)."""
    from matplotlib.patches import Patch

    colors = state_colors(n_states) if colors is None else colors
    handles = [Patch(color=colors[k], label=f"state {k}") for k in range(n_states)]
    legend_kwargs.setdefault("fontsize", 7)
    legend_kwargs.setdefault("ncol", min(n_states, 5))
    ax.legend(handles=handles, **legend_kwargs)
    return ax


def state_sequences(ax, paths, dt: Optional[float] = None, n_states: Optional[int] = None, colors=None,
                    names: Optional[Sequence[str]] = None, key: bool = True):
    """One row of coloured segments per sequence (e.g. each demo's Viterbi path), with a colour key.

    Shapes: paths, a list of (T_n,) integer state sequences (−1 = padding, not drawn); ``dt``
    seconds per step for a time axis in seconds (steps otherwise); ``names`` one row label each.
    """
    paths = [_array(p, f"paths[{i}]", 1).astype(int) for i, p in enumerate(paths)]
    if not paths:
        raise ValueError("paths is empty; expected at least one state sequence")
    if n_states is None:
        n_states = max(int(p.max()) for p in paths) + 1
    colors = state_colors(n_states) if colors is None else colors
    scale = 1.0 if dt is None else float(dt)
    for row, path in enumerate(paths):
        valid = path[path >= 0]
        if valid.size == 0:
            continue
        change = np.flatnonzero(np.diff(valid)) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [valid.size]])
        ax.broken_barh([(s * scale, (e - s) * scale) for s, e in zip(starts, ends)], (row - 0.4, 0.8),
                       facecolors=[colors[int(valid[s])] for s in starts])
    ax.set_yticks(range(len(paths)), names if names is not None else [str(i) for i in range(len(paths))])
    ax.set_ylim(len(paths) - 0.5, -0.5)
    ax.set_xlabel("t [s]" if dt is not None else "step")
    ax.set_xlim(0, max(p[p >= 0].size for p in paths) * scale)
    if key:
        state_key(ax, n_states, colors, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False, ncol=1)
    return ax


def forward_variable(ax, t, probs, colors=None):
    """p(z_t | y_0..t) of every state over time. Shapes: t (M,) seconds, probs (M, K)."""
    t, probs = _array(t, "t", 1), _array(probs, "probs", 2)
    if probs.shape[0] != t.shape[0]:
        raise ValueError(f"probs has shape {probs.shape}; expected ({t.shape[0]}, K) like t")
    colors = state_colors(probs.shape[1]) if colors is None else colors
    for k in range(probs.shape[1]):
        ax.plot(t, probs[:, k], color=colors[k], lw=1.2)
    ax.set(xlabel="t [s]", ylabel="forward variable", ylim=(-0.05, 1.05))
    return ax


def reproduction(ax, x, demos=None, b=None, s=None, dims: Sequence[int] = (0, 1), unit: str = "m",
                 label: str = "reproduction", color="C3"):
    """A reproduced path with, optionally, demonstrations (thin grey), frame origins and the reading.

    Shapes: x (T, d) the path; demos a list of (T_n, d) paths; b (P, d) the frame origins (marked
    with their number j = 1..P); s (ds,) a sensory reading that is a position (a black dot).
    ``unit`` labels the axes.
    """
    x = _array(x, "x", 2)
    dims = list(dims)
    for demo in demos or []:
        demo = _array(demo, "demos[i]", 2)
        ax.plot(demo[:, dims[0]], demo[:, dims[1]], color="0.7", lw=0.8)
    if demos:
        ax.plot([], [], color="0.7", lw=0.8, label="demonstrations")
    ax.plot(x[:, dims[0]], x[:, dims[1]], color=color, lw=1.8, label=label)
    ax.plot(x[0, dims[0]], x[0, dims[1]], "o", color=color, ms=5, mfc="white", label="start")
    if b is not None:
        b = _array(b, "b", 2)
        for j, origin in enumerate(b):
            ax.plot(origin[dims[0]], origin[dims[1]], "s", color="k", ms=4)
            ax.annotate(f" frame {j + 1}", origin[dims], fontsize=7)
    if s is not None:
        s = _array(s, "s", 1)
        ax.plot(s[dims[0]], s[dims[1]], "ko", ms=6, label="sensory reading")
    ax.set(xlabel=f"x{dims[0] + 1} [{unit}]", ylabel=f"x{dims[1] + 1} [{unit}]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7)
    return ax
