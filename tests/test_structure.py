"""Structure diagnostics and the Fig. 16 classifier on hand-built models with known structure."""

import math

import pytest
import torch

from torchhsmm.hsmm import HSMM
from torchhsmm.structure import (Structure, analyse, classify_loop_and_exit, duration_modes, loops_of, routes_of,
                                 state_runs)

RUN = 10  # steps per segment in the hand-built demos


def hand_built(K, edges, durations=None, start=0):
    """An HSMM with well separated 2-D means (state k at (k, k²) / 2), tight emissions and the given
    transition graph ``edges`` {from: {to: p}}."""
    m = HSMM(K, 2, 40)
    k = torch.arange(K, dtype=torch.float64)
    m.means.copy_(torch.stack([k, 0.5 * k ** 2], -1))
    m.scale_tril.copy_(0.05 * torch.eye(2, dtype=torch.float64).expand(K, 2, 2))
    trans = torch.full((K, K), float("-inf"), dtype=torch.float64)
    for i, row in edges.items():
        for j, p in row.items():
            trans[i, j] = math.log(p)
    m.log_trans.copy_(trans)
    init = torch.full((K,), float("-inf"), dtype=torch.float64)
    init[start] = 0.0
    m.log_init.copy_(init)
    mean = torch.full((K,), float(RUN), dtype=torch.float64) if durations is None else durations
    m.dur_mean.copy_(mean)
    m.dur_std.copy_(torch.full((K,), 1.5, dtype=torch.float64))
    return m


def demo(model, states, lengths=None, seed=0):
    """Observations that walk ``states``, RUN steps each (or ``lengths``), with small noise."""
    g = torch.Generator().manual_seed(seed)
    lengths = lengths or [RUN] * len(states)
    x = torch.cat([model.means[k].expand(L, 2) for k, L in zip(states, lengths)])
    return x + 0.01 * torch.randn(x.shape, generator=g, dtype=torch.float64)


LOOP = [0, 1, 2, 3]
A_EDGES = {0: {1: 1.0}, 1: {2: 1.0}, 2: {3: 1.0}, 3: {0: 0.8, 4: 0.2}, 4: {5: 1.0}, 5: {4: 1.0}}


def class_a():
    m = hand_built(6, A_EDGES)
    demos = [demo(m, LOOP * 4, seed=1), demo(m, LOOP * 3 + [0, 1], seed=2),
             demo(m, LOOP * 2 + [4, 5], seed=3), demo(m, LOOP * 3 + [4, 5], seed=4), demo(m, LOOP + [4, 5], seed=5)]
    return m, demos


def class_b():
    edges = {0: {1: 1.0}, 1: {2: 1.0}, 2: {3: 1.0}, 3: {0: 0.7, 4: 0.2, 6: 0.1}, 4: {5: 1.0}, 5: {4: 1.0},
             6: {7: 1.0}, 7: {6: 1.0}}
    m = hand_built(8, edges)
    demos = [demo(m, LOOP * 4, seed=1), demo(m, LOOP * 3, seed=2), demo(m, LOOP * 2 + [4, 5], seed=3),
             demo(m, LOOP * 3 + [4, 5], seed=4), demo(m, LOOP + [6, 7], seed=5)]
    return m, demos


def test_state_runs_and_padding():
    assert state_runs(torch.tensor([2, 2, 0, 0, 0, 1, -1, -1])) == [(2, 2), (0, 3), (1, 1)]
    with pytest.raises(ValueError, match="path must be a 1-D"):
        state_runs(torch.zeros(2, 3, dtype=torch.long))


def test_loops_and_routes_on_a_known_graph():
    edges = [(0, 1), (1, 2), (2, 0), (2, 3), (3, 4), (4, 5), (5, 4), (6, 0)]
    assert loops_of(7, edges) == [(0, 1, 2), (4, 5)]
    routes = routes_of([[6, 0, 1, 2, 0, 1, 2, 3, 4, 5, 4], [0, 1]], loops_of(7, edges))
    assert routes == [(6, ("loop", (0, 1, 2)), 3, ("loop", (4, 5))), (("loop", (0, 1, 2)),)]


def test_analyse_recovers_graph_sequences_and_routes():
    m, demos = class_a()
    s = analyse(m, demos)
    assert s.sequences[0] == LOOP * 4
    assert s.sequences[2] == LOOP * 2 + [4, 5]
    assert all(L == [RUN] * len(q) for L, q in zip(s.run_lengths, s.sequences))
    # model graph: every transition of A_EDGES with p ≥ 0.05, except out of state 5, which the
    # demos never leave (its row is not learned from them)
    assert {(i, j) for i, j, _ in s.edges} == {(i, j) for i, row in A_EDGES.items() for j in row if i != 5}
    assert s.loops == [(0, 1, 2, 3)]  # the demos never go 5 → 4, so (4, 5) is no loop of theirs
    assert dict((r, d) for r, d in s.routes) == {(("loop", (0, 1, 2, 3)),): [0, 1],
                                                 (("loop", (0, 1, 2, 3)), 4, 5): [2, 3, 4]}
    assert s.branches == {n: [] for n in range(5)}
    assert s.visits[4] == [2, 3, 4]
    text = s.describe()
    assert "loop(0 1 2 3) → 4 → 5: demo(s) [2, 3, 4]" in text and "per-demo branches: none" in text


