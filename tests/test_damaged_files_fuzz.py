"""Damaged and unusual user files found by fuzzing the problem loaders, checkpoints and run
folders: each is refused in one line naming the array, key or feature (and the first bad
index where there is one), or it works and gives the right answer."""

from __future__ import annotations

import io
import os
import zipfile

import numpy as np
import pytest

from nmdp_torch.errors import ProblemError, UserError
from nmdp_torch.problems import files
from nmdp_torch.problems.lmdp_file import load_lmdp_file
from nmdp_torch.problems.tabular import make_problem


def _ring(n: int = 4, q: float = 1.0) -> dict[str, np.ndarray]:
    """States 0 … n−2 stay or step right with probability ½ each; n−1 is terminal (cost 0)."""
    import scipy.sparse as sp
    rows, cols, vals = [], [], []
    for i in range(n - 1):
        rows += [i, i]; cols += [i, i + 1]; vals += [0.5, 0.5]
    rows.append(n - 1); cols.append(n - 1); vals.append(1.0)
    P = sp.csr_matrix((vals, (rows, cols)), shape=(n, n))
    qv = np.full(n, q); qv[-1] = 0.0
    mu0 = np.zeros(n); mu0[0] = 1.0
    terminal = np.zeros(n, bool); terminal[-1] = True
    return dict(P0_indptr=P.indptr.astype(np.int64), P0_indices=P.indices.astype(np.int64), P0_data=P.data,
                q=qv, mu0=mu0, terminal=terminal)


def _save(tmp_path, arrays, name="p.npz"):
    path = tmp_path / name
    np.savez(path, **arrays)
    return str(path)


# ---------------------------------------------------------------------- the archive
def test_a_member_that_is_not_a_npy_array_is_named(tmp_path):
    # np.load returns such a member as raw bytes; it read as "q: must be a non-empty vector, got shape ()"
    path = tmp_path / "p.npz"
    with zipfile.ZipFile(path, "w") as z:
        for k, v in _ring().items():
            buf = io.BytesIO()
            np.save(buf, v)
            z.writestr(k + ".npy", b"garbage" if k == "q" else buf.getvalue())
    with pytest.raises(UserError, match=r"member 'q' is not a numpy array"):
        load_lmdp_file(str(path))


def test_a_folder_symlink_loop_and_unreadable_file_say_what_they_are(tmp_path, monkeypatch):
    with pytest.raises(UserError, match="is a folder"):
        load_lmdp_file(str(tmp_path))
    loop = tmp_path / "loop.npz"
    os.symlink(loop, loop)
    with pytest.raises(UserError, match="symbolic link that cannot be followed"):
        load_lmdp_file(str(loop))
    path = _save(tmp_path, _ring())

    def no_permission(*args, **kw):      # what open() does to a user without read permission
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(files, "open", no_permission, raising=False)
    with pytest.raises(UserError, match="cannot read it .Permission denied"):   # was a traceback
        load_lmdp_file(path)


def test_a_path_with_spaces_loads(tmp_path):
    assert load_lmdp_file(_save(tmp_path, _ring(), "my problem.npz")).n == 4


# ---------------------------------------------------------------------- keys and shapes
@pytest.mark.parametrize("key", ["P0_indptr", "P0_indices", "q", "mu0", "terminal"])
def test_a_0d_array_is_named(tmp_path, key):
    a = _ring()
    a[key] = np.array(a[key][0])
    with pytest.raises(ProblemError, match=rf"^invalid problem: {key}: must be a 1-D array, got shape \(\)"):
        load_lmdp_file(_save(tmp_path, a))


@pytest.mark.parametrize("key", ["P0_indptr", "P0_indices", "P0_data"])
def test_a_2d_csr_array_is_named_by_its_shape(tmp_path, key):
    # P0_indptr (n+1, 1) read "length 5 must be n + 1 = 5"; indices and data both (nnz, 1) reached scipy
    a = _ring()
    a[key] = a[key].reshape(-1, 1)
    with pytest.raises(ProblemError, match=rf"{key}: must be a 1-D array, got shape \(\d+, 1\)"):
        load_lmdp_file(_save(tmp_path, a))


