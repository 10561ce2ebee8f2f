"""Devices: the neural trainers' device code paths, exercised on the CPU (this machine has no GPU;
the CUDA tests run only where torch sees one).

* ``device=cpu`` is bit-identical to the code before the device paths (fingerprints of every
  neural trainer's state after a few iterations, tests/data/device_cpu_reference.json);
* placement lint: one iteration of every neural trainer under a TorchFunctionMode that records
  each tensor factory (torch.zeros, arange, tensor, ...) called without ``device=`` from the
  device-aware code (policies, the finite-horizon gradients, the natural gradient, Theorem 8, the
  finite-horizon and PPO trainers). On a GPU such a call puts a tensor on the CPU beside CUDA
  ones; here it is caught on the CPU;
* refusals: bad strings, trainers without a device path, ``device=cuda`` without a visible GPU
  (one line, exit status 1, no run folder left behind);
* checkpoints: written from the CPU, read with ``map_location`` (a file whose tensors claim
  ``cuda:0`` loads here), and resumed/evaluated on an explicit device.
"""

from __future__ import annotations

import inspect
import json
import os
import subprocess
import sys
import types

import pytest
import torch
from torch.overrides import TorchFunctionMode

from device_reference import CASES, ROOT, compose, fingerprint, run_case
from nmdp_torch.checkpoint import load_checkpoint, save_checkpoint, to_host
from nmdp_torch.errors import ConfigError, DeviceUnavailableError
from nmdp_torch.trainers import build_trainer
from nmdp_torch.trainers.base import check_device

torch.set_num_threads(1)
CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="no CUDA device visible to torch")


# ---------------------------------------------------------------------- bit-identical on the CPU
REFERENCE = json.load(open(os.path.join(ROOT, "tests", "data", "device_cpu_reference.json")))["fingerprints"]


@pytest.mark.parametrize("name", sorted(CASES))
def test_cpu_results_are_bit_identical_to_the_code_before_devices(tmp_path, name):
    """The same seed gives the same state (parameters, optimiser and critic state, step sizes)
    after the case's iterations as the code before the device paths (commit 19932a8)."""
    assert run_case(name, str(tmp_path)) == REFERENCE[name]


@pytest.mark.parametrize("name", ["nmdp_reinforce_rbf", "ppo_pendulum", "candidates_ihd_natural"])
def test_an_explicit_cpu_device_string_is_the_same_run(tmp_path, name):
    assert run_case(name, str(tmp_path), "device=cpu:0") == REFERENCE[name]


def test_the_fingerprint_sees_a_changed_bit():
    a = {"theta": torch.zeros(3, dtype=torch.float64), "step": 0.5}
    b = {"theta": torch.tensor([0.0, 0.0, 5e-324], dtype=torch.float64), "step": 0.5}
    assert fingerprint(a) != fingerprint(b) and fingerprint(a) == fingerprint({k: a[k] for k in ("step", "theta")})


# ---------------------------------------------------------------------- placement lint
FACTORIES = {torch.zeros, torch.ones, torch.empty, torch.full, torch.arange, torch.linspace, torch.logspace,
             torch.eye, torch.tensor, torch.as_tensor, torch.randn, torch.rand, torch.randint, torch.randperm,
             torch.scalar_tensor, torch.empty_strided, torch.tril_indices, torch.triu_indices}


def _codes(obj, out: set) -> None:
    """Every code object of a function, with its lambdas, comprehensions and inner functions."""
    code = getattr(obj, "__code__", None)
    if code is None:
        return
    stack = [code]
    while stack:
        c = stack.pop()
        out.add(c)
        stack += [k for k in c.co_consts if isinstance(k, types.CodeType)]


def device_side_code() -> set:
    """The code that must say where each new tensor goes: whole modules, and the functions of
    shared modules that the neural trainers call on parameters and gradients."""
    import nmdp_torch.gradients.finite_horizon as fh_grad
    import nmdp_torch.gradients.infinite_horizon as ih_grad
    import nmdp_torch.gradients.natural as natural
    import nmdp_torch.policies.rbf as rbf
    import nmdp_torch.policies.state as state
    import nmdp_torch.policies.tilted as tilted
    import nmdp_torch.trainers.actor_critic as ac
    import nmdp_torch.trainers.finite_horizon as fh
    import nmdp_torch.trainers.ppo as ppo
    from nmdp_torch.critics.td import TDCritic

    out: set = set()
    for mod in (fh_grad, natural, rbf, state, tilted, fh, ppo):
        for _, obj in vars(mod).items():
            if inspect.isfunction(obj) and obj.__module__ == mod.__name__:
                _codes(obj, out)
            elif inspect.isclass(obj) and obj.__module__ == mod.__name__:
                for v in vars(obj).values():
                    _codes(getattr(v, "fget", None) or getattr(v, "__func__", None) or v, out)
    for fn in (ih_grad.theorem8_gradient, ih_grad.theorem8_weights, ih_grad._grad, ac.trust_region_step, ac.tilted_policy_step,
               TDCritic._v_features, TDCritic.values):
        _codes(fn, out)
    return out


