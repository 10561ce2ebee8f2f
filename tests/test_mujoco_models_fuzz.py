"""Models and inputs the shipped examples never use: each either works exactly (noise recovered
from the states to round-off) or is refused in one line naming the feature."""

import pytest
import torch

from nmdp_torch.errors import UserError
from nmdp_torch.problems.mujoco_nmdp import MuJoCoNMDP, load_mjcf

torch.set_num_threads(1)
D = torch.float64

ARM = """
<mujoco><option timestep="0.01" {option}/>
<worldbody><body name="l1" pos="0 0 1" {body}><joint name="j1" type="hinge" axis="0 1 0" {joint}/>
<geom type="capsule" fromto="0 0 0 0 0 -.5" size=".05" contype="0" conaffinity="0"/>
<body name="l2" pos="0 0 -.5" {body}><joint name="j2" type="hinge" axis="0 1 0" {joint}/>
<geom type="capsule" fromto="0 0 0 0 0 -.5" size=".05" contype="0" conaffinity="0"/></body></body></worldbody>
<actuator>{actuators}</actuator></mujoco>"""
MOTORS = '<motor joint="j1" ctrlrange="-5 5"/><motor joint="j2" ctrlrange="-5 5"/>'


def arm(tmp_path, name="arm", option="", body="", joint="", actuators=MOTORS, horizon=20, sigma=0.5):
    path = tmp_path / f"{name}.xml"
    path.write_text(ARM.format(option=option, body=body, joint=joint, actuators=actuators))
    cost = lambda q, v, u: (q ** 2).sum(-1) + 0.01 * (u ** 2).sum(-1)
    return MuJoCoNMDP(load_mjcf(str(path)), cost, horizon=horizon, sigma=sigma)