def test_an_unknown_or_miscased_array_is_refused_not_dropped(tmp_path):
    a = _ring()
    a["Features"] = np.ones((4, 2))     # was silently ignored: the run had no features
    with pytest.raises(ProblemError, match=r"Features: unknown array .*did you mean 'features'"):
        load_lmdp_file(_save(tmp_path, a))
    a = _ring()
    a["Q"] = a.pop("q")
    with pytest.raises(ProblemError, match=r"q: missing .*the file has 'Q'"):
        load_lmdp_file(_save(tmp_path, a))


def test_terminal_integers_other_than_0_1_name_the_state(tmp_path):
    a = _ring()
    a["terminal"] = a["terminal"].astype(np.int64) * 2
    with pytest.raises(ProblemError, match=r"terminal\[3\]: holds 2"):
        load_lmdp_file(_save(tmp_path, a))


def test_a_decreasing_unsigned_indptr_is_refused(tmp_path):
    # np.diff of a uint64 array wraps around, so a decreasing one looked increasing
    a = _ring()
    ip = a["P0_indptr"].astype(np.uint64)
    ip[1], ip[2] = ip[2], ip[1]
    a["P0_indptr"] = ip
    with pytest.raises(ProblemError, match=r"P0_indptr\[\d\]: must be non-decreasing"):
        load_lmdp_file(_save(tmp_path, a))


@pytest.mark.parametrize("dtype", [np.int32, np.uint8, ">i8", ">u4"])
def test_integer_and_big_endian_csr_arrays_give_the_same_problem(tmp_path, dtype):
    a = _ring()
    ref = load_lmdp_file(_save(tmp_path, a, "ref.npz"))
    a["P0_indptr"], a["P0_indices"] = a["P0_indptr"].astype(dtype), a["P0_indices"].astype(dtype)
    a["q"], a["P0_data"] = a["q"].astype(">f8"), a["P0_data"].astype(">f8")
    p = load_lmdp_file(_save(tmp_path, a)).validate("fe")
    assert (p.indices == ref.indices).all() and (p.p0 == ref.p0).all() and (p.q == ref.q).all()


# ---------------------------------------------------------------------- problems valid for some formulations
def _one_loop(q0: float):
    """State 0 stays with probability ½ or exits to the terminal state 1 (cost 0)."""
    import scipy.sparse as sp
    P = sp.csr_matrix(np.array([[0.5, 0.5], [0.0, 1.0]]))
    return make_problem(P, [q0, 0.0], [1.0, 0.0], [False, True])


def test_first_exit_whose_optimum_never_exits_is_refused_but_works_just_below():
    # G = ½ e^{-q0} on state 0: v* is finite iff ½ e^{-q0} < 1, i.e. q0 > -log 2. A ring at q = -1 went
    # through and the trainer reported optimum=-2.8e+40 for a value that is -inf
    from nmdp_torch.exact.lmdp import solve
    with pytest.raises(ProblemError, match=r"q\[0\]: first exit: .*cost rate -0.01 per step.* -inf"):
        _one_loop(-np.log(2) - 0.01).validate("fe")
    with pytest.raises(ProblemError, match=r"q\[0\]: first exit: .*cost rate -1e-06 per step"):
        _one_loop(-np.log(2) - 1e-6).validate("fe")
    q0 = -np.log(2) + 0.01
    p = _one_loop(q0).validate("fe")
    g = 0.5 * np.exp(-q0)
    v = solve(p, "fe").v
    assert float(v[0]) == pytest.approx(-np.log(g / (1 - g)), rel=1e-9)
    _one_loop(-np.log(2) - 0.01).validate("ihd", 0.9)   # discounting keeps it finite