class UnplacedFactories(TorchFunctionMode):
    """Records tensor factories called without ``device=`` directly from ``codes``."""

    def __init__(self, codes: set):
        super().__init__()
        self.codes, self.found = codes, []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in FACTORIES and "device" not in kwargs:
            caller = sys._getframe(1)
            if caller.f_code in self.codes:
                where = f"{os.path.relpath(caller.f_code.co_filename, ROOT)}:{caller.f_lineno}"
                self.found.append(f"{where} torch.{func.__name__} without device=")
        return func(*args, **kwargs)


def test_the_placement_lint_catches_an_unplaced_factory():
    def bad(x):
        return x + torch.zeros(x.shape)                 # on a GPU: a CPU tensor beside a CUDA one

    def good(x):
        return x + torch.zeros(x.shape, device=x.device)

    codes: set = set()
    _codes(bad, codes)
    _codes(good, codes)
    with UnplacedFactories(codes) as lint:
        good(torch.ones(2))
        assert lint.found == []
        bad(torch.ones(2))
    assert len(lint.found) == 1 and "torch.zeros without device=" in lint.found[0]


LINT_CASES = ["nmdp_reinforce_rbf", "nmdp_reinforce_noiseless_mlp", "gauss_newton_rbf", "pi2_paper_rbf",
              "pi2_reference_mlp", "pi2_reference_rbf_tv", "reinforce_rbf", "cartpole_mlp_nmdp_reinforce",
              "ppo_pendulum", "candidates_ihd_natural", "candidates_fe_adam"]
LINT_EXTRA = {"nmdp_reinforce_rbf": ["algo.linesearch=none"], "cartpole_mlp_nmdp_reinforce": ["policy.time_varying=true"]}


@pytest.mark.parametrize("name", LINT_CASES)
def test_every_new_tensor_in_the_device_code_names_its_device(tmp_path, name):
    """One iteration of the trainer (its construction too) under the placement lint."""
    from nmdp_torch.seeding import seed_everything
    overrides, _ = CASES[name]
    cfg = compose(*overrides, *LINT_EXTRA.get(name, []), "device=cpu")
    seed_everything(int(cfg.seed))
    with UnplacedFactories(device_side_code()) as lint:
        trainer = build_trainer(cfg, str(tmp_path))
        trainer.train_step(0)
    assert trainer.device == torch.device("cpu")
    assert lint.found == [], "\n".join(sorted(set(lint.found)))


# ---------------------------------------------------------------------- refusals
def test_device_strings_and_trainers_without_a_device_path_are_refused_in_one_line():
    assert check_device("cpu", "ppo", None) == torch.device("cpu")
    assert check_device("cpu:0", "actor_critic") == torch.device("cpu")
    with pytest.raises(ConfigError, match="is not a torch device"):
        check_device("gpu0", "ppo", None)
    with pytest.raises(ConfigError, match="algo=actor_critic runs on the CPU only .*scipy sparse"):
        from nmdp_torch.trainers.actor_critic import ActorCriticTrainer
        check_device("cuda", "actor_critic", ActorCriticTrainer.cpu_only)
    with pytest.raises(ConfigError, match="only device=cpu and device=cuda"):
        check_device("mps", "ppo", None)


@pytest.mark.skipif(CUDA, reason="checks the machine without a GPU")
def test_cuda_without_a_visible_gpu_is_one_line():
    with pytest.raises(DeviceUnavailableError, match=r"device=cuda: no CUDA device visible to torch"):
        check_device("cuda", "ppo", None)
    with pytest.raises(DeviceUnavailableError, match=r"device=cuda:1: no CUDA device visible"):
        check_device("cuda:1", "candidate_actor_critic", None)