def test_per_demo_branches_are_found():
    # demo 1 walks its own copy (6) of state 2: a per-demo branch
    edges = {0: {1: 1.0}, 1: {2: 0.5, 6: 0.5}, 2: {3: 1.0}, 6: {3: 1.0}, 3: {0: 1.0}, 4: {5: 1.0}, 5: {4: 1.0}}
    m = hand_built(7, edges)
    demos = [demo(m, LOOP * 3, seed=1), demo(m, [0, 1, 6, 3] * 3, seed=2), demo(m, LOOP * 2, seed=3)]
    s = analyse(m, demos)
    assert s.branches == {0: [], 1: [6], 2: []}
    assert "demo 1: states [6]" in s.describe()
    c = classify_loop_and_exit(s)
    assert c.label == "c" and not c.loop_split  # no demo leaves the loop


def test_broad_and_bimodal_durations():
    # state 0 lasts 30 steps in two demos and 8 in two others (reused at two places of the sequence)
    edges = {0: {1: 1.0}, 1: {0: 0.5, 2: 0.5}, 2: {0: 1.0}}
    m = hand_built(3, edges, durations=torch.tensor([19.0, 10.0, 10.0], dtype=torch.float64))
    m.dur_std.copy_(torch.tensor([11.0, 1.5, 1.5], dtype=torch.float64))
    demos = [demo(m, [0, 1, 2], [30, 10, 10], seed=1), demo(m, [0, 1, 2], [31, 10, 10], seed=2),
             demo(m, [0, 1, 2], [8, 10, 10], seed=3), demo(m, [0, 1, 2], [7, 10, 10], seed=4)]
    s = analyse(m, demos)
    assert s.broad == [0]
    assert s.bimodal == [0]
    # a unimodal histogram is not bimodal, two bumps are
    d = torch.arange(1, 41, dtype=torch.float64)
    gauss = torch.exp(-0.5 * ((d - 20) / 4) ** 2)[None] * 5
    bumps = (torch.exp(-0.5 * ((d - 8) / 1) ** 2) + torch.exp(-0.5 * ((d - 30) / 1) ** 2))[None] * 3
    assert duration_modes(torch.cat([gauss, bumps])).tolist() == [False, True]
    # two short visits among twenty full segments: outliers, not a second mode
    outliers = torch.zeros(1, 40, dtype=torch.float64)
    outliers[0, 9], outliers[0, 2] = 20.0, 2.0
    assert duration_modes(outliers).tolist() == [False]
    assert duration_modes(outliers, min_share=0.05).tolist() == [True]


def test_layout_places_every_visited_state():
    m, demos = class_a()
    s = analyse(m, demos)
    pos = s.layout()
    assert sorted(pos) == [0, 1, 2, 3, 4, 5]
    xs = {k: p[0] for k, p in pos.items()}
    assert max(xs[k] for k in LOOP) < min(xs[4], xs[5])  # the exit path lies right of the loop
    loop_pts = torch.tensor([pos[k] for k in LOOP])
    radius = (loop_pts - loop_pts.mean(0)).norm(dim=-1)
    assert torch.allclose(radius, radius[0].expand(4))  # loop states on a circle


def test_classifier_class_a():
    c = classify_loop_and_exit(analyse(*class_a()))
    assert c.label == "a", c.reason
    assert c.loop == (0, 1, 2, 3) and c.exiting_demos == [2, 3, 4]


def test_classifier_tolerates_a_rare_skip_inside_the_loop():
    # one round in twenty skips state 2 (a rare 1 → 3): still one loop; common enough, it is a branch
    edges = {0: {1: 1.0}, 1: {2: 0.95, 3: 0.05}, 2: {3: 1.0}, 3: {0: 0.8, 4: 0.2}, 4: {5: 1.0}, 5: {4: 1.0}}
    m = hand_built(6, edges)
    demos = [demo(m, LOOP * 9 + [0, 1, 3] + LOOP * 9, seed=1), demo(m, LOOP * 2 + [4, 5], seed=2),
             demo(m, LOOP * 3 + [4, 5], seed=3)]
    assert classify_loop_and_exit(analyse(m, demos)).label == "a"
    m.log_trans[1].copy_(torch.tensor([0.0, 0.0, 0.7, 0.3, 0.0, 0.0], dtype=torch.float64).log())
    c = classify_loop_and_exit(analyse(m, demos))
    assert c.label == "c" and c.loop_split


def test_classifier_class_b():
    c = classify_loop_and_exit(analyse(*class_b()))
    assert c.label == "b", c.reason
    assert sorted(tuple(d) for _, d in c.exits) == [(2, 3), (4,)]
    assert c.label_any_part == "b" and not c.loop_split