def test_a_negative_cost_cycle_among_larger_components_is_found():
    # a 3-state cycle 0 → 1 → 2 → 0 with a small exit from 2; row sums of G straddle 1 so the
    # bounds do not settle it and the dense root does
    import scipy.sparse as sp
    P = np.zeros((4, 4))
    P[0, 1] = P[1, 2] = 1.0
    P[2, 0], P[2, 3], P[3, 3] = 0.9, 0.1, 1.0
    q = np.array([-0.3, 0.1, 0.05, 0.0])        # G row sums on the cycle: 1.35, 0.90, 0.86
    p = make_problem(sp.csr_matrix(P), q, [1, 0, 0, 0], [False, False, False, True])
    root = (0.9 * np.exp(-q[:3].sum())) ** (1 / 3)
    assert root > 1
    with pytest.raises(ProblemError, match=r"q\[0\]: first exit"):
        p.validate("fe")
    q[0] = 0.2                                   # now the cycle loses: accepted
    make_problem(sp.csr_matrix(P), q, [1, 0, 0, 0], [False, False, False, True]).validate("fe")


def test_degenerate_sizes_say_why_for_each_formulation():
    import scipy.sparse as sp
    one = lambda terminal: make_problem(sp.csr_matrix(np.ones((1, 1))), [2.0], [1.0], [terminal])
    # n = 1 terminal: FE and IH were tracebacks in the exact solvers; IHD works (v = q / (1 - γ))
    with pytest.raises(ProblemError, match=r"terminal: every state is terminal"):
        one(True).validate("fe")
    with pytest.raises(ProblemError, match=r"average-cost formulation needs at least 2 states"):
        one(False).validate("ih")
    from nmdp_torch.exact.lmdp import solve
    assert float(solve(one(False).validate("ihd", 0.9), "ihd", 0.9).v[0]) == pytest.approx(20.0, rel=1e-12)
    # all of μ0 on a terminal: the FE trainer's first step was a non-finite KL
    p = _one_loop(1.0)
    p.mu0 = p.mu0.flip(0)
    with pytest.raises(ProblemError, match=r"mu0: puts all its mass on terminal states"):
        p.validate("fe")
    p.validate("ihd", 0.9)


# ---------------------------------------------------------------------- LDS files
def _lds(**changes):
    a = dict(A=np.array([[1.0, 0.1], [0.0, 1.0]]), B=np.array([[0.0], [0.1]]), Sigma=np.array([[1.0]]),
             m0=np.array([1.0, 0.0]), S0=0.01 * np.eye(2), T=np.array(5), Q=np.eye(2), R=np.array([[0.1]]),
             QT=np.eye(2))
    a.update(changes)
    return a


@pytest.mark.parametrize("changes, message", [
    # a LAPACK 'illegal value' RuntimeError traceback in the Riccati solve
    (dict(A=1e200 * np.eye(2)), r"^invalid problem: A: the passive system .* exceeds 1e\+100 .* by step 1 of 5"),
    (dict(A=10 * np.eye(2), T=np.array(300)), r"^invalid problem: A: .* by step 50 of 300 .*spectral radius of A 10"),
    # 'non-finite grad_norm' at iteration 1, which named no array
    (dict(Q=1e300 * np.eye(2)), r"^invalid problem: Q: the passive system"),
    (dict(m0=np.array([1e200, 0.0])), r"^invalid problem: m0: the passive system"),
    (dict(Sigma=np.array([[1e300]])), r"^invalid problem: B: the actuator noise's covariance B Sigma"),
    # an IndexError traceback
    (dict(B=np.zeros((2, 0)), Sigma=np.zeros((0, 0)), R=np.zeros((0, 0))), r"^invalid problem: B: needs at least one input column"),
    (dict(A=np.array([[1.0, np.inf], [0.0, 1.0]])), r"^invalid problem: A\[0, 1\]: non-finite entry"),
    (dict(T=np.array(1e300)), r"^invalid problem: horizon: 1e\+300 steps need"),
    # L-BFGS's RuntimeError on an empty gradient
    (dict(mask=np.zeros((1, 2), bool)), r"^invalid problem: mask: has no free entry"),
])
def test_lds_files_beyond_float64_or_without_inputs_are_named(tmp_path, changes, message):
    from nmdp_torch.problems.lds import load_lds_file
    with pytest.raises(ProblemError, match=message):
        load_lds_file(_save(tmp_path, _lds(**changes)))