@pytest.mark.skipif(CUDA, reason="checks the machine without a GPU")
@pytest.mark.parametrize("overrides, status, says", [
    (["problem=pendulum", "algo.iterations=1", "device=cuda"], 1, "device=cuda: no CUDA device visible to torch"),
    (["problem=pendulum_lmdp", "algo.iterations=1", "device=cuda"], 1, "device=cuda: no CUDA device visible"),
    (["algo.iterations=1", "device=cuda"], 2, "device=cuda: algo=actor_critic runs on the CPU only"),
    (["problem=lds", "device=cuda"], 2, "runs on the CPU only (the LDS gains"),
    (["problem=pendulum", "device=tpu9"], 2, "is not a torch device"),
])
def test_train_py_refuses_in_one_line_and_leaves_no_run_folder(tmp_path, overrides, status, says):
    run = tmp_path / "outputs" / "r"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), *overrides, f"hydra.run.dir={run}"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=240,
                       env={**os.environ, "PYTHONPATH": ROOT})
    assert r.returncode == status, r.stderr
    lines = [l for l in r.stderr.splitlines() if l.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], r.stderr
    assert not run.exists() and not (tmp_path / "outputs").exists()


# ---------------------------------------------------------------------- checkpoints
def test_checkpoints_are_written_from_the_cpu_and_keep_their_structure(tmp_path):
    net = torch.nn.Linear(2, 1, dtype=torch.float64)
    state = {"policy": net.state_dict(), "list": [torch.ones(2), 3], "tuple": (torch.zeros(1),), "x": 1.5}
    host = to_host(state)
    assert host["policy"]._metadata == state["policy"]._metadata      # module version records kept
    assert isinstance(host["tuple"], tuple) and host["list"][1] == 3
    assert all(t.device.type == "cpu" for t in (host["list"][0], host["tuple"][0], *host["policy"].values()))
    meta = {"w": torch.empty(3, device="meta")}   # a tensor off the CPU: to_host must move it (meta cannot)
    with pytest.raises((NotImplementedError, RuntimeError)):
        to_host(meta)


def _claiming_cuda(path: str, payload: dict, monkeypatch) -> None:
    """A checkpoint whose storages are recorded as living on cuda:0, as a GPU run's would be
    without :func:`to_host` (torch.save writes each storage's location tag)."""
    import torch.serialization as ser
    monkeypatch.setattr(ser, "location_tag", lambda storage: "cuda:0")
    torch.save({"format": 1, **payload}, path)
    monkeypatch.undo()


@pytest.mark.skipif(CUDA, reason="checks the machine without a GPU")
def test_a_checkpoint_from_a_gpu_loads_on_the_cpu_through_map_location(tmp_path, monkeypatch):
    path = str(tmp_path / "gpu.pt")
    config = "".join(f"{g}:\n  name: x\n" for g in ("problem", "formulation", "policy", "critic", "algo"))
    _claiming_cuda(path, {"config": config, "state": {"theta": torch.arange(4.0)}, "iteration": 0, "samples": 0,
                          "wall_time_s": 0.0, "overrides": [], "torch_rng": torch.get_rng_state()}, monkeypatch)
    with pytest.raises(RuntimeError, match="CUDA"):                # what map_location is for
        torch.load(path, weights_only=True)
    ckpt = load_checkpoint(path)                                   # map_location="cpu"
    assert ckpt["state"]["theta"].device.type == "cpu" and ckpt["state"]["theta"].tolist() == [0, 1, 2, 3]
    assert load_checkpoint(path, map_location=torch.device("cpu"))["state"]["theta"].sum() == 6


@pytest.mark.parametrize("name", ["nmdp_reinforce_rbf", "ppo_pendulum", "candidates_fe_adam"])
def test_resume_and_evaluate_with_an_explicit_device(tmp_path, name):
    """A checkpoint saved by a trainer on ``device`` restores into a trainer built for another
    device string (here cpu and cpu:0) and continues exactly as the uninterrupted run."""
    from nmdp_torch.seeding import seed_everything
    overrides, _ = CASES[name]
    cfg = compose(*overrides)
    seed_everything(int(cfg.seed))
    a = build_trainer(cfg, str(tmp_path / "a"))
    for it in range(2):
        a.train_step(it)
        a.iteration = it + 1
    a.save()
    ckpt = load_checkpoint(a.checkpoint_path, map_location=a.device)
    b = build_trainer(compose(*overrides, "device=cpu:0"), str(tmp_path / "b"))
    b.restore(ckpt)
    assert fingerprint(b.state_dict()) == fingerprint(a.state_dict())
    b.train_step(2)                                # from the checkpoint's global RNG state (PPO samples with it)
    torch.set_rng_state(ckpt["torch_rng"])
    a.train_step(2)
    assert fingerprint(b.state_dict()) == fingerprint(a.state_dict())