@pytest.mark.parametrize("case", ["two_loops", "no_loop", "no_exit", "inner_branch", "loop_missed"])
def test_classifier_class_c(case):
    if case == "two_loops":  # periodic and hand-over demos loop on different states
        edges = {0: {1: 1.0}, 1: {0: 1.0}, 2: {3: 1.0}, 3: {2: 0.8, 4: 0.2}, 4: {5: 1.0}, 5: {4: 1.0}}
        m = hand_built(6, edges)
        m.log_init.copy_(torch.tensor([0.5, 0, 0.5, 0, 0, 0], dtype=torch.float64).log())
        demos = [demo(m, [0, 1] * 5, seed=1), demo(m, [2, 3] * 3 + [4, 5], seed=2), demo(m, [2, 3] * 4 + [4, 5], seed=3)]
        reason = "2 loops"
    elif case == "no_loop":  # left-to-right: no periodic part learned
        edges = {0: {1: 1.0}, 1: {2: 1.0}, 2: {3: 1.0}, 3: {0: 1.0}}
        m = hand_built(4, edges)
        demos = [demo(m, [0, 1, 2, 3], seed=1), demo(m, [0, 1, 2], seed=2)]
        reason = "0 loops"
    elif case == "no_exit":
        m = hand_built(6, A_EDGES)
        demos = [demo(m, LOOP * 3, seed=1), demo(m, LOOP * 2, seed=2)]
        reason = "no demo leaves"
    elif case == "inner_branch":  # the loop walked two ways
        edges = {0: {1: 0.5, 2: 0.5}, 1: {3: 1.0}, 2: {3: 1.0}, 3: {0: 0.8, 4: 0.2}, 4: {5: 1.0}, 5: {4: 1.0}}
        m = hand_built(6, edges)
        demos = [demo(m, [0, 1, 3] * 4, seed=1), demo(m, [0, 2, 3] * 3 + [4, 5], seed=2),
                 demo(m, [0, 2, 3] * 2 + [4, 5], seed=3)]
        reason = "not a simple cycle"
        c = classify_loop_and_exit(analyse(m, demos))
        assert c.loop_split and c.label_any_part == "b" and c.exiting_demos == [1, 2]
    else:  # one demo never walks the loop
        m = hand_built(6, A_EDGES, start=4)
        demos = [demo(m, [4, 5], seed=1)]
        m.log_init.copy_(torch.full((6,), -math.log(6), dtype=torch.float64))
        demos += [demo(m, LOOP * 3, seed=2), demo(m, LOOP * 2 + [4, 5], seed=3)]
        reason = "never walk the loop"
    c = classify_loop_and_exit(analyse(m, demos))
    assert c.label == "c" and reason in c.reason, c.reason
    assert c.label_any_part == ("b" if case == "inner_branch" else "c")


def test_bad_input():
    m, demos = class_a()
    with pytest.raises(ValueError, match="threshold must be"):
        analyse(m, demos, threshold=0.0)
    with pytest.raises(ValueError, match="demos must be a non-empty list"):
        analyse(m, [])
    with pytest.raises(TypeError, match="structure must be"):
        classify_loop_and_exit("a")
    with pytest.raises(ValueError, match="min_p must be a probability"):
        classify_loop_and_exit(analyse(m, demos), min_p=1.5)
    assert isinstance(analyse(m, demos[0]), Structure)  # a single (T, n) tensor is one demo


def test_an_edge_exactly_at_the_threshold_is_kept():
    """``threshold``: an edge is a transition probability ≥ threshold, so p == threshold is in."""
    edges = {0: {1: 0.75, 2: 0.25}, 1: {2: 1.0}, 2: {0: 1.0}}
    m = hand_built(3, edges)
    demos = [demo(m, [0, 1, 2, 0, 2], seed=1), demo(m, [0, 2, 0, 1, 2], seed=2)]
    p = float(m.log_trans.exp()[0, 2])  # the stored value, exactly what analyse compares
    assert p == pytest.approx(0.25, abs=1e-15)
    at = {(i, j) for i, j, _ in analyse(m, demos, threshold=p).edges}
    assert (0, 2) in at and (0, 1) in at
    above = {(i, j) for i, j, _ in analyse(m, demos, threshold=math.nextafter(p, 1.0)).edges}
    assert (0, 2) not in above and (0, 1) in above


def test_per_demo_branches_with_two_demos():
    """Two demos are enough to tell a per-demo branch: a state only one of them visits."""
    edges = {0: {1: 0.5, 3: 0.5}, 1: {2: 1.0}, 3: {2: 1.0}, 2: {0: 1.0}}
    m = hand_built(4, edges)
    demos = [demo(m, [0, 1, 2, 0, 1, 2], seed=1), demo(m, [0, 3, 2, 0, 3, 2], seed=2)]
    s = analyse(m, demos)
    assert s.sequences == [[0, 1, 2, 0, 1, 2], [0, 3, 2, 0, 3, 2]]
    assert s.branches == {0: [1], 1: [3]}
    # one demo alone has no branch to speak of
    assert analyse(m, demos[:1]).branches == {0: []}