def recovery_error(p, k=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    noise = p.sample_noise(g, k)
    traj = p.rollout(lambda s, t: p.squash(2 * torch.sin(s[:, :p.m])), noise)
    return float((p.recover_noise(traj) - noise).abs().max())


@pytest.mark.parametrize("option", ["", 'integrator="RK4"', 'integrator="implicitfast"'])
@pytest.mark.parametrize("limited", [False, True])
def test_gravity_compensation_carried_by_the_actuators_is_not_counted_as_input(tmp_path, option, limited):
    # actuatorgravcomp: MuJoCo adds the compensation to qfrc_actuator, so inverse dynamics saw it as
    # B u and the "exact" recovery was off by the compensation (2.2 in ε, silently)
    joint = 'actuatorgravcomp="true"' + (' range="-1 1"' if limited else "")
    p = arm(tmp_path, option=option, body='gravcomp="1"', joint=joint)
    assert recovery_error(p) < 1e-9


SLEEPY = """
<mujoco><option timestep="0.01"><flag sleep="enable"/></option><worldbody><geom type="plane" size="5 5 .1"/>
<body pos="0 0 .1"><joint name="x" type="slide" axis="1 0 0"/><geom type="sphere" size=".1" mass="1"/></body>
<body name="resting" pos="1 0 .1"><joint name="y" type="slide" axis="1 0 0"/><geom type="sphere" size=".1" mass="1"/></body>
</worldbody><actuator><motor joint="x" ctrlrange="-1 1"/></actuator></mujoco>"""


def test_a_model_whose_bodies_may_fall_asleep_is_refused_in_one_line(tmp_path):
    # MuJoCo's sleeping freezes a body at rest (measured: the unactuated ball sleeps after ~300 steps)
    # and keeps that outside qpos/qvel; an actuated body whose sleep is allowed ignores its input
    path = tmp_path / "sleepy.xml"
    path.write_text(SLEEPY)
    with pytest.raises(UserError, match=r"sleeping is enabled .* body resting may fall asleep") as e:
        MuJoCoNMDP(load_mjcf(str(path)), lambda q, v, u: (q ** 2).sum(-1), horizon=5)
    assert "\n" not in str(e.value)
    # where no tree may sleep (an actuated one, MuJoCo's default policy) the flag is harmless
    path.write_text(SLEEPY.replace('<body name="resting"', '<body name="resting" sleep="never"'))
    p = MuJoCoNMDP(load_mjcf(str(path)), lambda q, v, u: (q ** 2).sum(-1), horizon=20)
    assert recovery_error(p) < 1e-9


def test_u_max_bounds_the_linear_command_of_a_user_model(tmp_path):
    # problem.u_max was read only by the tanh actuator: with the linear one it was ignored, so a
    # model without ctrlrange stayed unbounded (and PPO's error, which suggests problem.u_max, stuck)
    from omegaconf import OmegaConf

    from nmdp_torch.config.problems import MuJoCoProblemConfig
    from nmdp_torch.problems.mujoco_nmdp import build_mujoco_problem
    path = tmp_path / "free.xml"
    path.write_text(ARM.format(option="", body="", joint="", actuators='<motor joint="j1"/><motor joint="j2"/>'))
    costs = tmp_path / "costs.py"
    costs.write_text("def c(qpos, qvel, ctrl):\n    return (ctrl ** 2).sum(-1)\n")
    cfg = OmegaConf.merge(OmegaConf.structured(MuJoCoProblemConfig),
                          {"model": str(path), "cost": f"{costs}:c", "horizon": 5})
    assert torch.isinf(build_mujoco_problem(cfg).ctrl_high).all()
    p = build_mujoco_problem(OmegaConf.merge(cfg, {"u_max": [2.0, 0.5]}))
    assert p.ctrl_high.tolist() == [2.0, 0.5] and p.ctrl_low.tolist() == [-2.0, -0.5] and p.u_max is None
    assert p.squash(torch.tensor([[100.0, -100.0]], dtype=D)).tolist() == [[2.0, -0.5]]
    t = build_mujoco_problem(OmegaConf.merge(cfg, {"u_max": 3.0, "actuator": "tanh"}))
    assert t.u_max.tolist() == [3.0, 3.0] and torch.isinf(t.ctrl_high).all()    # tanh: the saturation


@pytest.mark.parametrize("transmission", ["joint", "jointinparent"])
def test_a_hinge_under_a_position_servo_is_not_wrapped_whatever_its_transmission(tmp_path, transmission):
    # a servo's force kp (ctrl − q) is not 2π-periodic in q; with jointinparent (for a hinge the
    # same transmission as joint) the hinge was taken for periodic, so the LMDP wrapped it into
    # [−π, π) and the next step saw a force 2π·kp off: a silently wrong transition
    from nmdp_torch.problems.mujoco_lmdp import MuJoCoLMDP
    path = tmp_path / "servo.xml"
    path.write_text(ARM.format(option="", body="", joint="", actuators=f'<position {transmission}="j1" kp="20"/>'
                                                                     '<motor joint="j2"/>'))
    lmdp = MuJoCoLMDP(load_mjcf(str(path)), lambda q, v: (q ** 2).sum(-1), sigma0=0.5)
    assert lmdp.hinge.tolist() == [False, True, False, False]      # (j1, j2, their velocities)
    x = torch.tensor([[3.0, 0.2, 0.0, 0.0]], dtype=D)
    shifted = x + torch.tensor([[2 * torch.pi, 2 * torch.pi, 0, 0]], dtype=D)
    a, b = lmdp._raw_step(x, torch.zeros(1, 2, dtype=D)), lmdp._raw_step(shifted, torch.zeros(1, 2, dtype=D))
    assert (a[0, 2] - b[0, 2]).abs() > 1.0 and (a[0, 3] - b[0, 3]).abs() > 1e-3   # j1 is not periodic ...
    assert torch.allclose(lmdp.wrap(lmdp.step(x, torch.zeros(1, 2, dtype=D))), lmdp.step(x, torch.zeros(1, 2, dtype=D)))


@pytest.mark.parametrize("option, actuators, why", [
    ('actuatorgroupdisable="1"', '<motor joint="j1" group="1"/><motor joint="j2"/>',
     "its group 1 is disabled by the option actuatorgroupdisable"),
    ("><flag actuation=\"disable\"/></option><option", MOTORS, 'the model disables actuation'),
    ("", '<damper joint="j1" kv="1" ctrlrange="0 1"/><motor joint="j2"/>', "its gain is zero at rest"),
    ("", '<motor joint="j1" gear="0"/><motor joint="j2"/>', "zero gear or moment arm"),
])
def test_an_actuator_without_force_says_why(tmp_path, option, actuators, why):
    # all four said "zero gear or moment arm", which a disabled group or flag, or a damper, is not
    with pytest.raises(UserError, match=r"actuator #0 exerts no force at qpos0 \(" + why) as e:
        arm(tmp_path, option=option, actuators=actuators)
    assert "\n" not in str(e.value)


def test_a_model_path_that_is_a_folder_says_so(tmp_path):
    (tmp_path / "robot.xml").mkdir()        # it said "no MJCF file", which reads as a wrong path
    for where in (tmp_path, tmp_path / "robot.xml"):
        with pytest.raises(UserError, match=r"problem.model: '.*' is a folder, not an MJCF file"):
            load_mjcf(str(where))


def test_a_compiler_warning_is_one_line_and_leaves_no_log_file(tmp_path, capfd, monkeypatch):
    # dm_control's cheetah uses the deprecated settotalmass: MuJoCo printed "WARNING: ..." and a blank
    # line on stdout and appended it to MUJOCO_LOG.TXT in the working directory
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "heavy.xml"
    path.write_text(ARM.format(option="", body="", joint="", actuators=MOTORS).replace(
        "<mujoco>", '<mujoco><compiler settotalmass="3"/>'))
    model = load_mjcf(str(path))
    assert abs(model.body_subtreemass[0] - 3) < 1e-12
    out, err = capfd.readouterr()
    assert "WARNING" not in out and not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert [ln for ln in err.splitlines() if "settotalmass" in ln][0].startswith("MuJoCo warning: compiler attribute")


def test_an_actuator_with_a_delay_is_refused_by_name(tmp_path):
    # MuJoCo 3.4+'s actuator delay applies an earlier input from a history buffer; it was refused by
    # accident, as "exerts no force at qpos0 (zero gear ...)", since B is read off one forward pass
    with pytest.raises(UserError, match=r"actuator #0 delays its input by 0.02 s: .* history buffer") as e:
        arm(tmp_path, actuators='<motor joint="j1" delay="0.02" nsample="3"/><motor joint="j2"/>')
    assert "\n" not in str(e.value)
    # a history buffer without delay applies the current input
    assert recovery_error(arm(tmp_path, actuators='<motor joint="j1" nsample="3"/><motor joint="j2"/>')) < 1e-12


def test_a_dc_motor_without_inductance_has_no_activation_and_is_recovered_exactly(tmp_path):
    # its dynamics type is dcmotor but it keeps no state (na = 0): it was refused as having
    # "activation dynamics (a state the trajectory does not show)"; its back-EMF makes the force
    # velocity-dependent, which the verified recovery inverts
    from nmdp_torch.problems.mujoco_lmdp import MuJoCoLMDP
    dc = '<dcmotor joint="j1" motorconst="1" resistance="2"/><motor joint="j2"/>'
    p = arm(tmp_path, actuators=dc)
    assert p.model.na == 0 and not p.exact_inverse
    assert recovery_error(p) < 1e-9
    lmdp = MuJoCoLMDP(p.model, lambda q, v: (q ** 2).sum(-1), sigma0=0.5)
    assert lmdp.candidate_step.reason is not None                  # not affine in the input: full steps
    with pytest.raises(UserError, match="actuator #0 has activation dynamics"):     # with inductance it has
        arm(tmp_path, actuators=dc.replace('resistance="2"', 'resistance="2" inductance="0.01"'))


SLIDES = """<mujoco><option timestep="0.02" gravity="0 0 0"/><worldbody><body>
<joint name="x" type="slide" axis="1 0 0"/><joint name="y" type="slide" axis="0 1 0"/>
<joint name="z" type="slide" axis="0 0 1"/><geom type="sphere" size=".1" mass="1"/></body></worldbody>
<actuator><motor joint="x"/><motor joint="y"/><motor joint="z"/></actuator></mujoco>"""


@pytest.mark.parametrize("override, line", [
    ("algo.eval_scheme=cells", "error: algo.eval_scheme=cells is for at most 2 actuators (this model has 3): use random"),
    ("algo.eval_kl_nodes=10", "error: algo.eval_kl_nodes=10: the gauss_hermite scheme is a tensor product over "
                              "the 3 actuators, so M must be k^3 (e.g. 8 or 27)"),
])
def test_final_evaluation_settings_that_cannot_run_are_refused_before_training(tmp_path, override, line):
    # they passed until the final evaluation, after the whole training run
    from conftest import run_cli
    (tmp_path / "slides.xml").write_text(SLIDES)
    (tmp_path / "q.py").write_text("def q(qpos, qvel):\n    return (qpos ** 2).sum(-1)\n")
    r = run_cli("train.py", "problem=mujoco_lmdp", "problem.model=slides.xml", "problem.q=q.py:q", override,
                "algo.iterations=1", "algo.num_trajectories=2", "algo.horizon=3", "hydra.run.dir=run", cwd=str(tmp_path))
    assert r.returncode == 2 and r.stderr.strip() == line, r.stderr
    assert not (tmp_path / "run").exists()


def test_an_lmdp_start_beyond_pi_is_wrapped_like_every_later_state(tmp_path):
    # the start state was kept as given (3.5) while every successor is wrapped into [−π, π): a
    # terminal predicate or q saw the same physical angle two ways
    from nmdp_torch.problems.mujoco_lmdp import MuJoCoLMDP
    path = tmp_path / "arm.xml"
    path.write_text(ARM.format(option="", body="", joint="", actuators=MOTORS))
    lmdp = MuJoCoLMDP(load_mjcf(str(path)), lambda q, v: (q ** 2).sum(-1), sigma0=0.5, init_qpos=[3.5, -7.0])
    expect = torch.tensor([3.5 - 2 * torch.pi, -7.0 + 2 * torch.pi, 0.0, 0.0], dtype=D)
    assert torch.allclose(lmdp.start, expect, atol=1e-15, rtol=0)
    assert torch.allclose(lmdp.initial_states(2), expect.expand(2, 4))


def test_an_rk4_contact_transition_the_search_misses_is_not_called_non_invertible(tmp_path):
    # an RK4 arm pressed into a floor: every transition is replayed exactly by its own input, yet
    # the search finds no input for a few; the error said "the step is not invertible there"
    from nmdp_torch.errors import SimulationError
    floor = '<geom type="plane" size="5 5 .1" pos="0 0 .2"/></worldbody>'
    path = tmp_path / "floor.xml"
    path.write_text(ARM.format(option='integrator="RK4"', body="", joint="", actuators=MOTORS)
                    .replace('contype="0" conaffinity="0"', "").replace("</worldbody>", floor))
    p = MuJoCoNMDP(load_mjcf(str(path)), lambda q, v, u: (q ** 2).sum(-1), horizon=20, sigma=0.5)
    noise = p.sample_noise(torch.Generator().manual_seed(0), 8)
    traj = p.rollout(lambda s, t: torch.zeros(s.shape[0], 2, dtype=D), noise)
    q1, v1 = p.step(traj.qpos[:, :-1].reshape(-1, 2), traj.qvel[:, :-1].reshape(-1, 2), traj.applied.reshape(-1, 2))
    assert torch.equal(torch.cat([q1, v1], -1), traj.state[:, 1:].reshape(-1, 4))     # invertible at u
    with pytest.raises(SimulationError, match=r"reproduced by no input found .*; the search missed them, or the "
                                              r"step is not invertible .*RK4 with contacts") as e:
        p.recover(traj)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("flag", ["", '<flag autoreset="disable"/>'])
def test_a_diverging_step_says_what_mujoco_did_with_autoreset_on_or_off(tmp_path, flag):
    # with autoreset disabled MuJoCo resets nothing: the message said "it reset a state to qpos0"
    from nmdp_torch.problems.mujoco_nmdp import SimulationError
    path = tmp_path / "fast.xml"
    path.write_text(ARM.format(option="", body="", joint="", actuators=MOTORS)
                    .replace('<option timestep="0.01" />', f'<option timestep="0.5">{flag}</option>'))
    p = MuJoCoNMDP(load_mjcf(str(path)), lambda q, v, u: (q ** 2).sum(-1), horizon=5)
    with pytest.raises(SimulationError) as e:
        p.step(torch.zeros(4, 2, dtype=D), torch.full((4, 2), 1e11, dtype=D), torch.zeros(4, 2, dtype=D))
    text = str(e.value)
    assert "\n" not in text and "diverged" in text
    assert ("reset a state to qpos0" in text) == (flag == "")