def test_an_unstable_lds_within_float64_is_still_accepted_and_solved(tmp_path):
    # spectral radius 10 over 20 steps: a passive second moment of 1e40, well inside the limit
    from nmdp_torch.exact.lds import riccati, riccati_residual
    from nmdp_torch.problems.lds import load_lds_file
    p = load_lds_file(_save(tmp_path, _lds(A=10 * np.eye(2), B=np.eye(2), Sigma=np.eye(2), R=np.eye(2), T=np.array(20))))
    sol = riccati(p)
    assert np.isfinite(sol.cost) and sol.cost > 0
    assert riccati_residual(p, sol) < 1e-8


# ---------------------------------------------------------------------- checkpoints and run folders
@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    from conftest import run_cli
    d = tmp_path_factory.mktemp("run")
    r = run_cli("train.py", "algo.iterations=2", "problem.height=4", "problem.width=4", "progress=false",
                "hydra.run.dir=a", cwd=str(d))
    assert r.returncode == 0, r.stderr
    return d / "a"


def _one_line(r, status=2):
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip() and not ln.startswith("run dir")]
    assert r.returncode == status, r.stderr
    assert "Traceback" not in r.stderr and len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    return lines[0]


def _edited(run_folder, tmp_path, edit):
    import torch
    ckpt = torch.load(run_folder / "checkpoint.pt", weights_only=True)
    edit(ckpt)
    path = tmp_path / "checkpoint.pt"
    torch.save(ckpt, path)
    return path


def _trainer(run_folder):
    import torch
    from omegaconf import OmegaConf

    from nmdp_torch.trainers import build_trainer
    ckpt = torch.load(run_folder / "checkpoint.pt", weights_only=True)
    return build_trainer(OmegaConf.create(ckpt["config"]), str(run_folder.parent / "scratch"))


@pytest.mark.parametrize("edit, message", [
    # load_state_dict casts: a bool tilt read as 0/1 evaluated to J = 30.9 (the run's J: 7.2)
    (lambda c: c["state"]["policy"].update({"tilt.f": c["state"]["policy"]["tilt.f"] > 0}),
     r"state/policy/tilt.f has dtype torch.bool, where the trainer's is torch.float64"),
    (lambda c: c["state"]["policy"].update({"tilt.f": c["state"]["policy"]["tilt.f"].half()}),
     r"state/policy/tilt.f has dtype torch.float16"),
    # silently ignored
    (lambda c: c["state"].update(bogus={"a": 1}), r"state/bogus is not an entry this trainer writes"),
    # 'Error(s) in loading state_dict for TiltedPolicy:', which named nothing
    (lambda c: c["state"]["policy"].pop("tilt.f"), r"state/policy/tilt.f is missing"),
    (lambda c: c["state"]["policy"].update({"tilt.f": 1.0}), r"state/policy/tilt.f is a float, not a tensor"),
])
def test_a_state_entry_that_loading_would_cast_or_drop_is_named(run_folder, tmp_path, edit, message):
    import torch

    from nmdp_torch.cli import _check_state_fits
    path = _edited(run_folder, tmp_path, edit)
    with pytest.raises(UserError, match=message):
        _check_state_fits(_trainer(run_folder), torch.load(path, weights_only=True), str(path))


def test_the_written_state_fits_its_trainer(run_folder):
    import torch

    from nmdp_torch.checkpoint import state_misfit
    assert state_misfit(_trainer(run_folder).state_dict(),
                        torch.load(run_folder / "checkpoint.pt", weights_only=True)["state"]) is None


@pytest.mark.parametrize("edit, message", [
    # torch.set_rng_state's RuntimeError traceback
    (lambda c: c.update(torch_rng=c["torch_rng"][:10]), r"'torch_rng' has shape \(10,\), a torch RNG state"),
    (lambda c: c.update(format=2), r"a checkpoint of format 2 \(another version of this program\)"),
])
def test_checkpoint_records_that_cannot_be_used_are_named(run_folder, tmp_path, edit, message):
    from nmdp_torch.checkpoint import load_checkpoint
    with pytest.raises(UserError, match=message):
        load_checkpoint(str(_edited(run_folder, tmp_path, edit)))