# ---------------------------------------------------------------------- on a GPU (skipped here)
@needs_cuda
@pytest.mark.parametrize("name", ["nmdp_reinforce_rbf", "gauss_newton_rbf", "pi2_paper_rbf", "pi2_reference_mlp",
                                  "pi2_reference_rbf_tv", "reinforce_rbf", "cartpole_mlp_nmdp_reinforce",
                                  "ppo_pendulum", "candidates_ihd_natural", "candidates_fe_adam"])
def test_cuda_runs_and_agrees_with_the_cpu(tmp_path, name):
    """Parameters on the GPU after the iterations; float64 on both devices, so the runs agree to
    rounding (different reduction orders), not bit for bit."""
    from nmdp_torch.seeding import seed_everything
    overrides, iterations = CASES[name]
    states = {}
    for dev in ("cpu", "cuda"):
        cfg = compose(*overrides, f"device={dev}")
        seed_everything(int(cfg.seed))
        t = build_trainer(cfg, str(tmp_path / dev))
        for it in range(iterations):
            t.train_step(it)
        assert all(p.device.type == dev for p in t.parameters())
        states[dev] = [p.detach().cpu() for p in t.parameters()]
    for c, g in zip(states["cpu"], states["cuda"]):
        torch.testing.assert_close(g, c, rtol=1e-6, atol=1e-8)


# ---------------------------------------------------------------------- a simulated second device
from sim_device import SIM, DeviceMixError, SimulatedDevice, resident  # noqa: E402


def test_the_simulated_device_refuses_what_cuda_refuses():
    with SimulatedDevice() as sim:
        w = torch.nn.Linear(3, 1, dtype=torch.float64).to(SIM)
        assert resident(w.weight) and w.weight.device == SIM
        x = torch.ones(4, 3, dtype=torch.float64)
        with pytest.raises(DeviceMixError, match="mixed with host"):
            w(x)                                                   # host input, resident weights
        y = w(x.to(SIM))
        assert resident(y) and resident(y * torch.tensor(2.0, dtype=torch.float64))   # 0-dim host scalar: fine
        z = y.to(x.device)
        assert not resident(z) and resident(y) and torch.equal(z, y.to(x.device))
        with pytest.raises(DeviceMixError, match="mixed with host"):
            y + torch.zeros(4, 1, dtype=torch.float64)             # the factory without device=
        assert resident(y + torch.zeros(4, 1, dtype=torch.float64, device=y.device))
        with pytest.raises(DeviceMixError, match="numpy"):
            y.detach().numpy()
        (g,) = torch.autograd.grad(w(x.to(SIM)).sum(), w.weight)
        assert resident(g) and resident(y[torch.tensor([0, 2])])  # a host index into a resident tensor
    assert len(sim.errors) == 3


# PPO is left out: tensordict and torchrl's Collector decide their casts by device *type*, so to
# them cpu:1 is the CPU and the simulation cannot see their transfers (the Collector's
# policy_device/env_device split is torchrl's own documented path). Its construction is checked.
SIM_CASES = ["nmdp_reinforce_rbf", "nmdp_reinforce_noiseless_mlp", "gauss_newton_rbf", "pi2_paper_rbf",
             "pi2_reference_mlp", "pi2_reference_rbf_tv", "reinforce_rbf", "cartpole_mlp_nmdp_reinforce",
             "candidates_ihd_natural", "candidates_fe_adam"]


@pytest.mark.parametrize("name", SIM_CASES)
def test_the_device_path_on_a_simulated_device_runs_and_gives_the_cpu_numbers(tmp_path, monkeypatch, name):
    """The trainer built for ``cpu:1`` (the simulated GPU): its parameters are resident, no
    operation mixes devices through the case's iterations, and the state (brought back to the
    host) is bit-identical to the CPU run's, transfers and all."""
    import nmdp_torch.trainers.base as base
    from nmdp_torch.seeding import seed_everything
    real = base.check_device
    monkeypatch.setattr(base, "check_device",
                        lambda device, algo, cpu_only=None, world_size=1: SIM if device == "cuda"
                        else real(device, algo, cpu_only, world_size))
    overrides, iterations = CASES[name]
    cfg = compose(*overrides, "device=cuda")
    seed_everything(int(cfg.seed))
    with SimulatedDevice() as sim:
        trainer = build_trainer(cfg, str(tmp_path))
        assert trainer.device == SIM and all(resident(p) for p in trainer.parameters())
        for it in range(iterations):
            trainer.train_step(it)
            trainer.iteration = it + 1
        assert all(resident(p) for p in trainer.parameters())
        trainer.save()                                         # written from the host
    assert sim.calls > 0 and sim.errors == []
    assert fingerprint(trainer.state_dict()) == REFERENCE[name]
    ckpt = load_checkpoint(trainer.checkpoint_path)
    assert all(not resident(p) for p in ckpt["state"].values() if isinstance(p, torch.Tensor))


