"""Structure diagnostics of a fitted HSMM: which graph EM learned and how the demos use it.

The paper reads a learned skill as a graph (sec. 4.3, Fig. 14): nodes are states, arrows the
transitions. Whether that graph generalises is visible in how the demonstrations walk it: a
state that only one demo visits is a per-demo branch (Fig. 10, top), a state reused at two
places of the sequence gets a broad or bimodal duration, and demos of the same behaviour should
take the same path (Fig. 16). :func:`analyse` gathers these facts from a model and its demos;
:meth:`Structure.describe` prints them; :meth:`Structure.layout` gives node positions for a
figure (drawn by the caller; the library does not plot). :func:`classify_loop_and_exit` sorts a
structure into the classes of Fig. 16.

Paths through a graph with loops. A demo that repeats a loop visits the same states many times,
and how many times depends on the demo's length, not on the skill. A demo's **route** is its
Viterbi state sequence on the condensation of the graph it walks: runs of states inside one loop
(a strongly connected component with a cycle) become one token ``("loop", states)``; states
outside loops stay as themselves. Routes are what demos share or not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import torch
from torch import Tensor

__all__ = ["Structure", "StructureClass", "analyse", "state_runs", "loops_of", "routes_of",
           "duration_modes", "classify_loop_and_exit"]

Token = object  # an int (a state outside loops) or ("loop", (states...))


def state_runs(path: Tensor) -> List[Tuple[int, int]]:
    """Runs ``(state, length)`` of a state sequence; padding (-1) is dropped.

    Shapes: path (T,) int → list of (state, length) in order.
    """
    if not isinstance(path, Tensor) or path.ndim != 1:
        raise ValueError(f"path must be a 1-D tensor of state indices; got {getattr(path, 'shape', type(path).__name__)}")
    path = path[path >= 0].tolist()
    out: List[Tuple[int, int]] = []
    for k in path:
        if out and out[-1][0] == k:
            out[-1] = (k, out[-1][1] + 1)
        else:
            out.append((k, 1))
    return out


def loops_of(n_states: int, edges: Sequence[Tuple[int, int]]) -> List[Tuple[int, ...]]:
    """Strongly connected components with a cycle (≥ 2 states, as there are no self-loops).

    Tarjan's algorithm on the directed graph ``edges``; each loop is a sorted tuple of states,
    loops sorted by their smallest state.
    """
    succ: Dict[int, List[int]] = {k: [] for k in range(n_states)}
    for i, j in edges:
        succ[i].append(j)
    index: Dict[int, int] = {}
    low: Dict[int, int] = {}
    stack: List[int] = []
    on_stack = set()
    out = []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in succ[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(tuple(sorted(comp)))

    for v in range(n_states):
        if v not in index:
            visit(v)
    return sorted(out)


def routes_of(sequences: Sequence[Sequence[int]], loops: Sequence[Tuple[int, ...]]) -> List[Tuple[Token, ...]]:
    """Each run sequence as a route: consecutive states of one loop merged into ``("loop", states)``."""
    where = {k: loop for loop in loops for k in loop}
    routes = []
    for seq in sequences:
        route: List[Token] = []
        for k in seq:
            token = ("loop", where[k]) if k in where else k
            if not (route and isinstance(token, tuple) and route[-1] == token):
                route.append(token)
        routes.append(tuple(route))
    return routes


def duration_modes(counts: Tensor, min_mass: float = 2.0, separation: float = 0.85, min_share: float = 0.2) -> Tensor:
    """Whether each state's duration histogram splits into two groups (a bimodal duration).

    The best two-group split of the histogram (Otsu's criterion) explains a share
    ``η = between-group variance / total variance`` of the spread: 2/π ≈ 0.64 for a Gaussian,
    0.75 for a uniform, near 1 for two well separated bumps. A state is bimodal when
    ``η ≥ separation`` and each group holds at least ``min_mass`` segments and ``min_share`` of
    them (two short visits among twenty full rounds of a loop are outliers, not a second mode).

    Shapes: counts (K, Dmax) expected number of segments lasting d (column d-1) → (K,) bool.
    """
    K, D = counts.shape
    d = torch.arange(1, D + 1, dtype=counts.dtype)
    w0 = counts.cumsum(-1)[:, :-1]  # mass at durations ≤ split
    m0 = (counts * d).cumsum(-1)[:, :-1]
    total = counts.sum(-1, keepdim=True)
    mean_all = (counts * d).sum(-1, keepdim=True) / total.clamp_min(torch.finfo(counts.dtype).tiny)
    var_all = (counts * (d - mean_all) ** 2).sum(-1)
    w1 = total - w0
    mu0 = m0 / w0.clamp_min(torch.finfo(counts.dtype).tiny)
    mu1 = (mean_all * total - m0) / w1.clamp_min(torch.finfo(counts.dtype).tiny)
    between = w0 * w1 / total.clamp_min(torch.finfo(counts.dtype).tiny) * (mu0 - mu1) ** 2
    floor = torch.maximum(torch.full_like(total, min_mass), min_share * total)
    ok = (w0 >= floor) & (w1 >= floor)
    eta = torch.where(ok, between, torch.zeros_like(between)).amax(-1) / var_all.clamp_min(torch.finfo(counts.dtype).tiny)
    return (eta >= separation) & (var_all > 0)


@dataclass
class Structure:
    """What :func:`analyse` finds; every index is a state (node) or a demo number.

    n_states: K. edges: model transitions ``(from, to, p)`` with p ≥ threshold between visited
    states, from states the demos leave at least once (the row of a state never left is not
    learned). used_transitions: (K, K) number of switches ``k → j`` in the demos' Viterbi paths.
    sequences: per demo, the run sequence of states; run_lengths: their lengths in steps.
    visits: per state, the demos whose Viterbi path visits it. branches: per demo, the states
    only that demo visits (empty lists when there is one demo). broad: states whose σ_D/μ_D
    exceeds the spread threshold. bimodal: states whose duration posterior is bimodal
    (:func:`duration_modes`). loops: the loops the demos walk (:func:`loops_of` on
    used_transitions). routes: the distinct routes (module docstring) and the demos taking each.
    dur_mean, dur_std: (K,) the model's durations, in steps. transitions: (K, K) the model's
    transition probabilities (from, to). end_states: visited states whose end probability
    (:mod:`torchhsmm.em`) is ≥ ``end_threshold``: where the skill ends (the plan stays there);
    empty for a model without an end event. end_prob: (K,) the model's end probabilities, or None.
    """

    n_states: int
    edges: List[Tuple[int, int, float]]
    used_transitions: Tensor
    sequences: List[List[int]]
    run_lengths: List[List[int]]
    visits: Dict[int, List[int]]
    branches: Dict[int, List[int]]
    broad: List[int]
    bimodal: List[int]
    loops: List[Tuple[int, ...]]
    routes: List[Tuple[Tuple[Token, ...], List[int]]]
    dur_mean: Tensor
    dur_std: Tensor
    transitions: Tensor
    threshold: float = 0.05
    demo_routes: List[Tuple[Token, ...]] = field(default_factory=list)
    end_states: List[int] = field(default_factory=list)
    end_prob: Optional[Tensor] = None
    end_threshold: float = 0.5

    @property
    def n_demos(self) -> int:
        return len(self.sequences)

    @property
    def used_states(self) -> List[int]:
        return sorted(k for k, demos in self.visits.items() if demos)

    def used_edges(self) -> List[Tuple[int, int]]:
        """Transitions taken by at least one demo's Viterbi path."""
        return [tuple(ij) for ij in (self.used_transitions > 0).nonzero().tolist()]

    def describe(self) -> str:
        """A few lines for the terminal: graph, loops, routes, branches, suspicious durations."""
        lines = [f"HSMM structure: {self.n_states} states, {len(self.used_states)} visited by "
                 f"{self.n_demos} demo(s)"]
        edges = ", ".join(f"{i}→{j} ({p:.2f})" for i, j, p in self.edges)
        lines.append(f"  transitions with p ≥ {self.threshold:g}: {edges or 'none'}")
        lines.append("  loops: " + (", ".join("(" + " ".join(map(str, loop)) + ")" for loop in self.loops) or "none"))
        if self.end_prob is not None:
            ends = ", ".join(f"{k} ({float(self.end_prob[k]):.2f})" for k in self.end_states)
            lines.append(f"  end states (p_end ≥ {self.end_threshold:g}): {ends or 'none'}")
        for route, demos in self.routes:
            lines.append(f"  route {format_route(route)}: demo(s) {demos}")
        per_demo = {n: s for n, s in self.branches.items() if s}
        lines.append("  per-demo branches: " + (", ".join(f"demo {n}: states {s}" for n, s in per_demo.items()) or "none"))
        for name, states in (("broad durations (σ_D/μ_D large)", self.broad), ("bimodal durations", self.bimodal)):
            text = ", ".join(f"{k}: N({self.dur_mean[k]:.1f}, {self.dur_std[k]:.1f}²)" for k in states)
            lines.append(f"  {name}: {text or 'none'}")
        return "\n".join(lines)

    def layout(self) -> Dict[int, Tuple[float, float]]:
        """Positions of the visited states for a graph figure (Fig. 14 style).

        States are placed left to right by their depth in the condensed graph (a loop is one
        node of it); a loop's states sit on a circle in the order they are walked, the other
        states of one depth are stacked vertically. Returns state → (x, y); end states
        (:attr:`end_states`) are placed like the others, callers mark them (e.g. a double ring).
        """
        used = self.used_states
        if not used:
            return {}
        where = {k: loop for loop in self.loops for k in loop}
        node = {k: where.get(k, k) for k in used}
        succ: Dict[object, set] = {n: set() for n in node.values()}
        indeg: Dict[object, int] = {n: 0 for n in node.values()}
        for i, j in self.used_edges():
            a, b = node.get(i), node.get(j)
            if a is None or b is None or a == b or b in succ[a]:
                continue
            succ[a].add(b)
            indeg[b] += 1
        depth = {n: 0 for n in succ}
        frontier = [n for n in succ if indeg[n] == 0]
        while frontier:  # longest-path depth on the DAG of loops and single states
            n = frontier.pop()
            for m in succ[n]:
                depth[m] = max(depth[m], depth[n] + 1)
                indeg[m] -= 1
                if indeg[m] == 0:
                    frontier.append(m)
        columns: Dict[int, List[object]] = {}
        for n in sorted(succ, key=lambda n: (depth[n], str(n))):
            columns.setdefault(depth[n], []).append(n)
        pos: Dict[int, Tuple[float, float]] = {}
        x = 0.0
        for dep in sorted(columns):
            width = 1.0
            for row, n in enumerate(columns[dep]):
                y = -2.5 * row
                if isinstance(n, tuple):
                    order = self._walk_order(n)
                    r = max(0.6, 0.35 * len(order))
                    for i, k in enumerate(order):
                        angle = math.pi - 2 * math.pi * i / len(order)
                        pos[k] = (x + r + r * math.cos(angle), y + r * math.sin(angle))
                    width = max(width, 2 * r + 1.0)
                else:
                    pos[n] = (x, y)
            x += width + 1.0
        return pos

    def _walk_order(self, loop: Tuple[int, ...]) -> List[int]:
        """A loop's states in the order the most frequent transitions walk them."""
        members = set(loop)
        order = [loop[0]]
        while len(order) < len(loop):
            row = self.used_transitions[order[-1]].clone()
            for k in range(self.n_states):
                if k not in members or k in order:
                    row[k] = -1
            nxt = int(row.argmax())
            if row[nxt] <= 0:
                nxt = next(k for k in loop if k not in order)
            order.append(nxt)
        return order


def format_route(route: Sequence[Token]) -> str:
    return " → ".join(f"loop({' '.join(map(str, t[1]))})" if isinstance(t, tuple) else str(t) for t in route)


def analyse(model, demos: Sequence[Tensor], threshold: float = 0.05, spread: float = 0.5,
            bimodal_separation: float = 0.85) -> Structure:
    """The structure a fitted :class:`~torchhsmm.hsmm.HSMM` gives its demonstrations.

    Args:
        model: a fitted HSMM (anything with ``viterbi``, ``posterior``, ``log_trans``,
            ``dur_mean``, ``dur_std``, ``n_states``).
        demos: list of (T_n, n_dims) tensors, the demos the model was fitted on (or others).
        threshold: an edge of the graph is a transition probability ≥ threshold.
        spread: a duration is broad when σ_D / μ_D > spread.
        bimodal_separation: see :func:`duration_modes`.

    Returns: :class:`Structure`.
    """
    if isinstance(demos, Tensor):
        demos = list(demos) if demos.ndim == 3 else [demos]
    if not isinstance(demos, (list, tuple)) or not demos:
        raise ValueError("demos must be a non-empty list of (T_n, n_dims) tensors; "
                         f"got {type(demos).__name__} of length {len(demos) if hasattr(demos, '__len__') else '?'}")
    for name, value, lo, hi in (("threshold", threshold, 0.0, 1.0), ("spread", spread, 0.0, math.inf),
                                ("bimodal_separation", bimodal_separation, 0.0, 1.0)):
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not lo < value <= hi:
            raise ValueError(f"{name} must be a number in ({lo}, {hi}]; got {value!r}")
    K = model.n_states
    sequences, run_lengths = [], []
    used = torch.zeros(K, K, dtype=torch.long)
    visits: Dict[int, List[int]] = {k: [] for k in range(K)}
    lengths = torch.tensor([x.shape[0] for x in demos])
    padded = torch.zeros(len(demos), int(lengths.max()), demos[0].shape[-1], dtype=model.means.dtype)
    for n, x in enumerate(demos):
        padded[n, : x.shape[0]] = x
    with torch.no_grad():  # one padded batch: demos are never concatenated
        paths = model.viterbi(padded, lengths).path
        counts = model.posterior(padded, lengths).expected_durations.sum(0)
    for n in range(len(demos)):
        runs = state_runs(paths[n])
        sequences.append([k for k, _ in runs])
        run_lengths.append([length for _, length in runs])
        for (a, _), (b, _) in zip(runs[:-1], runs[1:]):
            used[a, b] += 1
        for k in sorted({k for k, _ in runs}):
            visits[k].append(n)
    trans = model.log_trans.exp()
    visited = [k for k in range(K) if visits[k]]
    # a state the demos never leave has an unidentified transition row (EM keeps its old values)
    left = [k for k in visited if used[k].sum() > 0]
    edges = [(i, j, float(trans[i, j])) for i in left for j in visited if i != j and trans[i, j] >= threshold]
    branches = {n: [] for n in range(len(demos))}
    if len(demos) > 1:
        for k, who in visits.items():
            if len(who) == 1:
                branches[who[0]].append(k)
    mean, std = model.dur_mean.detach(), model.dur_std.detach()
    broad = [k for k in visited if std[k] > spread * mean[k]]
    bimodal = [k for k in visited if bool(duration_modes(counts, separation=bimodal_separation)[k])]
    loops = loops_of(K, [tuple(ij) for ij in (used > 0).nonzero().tolist()])
    demo_routes = routes_of(sequences, loops)
    grouped: Dict[Tuple[Token, ...], List[int]] = {}
    for n, route in enumerate(demo_routes):
        grouped.setdefault(route, []).append(n)
    log_end = getattr(model, "end_log_prob", None)
    end_prob = None if log_end is None else log_end.detach().exp().clone()
    end_states = [] if end_prob is None else [k for k in visited if float(end_prob[k]) >= 0.5]
    return Structure(K, edges, used, sequences, run_lengths, visits, branches, broad, bimodal, loops,
                     list(grouped.items()), mean.clone(), std.clone(), trans.detach().clone(), threshold, demo_routes,
                     end_states, end_prob)


@dataclass
class StructureClass:
    """Class of a learned structure in the sense of Fig. 16.

    label: "a" (one periodic loop every demo walks, a simple cycle, and one exit path shared by all
    demos that leave it), "b" (that skeleton, but the exit split into two or more paths), "c"
    (anything else). reason: one sentence saying why. loop: the periodic loop's states, or None.
    exits: the distinct exit paths (states after the loop) with the demos taking each; demos not
    listed end in the loop. loop_split: the skeleton holds (one loop walked by every demo, one way
    into it, some demo leaves it) but the loop is walked along two or more paths (per-demo copies
    of a part of the loop); such a structure is "c" by ``label``.
    :attr:`label_any_part` counts it as "b", after the paper's caption of Fig. 16(b), "a part of
    the skill was divided in two paths".
    """

    label: str
    reason: str
    loop: Optional[Tuple[int, ...]] = None
    exits: List[Tuple[Tuple[Token, ...], List[int]]] = field(default_factory=list)
    loop_split: bool = False

    @property
    def exiting_demos(self) -> List[int]:
        return sorted(n for _, demos in self.exits for n in demos)

    @property
    def label_any_part(self) -> str:
        """"b" for a split of any part of the skill (exit or loop), else :attr:`label`."""
        return "b" if self.loop_split else self.label


def _is_simple_cycle(loop: Tuple[int, ...], used: Tensor, trans: Tensor, min_p: float) -> bool:
    idx = torch.tensor(loop)
    inner = (used[idx[:, None], idx[None, :]] > 0) & (trans[idx[:, None], idx[None, :]] >= min_p)
    return bool((inner.sum(0) == 1).all() and (inner.sum(1) == 1).all())


def classify_loop_and_exit(structure: Structure, min_p: float = 0.1) -> StructureClass:
    """Sort a structure into the classes of Fig. 16 for a skill "repeat a loop, then maybe leave it".

    Uses only the learned structure (no labels of the demos): the periodic loop is a loop of
    :attr:`Structure.loops`; a demo that leaves it has an exit path, the part of its route after
    the loop. The rules, in order:

    * (c) unless the demos walk exactly one loop, every demo walks it, every route is
      ``[prefix, loop, exit]`` with one common prefix (usually empty), and some demo leaves the
      loop (the skeleton);
    * (c) with ``loop_split`` when the loop is not a simple cycle (each of its states has one
      successor and one predecessor inside it among the transitions the demos take with model
      probability ≥ ``min_p``: a Viterbi path that skips a loop state once in twenty rounds does
      not make a second path);
    * (a) when all exit paths are the same path;
    * (b) when they are two or more distinct paths (the exit behaviour split by demo).
    """
    if not isinstance(structure, Structure):
        raise TypeError(f"structure must be a torchhsmm.structure.Structure; got {type(structure).__name__}")
    if not isinstance(min_p, (int, float)) or isinstance(min_p, bool) or not 0 <= min_p < 1:
        raise ValueError(f"min_p must be a probability in [0, 1); got {min_p!r}")
    loops = structure.loops
    if len(loops) != 1:
        return StructureClass("c", f"the demos walk {len(loops)} loops; expected exactly one periodic loop")
    loop = loops[0]
    token = ("loop", loop)
    routes = structure.demo_routes
    missing = [n for n, r in enumerate(routes) if token not in r]
    if missing:
        return StructureClass("c", f"demo(s) {missing} never walk the loop {loop}", loop)
    prefixes = {r[:r.index(token)] for r in routes}
    if len(prefixes) > 1:
        return StructureClass("c", f"the demos reach the loop by {len(prefixes)} different paths", loop)
    exits: Dict[Tuple[Token, ...], List[int]] = {}
    for n, r in enumerate(routes):
        tail = r[r.index(token) + 1:]
        if tail:
            exits.setdefault(tail, []).append(n)
    exit_list = list(exits.items())
    if not exit_list:
        return StructureClass("c", "no demo leaves the loop", loop)
    if not _is_simple_cycle(loop, structure.used_transitions, structure.transitions, min_p):
        return StructureClass("c", f"the loop {loop} is walked along two or more paths (not a simple cycle)", loop,
                              exit_list, loop_split=True)
    if len(exit_list) == 1:
        return StructureClass("a", f"one loop {loop} and one exit path shared by demos {exit_list[0][1]}", loop, exit_list)
    return StructureClass("b", f"one loop {loop}, the exit split into {len(exit_list)} paths", loop, exit_list)
