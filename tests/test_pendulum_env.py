"""The torchrl EnvBase path: specs, and the same trajectories as the batched rollout engine."""

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

from nmdp_torch.policies.rbf import EnvCommand, RBFPolicy
from nmdp_torch.problems.pendulum import PendulumProblem
from nmdp_torch.problems.pendulum_env import PendulumEnv

torch.set_num_threads(1)


def test_check_env_specs_passes():
    check_env_specs(PendulumEnv(num_envs=5, seed=0))
    check_env_specs(PendulumEnv(num_envs=1, seed=0))


def test_env_and_batched_engine_give_the_same_trajectories():
    problem = PendulumProblem()
    policy = RBFPolicy(5.0, 100, time_varying=True)
    with torch.no_grad():
        policy.theta.copy_(torch.randn(policy.num_params, generator=torch.Generator().manual_seed(1),
                                       dtype=torch.float64) * 4)
    K, seed = 6, 123
    traj = problem.rollout(policy.command_fn(), problem.sample_noise(torch.Generator().manual_seed(seed), K))
    env = PendulumEnv(problem, num_envs=K)
    env.set_seed(seed)
    actor = TensorDictModule(EnvCommand(policy), in_keys=["state", "time"], out_keys=["action"])
    with torch.no_grad():
        td = env.rollout(problem.horizon, actor, break_when_any_done=False)
    states = torch.cat([td["state"][:, :1], td["next", "state"]], 1)       # (K, T+1, 2)
    assert torch.equal(states[..., 0], traj.alpha) and torch.equal(states[..., 1], traj.omega)
    assert torch.equal(td["action"].squeeze(-1), traj.command)
    step_costs = problem.trajectory_step_costs(traj)
    assert torch.allclose(-td["next", "reward"].squeeze(-1), step_costs, atol=1e-12, rtol=0)
    assert td["next", "terminated"][:, -1].all() and not td["next", "done"][:, :-1].any()
    assert not td["next", "truncated"].any()


def test_partial_reset_and_action_clipping():
    env = PendulumEnv(num_envs=3, seed=0)
    td = env.reset()
    td["action"] = torch.tensor([[100.0], [-100.0], [0.0]], dtype=torch.float64)
    out = env.step(td)["next"]
    # a clipped command of ±u_max: same speed magnitude up to the noise
    noise = env._noise[:, 0]
    assert torch.allclose(out["state"][:, 1], 0.05 * (torch.tensor([5.0, -5.0, 0.0], dtype=torch.float64) + noise))
    before = env._omega.clone()
    env.reset(TensorDict({"_reset": torch.tensor([[True], [False], [False]])}, batch_size=[3]))
    assert env._t.tolist() == [0, 1, 1]                   # only the masked pendulum restarts
    assert env._omega[0] == 0 and torch.equal(env._omega[1:], before[1:])


def test_throughput_benchmark_quick_smoke(tmp_path):
    import json
    import os
    import subprocess
    import sys
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = tmp_path / "throughput.json"
    r = subprocess.run([sys.executable, "benchmarks/throughput.py", "--quick", "--out", str(out)], cwd=root,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    row = json.loads(out.read_text())["rows"][0]
    assert row["k"] == 100 and row["engine_steps_per_s"] > 0 and 0 < row["engine_ratio"]
    assert (tmp_path / "throughput.png").exists()