def test_an_unreadable_or_unfollowable_checkpoint_is_one_line(run_folder, tmp_path, monkeypatch):
    from nmdp_torch import checkpoint
    (tmp_path / "loop").mkdir()
    os.symlink("checkpoint.pt", tmp_path / "loop" / "checkpoint.pt")
    with pytest.raises(UserError, match="symbolic link that cannot be followed"):
        checkpoint.load_checkpoint(str(tmp_path / "loop"))
    (tmp_path / "dir" / "checkpoint.pt").mkdir(parents=True)
    with pytest.raises(UserError, match="checkpoint.pt: is a folder"):
        checkpoint.load_checkpoint(str(tmp_path / "dir"))

    def no_permission(*args, **kw):
        raise PermissionError(13, "Permission denied")
    monkeypatch.setattr(checkpoint, "open", no_permission, raising=False)
    with pytest.raises(UserError, match=r"cannot read the checkpoint \(Permission denied\)"):   # a traceback
        checkpoint.load_checkpoint(str(run_folder))


def test_evaluate_and_resume_refuse_damaged_state_and_config_in_one_line(run_folder, tmp_path):
    from conftest import run_cli
    inf = _edited(run_folder, tmp_path, lambda c: c["state"]["policy"].update(
        {"tilt.f": torch_full_like(c["state"]["policy"]["tilt.f"], float("inf"))}))
    # evaluated as 'the policy never exits from state 0' (exit 1); resumed likewise
    for script, arg in (("evaluate.py", f"checkpoint={inf}"), ("train.py", f"resume={inf}")):
        line = _one_line(run_cli(script, arg, "algo.iterations=3" if script == "train.py" else "num_rollouts=10",
                                 "hydra.run.dir=out", cwd=str(tmp_path)))
        assert "non-finite values in policy.tilt.f" in line
    # a saved config out of range: an evaluate.py traceback from numpy ('negative dimensions')
    bad = _edited(run_folder, tmp_path, lambda c: c.update(config=c["config"].replace("height: 4", "height: -3")))
    line = _one_line(run_cli("evaluate.py", f"checkpoint={bad}", "hydra.run.dir=out2", cwd=str(tmp_path)))
    assert "its config: problem.height=-3: must be >= 1" in line


def torch_full_like(t, value):
    import torch
    return torch.full_like(t, value)


def test_a_run_folder_that_cannot_be_written_is_refused_before_hydra_makes_it(tmp_path, monkeypatch, capsys):
    # Hydra's own attempt was an OSError traceback ('Unable to configure handler' for an existing
    # read-only folder); checked for real on a read-only bind mount by the fuzz driver
    from nmdp_torch import cli
    ro = tmp_path / "ro"
    (ro / "run").mkdir(parents=True)
    real = os.access
    monkeypatch.setattr(cli.os, "access", lambda p, mode: False if str(p).startswith(str(ro)) else real(p, mode))
    train = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "train.py")
    for target in (ro / "run", ro / "new" / "deeper"):
        with pytest.raises(SystemExit) as e:
            cli.check_writable([train, f"hydra.run.dir={target}"], "train")
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: cannot write the run folder: ") and len(err.splitlines()) == 1
    monkeypatch.chdir(ro)      # the default outputs/train/${...}/${now:...} under a read-only cwd
    with pytest.raises(SystemExit):
        cli.check_writable([train, "algo.iterations=2"], "train")
    monkeypatch.chdir(tmp_path)
    cli.check_writable([train, "algo.iterations=2"], "train")       # writable: nothing said


