"""Tabular problems: generators, the user file format, and validation errors."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import torch

from nmdp_torch.errors import ConfigError, ProblemError, UserError
from nmdp_torch.problems.gridworld import grid_world
from nmdp_torch.problems.lmdp_file import load_lmdp_file, save_lmdp_file
from nmdp_torch.problems.random_graph import random_graph


def test_grid_world_passive_dynamics_is_a_lazy_random_walk():
    p = grid_world(4, 5, map="...../.##../...../....G", formulation="fe").validate("fe")
    assert p.n == 4 * 5 - 2
    assert p.P0.layout == torch.sparse_csr
    rc = {tuple(c): i for i, c in enumerate(p.coords.tolist())}
    # interior cell (2, 2): stay + up is a wall, so down/left/right: 4 successors
    s = rc[(2, 2)]
    row = p.successors(torch.tensor([s]))
    nbrs = {tuple(p.coords[j].tolist()) for j in row.next.tolist()}
    assert nbrs == {(2, 2), (3, 2), (2, 1), (2, 3)}
    assert torch.allclose(torch.exp(row.log_base), torch.full((4,), 0.25, dtype=torch.float64))
    # corner (0, 0): stay, down, right
    assert int(p.degree[rc[(0, 0)]]) == 3
    goal = rc[(3, 4)]
    assert bool(p.terminal[goal]) and int(p.degree[goal]) == 1 and float(p.q[goal]) == 0.0
    assert float(p.mu0[goal]) == 0.0 and abs(float(p.mu0.sum()) - 1) < 1e-12


def test_grid_world_goals_are_not_absorbing_outside_first_exit():
    p = grid_world(3, 3, formulation="ih").validate("ih")
    assert not bool(p.terminal.any())
    assert int(p.degree[p.n - 1]) == 3


def test_random_layout_drops_cells_cut_off_from_the_goal():
    p = grid_world(12, 12, layout="random", wall_fraction=0.35, seed=3, formulation="fe")
    p.validate("fe")  # every kept cell reaches the goal


def test_random_graph_is_row_stochastic_with_terminals():
    p = random_graph(50, 3, seed=1, num_terminal=2, formulation="fe").validate("fe")
    assert int(p.terminal.sum()) == 2
    sums = torch.zeros(p.n, dtype=torch.float64).index_add(0, p.edge_row, p.p0)
    assert torch.allclose(sums, torch.ones(p.n, dtype=torch.float64))


def test_successor_enumeration_matches_csr_rows():
    p = random_graph(30, 4, seed=0, formulation="ih")
    states = torch.tensor([5, 0, 5, 29])
    succ = p.successors(states)
    for k, s in enumerate(states.tolist()):
        lo, hi = int(p.indptr[s]), int(p.indptr[s + 1])
        assert succ.next[succ.seg == k].tolist() == p.indices[lo:hi].tolist()
    assert torch.equal(p.edge_index(p.edge_row, p.indices), torch.arange(p.nnz))


def test_file_round_trip(tmp_path):
    p = grid_world(5, 5, layout="rooms", formulation="fe")
    path = tmp_path / "rooms.npz"
    save_lmdp_file(str(path), p)
    q = load_lmdp_file(str(path)).validate("fe")
    assert torch.equal(q.indices, p.indices) and torch.equal(q.p0, p.p0)
    assert torch.equal(q.terminal, p.terminal) and torch.equal(q.features, p.features)


def _arrays(n=4):
    P = sp.csr_matrix(np.array([[0.5, 0.5, 0, 0], [0, 0.5, 0.5, 0], [0, 0, 0.5, 0.5], [0, 0, 0, 1.0]]))
    return dict(P0_indptr=P.indptr, P0_indices=P.indices, P0_data=P.data.copy(), q=np.ones(n),
                mu0=np.full(n, 0.25), terminal=np.array([False, False, False, True]))


BAD_INPUTS = [
    ("P0_data", 2, lambda a: a["P0_data"].__setitem__(4, 0.6)),                 # row 2 sums to 1.1
    ("P0_data", 1, lambda a: a["P0_data"].__setitem__(2, -0.5)),                # negative entry
    ("P0_data", 0, lambda a: a["P0_data"].__setitem__(0, np.nan)),              # non-finite
    ("q", 3, lambda a: a["q"].__setitem__(3, np.inf)),
    ("mu0", None, lambda a: a["mu0"].__setitem__(0, 0.5)),                      # sums to 1.25
    ("mu0", 1, lambda a: a.update(mu0=np.array([0.5, -0.25, 0.5, 0.25]))),
    ("mu0", None, lambda a: a.update(mu0=np.full(3, 1 / 3))),                  # wrong shape
    ("terminal", 1, lambda a: a.update(terminal=np.array([False, True, False, True]))),  # not absorbing
    ("P0_indices", 1, lambda a: a["P0_indices"].__setitem__(2, 7)),
    ("features", 2, lambda a: a.update(features=np.array([[0.0], [1.0], [np.nan], [3.0]]))),
    ("q", None, lambda a: a.pop("q")),
]


@pytest.mark.parametrize("array,index,corrupt", BAD_INPUTS)
def test_bad_files_name_the_array_and_first_state(tmp_path, array, index, corrupt):
    a = _arrays()
    corrupt(a)
    path = tmp_path / "bad.npz"
    np.savez(path, **a)
    with pytest.raises(ProblemError) as e:
        load_lmdp_file(str(path)).validate("fe")
    assert e.value.array == array and e.value.index == index, str(e.value)
    assert "\n" not in str(e.value)


def test_first_exit_needs_a_reachable_terminal(tmp_path):
    a = _arrays()
    P = sp.csr_matrix(np.array([[0.5, 0.5, 0, 0], [0.5, 0.5, 0, 0], [0, 0, 0.5, 0.5], [0, 0, 0, 1.0]]))
    a.update(P0_indptr=P.indptr, P0_indices=P.indices, P0_data=P.data)
    np.savez(tmp_path / "trap.npz", **a)
    p = load_lmdp_file(str(tmp_path / "trap.npz"))
    with pytest.raises(ProblemError) as e:
        p.validate("fe")
    assert e.value.array == "terminal" and e.value.index == 0
    p.validate("ihd", 0.9)  # fine for the discounted formulation


def test_average_cost_needs_one_closed_class():
    P = sp.csr_matrix(np.eye(3))
    from nmdp_torch.problems.tabular import make_problem
    p = make_problem(P, np.ones(3), np.full(3, 1 / 3), np.zeros(3, bool))
    with pytest.raises(ProblemError) as e:
        p.validate("ih")
    assert e.value.array == "P0"


@pytest.mark.parametrize("gamma", [0.0, 1.0, 1.5, -0.1])
def test_gamma_outside_unit_interval(gamma):
    with pytest.raises(ConfigError, match="gamma"):
        grid_world(3, 3, formulation="ihd").validate("ihd", gamma)


def test_missing_or_unreadable_file(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_lmdp_file(str(tmp_path / "nope.npz"))
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(UserError, match="not an npz archive"):
        load_lmdp_file(str(tmp_path / "junk.npz"))