def test_ppo_builds_on_the_simulated_device(tmp_path, monkeypatch):
    """Actor, critic and loss parameters resident; the Collector's dry run through the actor
    (environment tensors handed over as they are) mixes nothing."""
    import nmdp_torch.trainers.base as base
    monkeypatch.setattr(base, "check_device", lambda *a, **k: SIM)
    cfg = compose(*CASES["ppo_pendulum"][0], "device=cuda")
    with SimulatedDevice() as sim:
        trainer = build_trainer(cfg, str(tmp_path))
        assert trainer.device == SIM and all(resident(p) for p in trainer.parameters())
        loc, scale = trainer.head(torch.zeros(4, 2, dtype=torch.float64), torch.zeros(4, 1, dtype=torch.float64))
        assert resident(loc) and resident(scale)
    assert sim.calls > 0 and sim.errors == []


def test_evaluate_py_honours_device(tmp_path):
    """A checkpoint evaluates with device=cpu; device=cuda without a GPU is refused in one line
    (exit status 1) and leaves no evaluation folder."""
    env = {**os.environ, "PYTHONPATH": ROOT}
    run = tmp_path / "train"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "problem=pendulum", "problem.horizon=20",
                        "algo.iterations=1", "algo.num_rollouts=4", "progress=false", f"hydra.run.dir={run}"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stderr
    ev = lambda device, out: subprocess.run(
        [sys.executable, os.path.join(ROOT, "evaluate.py"), f"checkpoint={run / 'checkpoint.pt'}", "num_rollouts=4",
         "animate=false", f"device={device}", f"hydra.run.dir={out}"],
        cwd=tmp_path, capture_output=True, text=True, timeout=240, env=env)
    ok = ev("cpu", tmp_path / "ev_cpu")
    assert ok.returncode == 0, ok.stderr
    assert "noiseless_cost" in json.load(open(tmp_path / "ev_cpu" / "metrics.json"))
    if not CUDA:
        bad = ev("cuda", tmp_path / "ev_cuda")
        lines = [l for l in bad.stderr.splitlines() if l.strip()]
        assert bad.returncode == 1 and len(lines) == 1 and "no CUDA device visible to torch" in lines[0]
        assert not (tmp_path / "ev_cuda").exists()


def _run(overrides, iterations, tmp, device="cpu", sim=None):
    from nmdp_torch.seeding import seed_everything
    cfg = compose(*overrides, f"device={device}")
    seed_everything(int(cfg.seed))
    trainer = build_trainer(cfg, tmp)
    for it in range(iterations):
        trainer.train_step(it)
        trainer.iteration = it + 1
    if sim is not None:
        assert trainer.device == SIM and all(resident(p) for p in trainer.parameters())
    return fingerprint(trainer.state_dict())


@pytest.mark.parametrize("overrides", [
    ["problem=cartpole_lmdp", "formulation=ihd", "algo.num_trajectories=4", "algo.horizon=15", "algo.candidates=4",
     "critic.epochs=2", "policy.hidden=[8]", "critic.hidden=[8]"],
    ["problem=pendulum_lmdp", "formulation=ihd", "algo.num_trajectories=4", "algo.horizon=15", "algo.candidates=4",
     "critic=lstd", "critic.features=fourier", "policy.hidden=[8]", "algo.network_dtype=float32"],
    ["problem=arm2", "problem.horizon=12", "algo=nmdp_reinforce", "algo.num_rollouts=6", "algo.ls_rollouts=2"],
    ["problem=arm2", "problem.horizon=12", "algo=gauss_newton", "algo.num_rollouts=6", "algo.ls_rollouts=2",
     "policy.time_varying=true"],
    ["problem=arm2", "problem.horizon=12", "algo=pi2", "algo.form=reference", "algo.num_rollouts=6",
     "algo.linesearch=none"],
    ["problem=acrobot", "problem.horizon=12", "algo=reinforce", "algo.num_rollouts=6", "algo.linesearch=noiseless"],
], ids=["cartpole_lmdp_td", "pendulum_lmdp_lstd_float32", "arm2_nmdp_reinforce", "arm2_gauss_newton_tv",
        "arm2_pi2_reference", "acrobot_reinforce"])