def test_a_checkpoint_write_the_disk_refuses_is_one_line_and_keeps_the_previous(tmp_path, monkeypatch):
    import errno

    import torch

    from nmdp_torch import checkpoint
    path = str(tmp_path / "checkpoint.pt")
    checkpoint.save_checkpoint(path, {"iteration": 1})
    before = open(path, "rb").read()

    def short_write(obj, f):     # what torch.save raised on a full tmpfs
        f.write(b"PK")
        raise RuntimeError("[enforce fail at inline_container.cc:671] . unexpected pos 4992 vs 4944")
    monkeypatch.setattr(torch, "save", short_write)
    with pytest.raises(UserError, match=r"cannot write .*checkpoint.pt: the write was cut short .*the previous one is intact"):
        checkpoint.save_checkpoint(path, {"iteration": 2})
    assert open(path, "rb").read() == before and os.listdir(tmp_path) == ["checkpoint.pt"]

    def full(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(checkpoint, "atomic_write", full)
    with pytest.raises(UserError, match=r"cannot write .*metrics.json: No space left on device$"):
        checkpoint.write_json(str(tmp_path / "metrics.json"), {"a": 1})


def test_a_second_train_py_in_the_same_run_folder_is_refused(tmp_path, monkeypatch):
    # two resumes into one hydra.run.dir both ran, interleaving checkpoints and TensorBoard events
    from nmdp_torch import cli
    monkeypatch.setattr(cli, "_LOCK", None)
    cli._lock_run_dir(str(tmp_path))
    first = cli._LOCK
    try:
        with pytest.raises(UserError, match="another train.py is running in"):
            cli._lock_run_dir(str(tmp_path))      # a second open file description: as another process
    finally:
        first.close()
    cli._lock_run_dir(str(tmp_path))              # released with its holder
    cli._LOCK.close()


@pytest.mark.parametrize("q0", [1e300, -1e300, 1e101])
def test_a_cost_beyond_float64s_room_is_refused_naming_the_state(tmp_path, q0):
    # q = 1e300 trained to 'non-finite grad_norm' at iteration 1 in every formulation
    a = _ring()
    a["q"][1] = q0
    with pytest.raises(ProblemError, match=r"q\[1\]: \|q\| exceeds 1e\+100"):
        load_lmdp_file(_save(tmp_path, a)).validate("ihd", 0.9)


def test_a_cost_at_the_limit_is_solved_exactly(tmp_path):
    from nmdp_torch.exact.lmdp import solve
    a = _ring(4, q=1e100)
    p = load_lmdp_file(_save(tmp_path, a)).validate("ihd", 0.5)
    # IHD with a deterministic-looking optimum: from state 2 the cheapest plan is to move right at
    # once; v(2) = q + γ v(3) - log P0(3|2) costs, all dominated by q = 1e100
    v = solve(p, "ihd", 0.5).v
    assert np.isfinite(v.numpy()).all() and float(v[2]) == pytest.approx(1e100, rel=1e-9)


def test_an_nmdp_problem_without_an_exact_optimum_is_one_line(tmp_path):
    # cost_type=nmdp, first exit, a stay-or-step ring at q = -1: a negative-cost cycle (v = -inf);
    # exact.nmdp's value iteration raised its RuntimeError as a traceback; its finite algorithms name the cycle
    from conftest import run_cli
    path = _save(tmp_path, _ring(4, q=-1.0))
    r = run_cli("train.py", "problem=lmdp_file", f"problem.path={path}", "problem.cost_type=nmdp",
                "algo.iterations=2", "progress=false", "hydra.run.dir=out", cwd=str(tmp_path))
    line = _one_line(r, status=1)
    assert "NMDP first-exit infimum: staying at state" in line and "the infimum is −∞" in line
    assert not (tmp_path / "out").exists()


def test_features_beyond_float64s_room_are_refused_naming_the_state(tmp_path):
    # critic=lstd critic.features=problem: 'non-finite grad_norm' at iteration 1
    a = _ring()
    a["features"] = np.ones((4, 2))
    a["features"][2, 1] = 1e300
    with pytest.raises(ProblemError, match=r"features\[2\]: has an entry beyond 1e\+100"):
        load_lmdp_file(_save(tmp_path, a)).validate("fe")
    a["features"][2, 1] = 1e100
    load_lmdp_file(_save(tmp_path, a)).validate("fe")