def test_more_device_paths_on_the_simulated_device_match_the_cpu(tmp_path, monkeypatch, overrides):
    """Models with several actuators, a general MuJoCo LMDP, LSTD beside a resident f_θ, float32
    networks: the simulated-device run mixes nothing and equals the CPU run bit for bit."""
    import nmdp_torch.trainers.base as base
    cpu = _run(overrides, 2, str(tmp_path / "cpu"))
    real = base.check_device
    monkeypatch.setattr(base, "check_device",
                        lambda device, algo, cpu_only=None, world_size=1: SIM if device == "cuda"
                        else real(device, algo, cpu_only, world_size))
    with SimulatedDevice() as sim:
        on_sim = _run(overrides, 2, str(tmp_path / "sim"), "cuda", sim)
    assert sim.calls > 0 and sim.errors == []
    assert on_sim == cpu


@pytest.mark.parametrize("overrides", [
    ["problem=pendulum", "problem.horizon=20", "algo.num_rollouts=4", "algo.iterations=2"],
    ["problem=cartpole", "problem.horizon=12", "algo.num_rollouts=4", "algo.iterations=2"],
    pytest.param(["problem=pendulum_lmdp", "formulation=fe", "algo.iterations=1", "algo.num_trajectories=4",
                  "algo.horizon=20", "algo.candidates=4", "algo.eval_rollouts=4", "algo.eval_candidates=4",
                  "critic.epochs=1", "policy.hidden=[8]", "critic.hidden=[8]"],
                 marks=pytest.mark.slow),       # its final evaluation: 2000 steps under the simulator (~40 s)
], ids=["pendulum_fh", "cartpole_fh", "pendulum_lmdp_fe"])
def test_fit_save_and_evaluate_on_the_simulated_device(tmp_path, monkeypatch, overrides):
    """The whole loop on the simulated device: fit (NaN guard, checkpoint, final metrics),
    then evaluate.py's evaluate() with its figure; the checkpoint holds host tensors only."""
    import nmdp_torch.trainers.base as base
    from omegaconf import OmegaConf
    monkeypatch.setattr(base, "check_device", lambda *a, **k: SIM)
    cfg = compose(*overrides, "device=cuda")
    eval_cfg = OmegaConf.create({"num_rollouts": 4, "seed": 0, "animate": False, "num_threads": 1, "device": "cuda"})
    with SimulatedDevice() as sim:
        trainer = build_trainer(cfg, str(tmp_path / "run"))
        metrics = trainer.fit()
        os.makedirs(tmp_path / "eval")
        # the pendulum LMDP's figure solves the discretised problem on a grid (minutes): fit only
        out = None if "problem=pendulum_lmdp" in overrides else trainer.evaluate(eval_cfg, str(tmp_path / "eval"))
    assert sim.calls > 0 and sim.errors == []
    assert metrics["iterations"] == int(cfg.algo.iterations) and (out is None or out.get("figure"))
    ckpt = load_checkpoint(trainer.checkpoint_path)
    leaves = [t for t in torch.utils._pytree.tree_leaves(ckpt["state"]) if isinstance(t, torch.Tensor)]
    assert leaves and not any(resident(t) for t in leaves)


def test_cuda_checks_on_a_machine_that_has_one(monkeypatch):
    """What check_device says where torch does see GPUs (availability patched in): the index is
    checked, and torchrun with CUDA is refused (gloo collectives on the CPU)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    assert check_device("cuda", "ppo", None) == torch.device("cuda", 0)
    assert check_device("cuda:1", "candidate_actor_critic", None) == torch.device("cuda", 1)
    with pytest.raises(DeviceUnavailableError, match=r"torch sees 2 CUDA device\(s\) \(cuda:0 to cuda:1\)"):
        check_device("cuda:2", "ppo", None)
    with pytest.raises(ConfigError, match="under torchrun"):
        check_device("cuda", "nmdp_reinforce", None, world_size=2)
    with pytest.raises(ConfigError, match="runs on the CPU only"):
        check_device("cuda", "analytic", "the LDS gains ...")
