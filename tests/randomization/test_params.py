"""Engine-neutral parameters: validation, JSON round-trip, and each backend's mapping read back
from the engine itself."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

import robots
from pipeline.sim import BACKENDS, UnsupportedParamError, make_simulator
from randomization import ParamBatch, ParamError, PhysicsParams

PANDA = robots.load("panda")
PERTURB = PhysicsParams(
    link_mass_scale={"panda_link3": 1.3},
    link_inertia_scale={"panda_link3": 0.5},
    link_com_offset_m={"panda_link3": (0.01, 0.02, -0.03)},
    joint_damping_delta={"panda_joint2": 0.4},
    joint_friction_delta={"panda_joint2": 0.3},
    joint_armature_delta={"panda_joint2": 0.05},
    pd_gain_scale={"panda_joint2": 1.5},
    torque_limit_scale={"panda_joint2": 0.5},
)


def test_json_round_trip():
    assert PhysicsParams.from_json(PERTURB.to_json()) == PERTURB


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"link_mass_scale": {"panda_link3": -1.0}}, "link_mass_scale: scales must be positive"),
        ({"link_mass_scale": {"nope": 1.0}}, "link_mass_scale.nope: robot 'panda' has no such link"),
        ({"joint_damping_delta": {"panda_joint1": -1.0}}, "nominal \\+ delta must be non-negative"),
        (
            {"torque_limit_scale": {"panda_joint1": float("inf")}},
            "torque_limit_scale.panda_joint1: expected a finite number",
        ),
        ({"link_com_offset_m": {"panda_link3": [0, 0]}}, "expected \\[x, y, z\\]"),
        ({"mass_scale": {}}, "unknown physics parameter"),
    ],
)
def test_bad_params_name_the_key(data, message):
    with pytest.raises(ParamError, match=message):
        ParamBatch.from_params(PANDA, PhysicsParams.from_dict(data))


def test_pybullet_refuses_what_it_cannot_express_by_name():
    sim = make_simulator("pybullet", PANDA, 1)
    with pytest.raises(UnsupportedParamError, match="link_com_offset_m, joint_armature_delta"):
        sim.set_params(ParamBatch.from_params(PANDA, PERTURB))


def _apply(backend, params, times=1):
    sim = make_simulator(backend, PANDA, 2)
    batch = ParamBatch.from_params(PANDA, [PhysicsParams(), params])
    for _ in range(times):
        sim.set_params(batch)
    return sim


def test_mujoco_mapping_reads_back_and_never_compounds():
    sim = _apply("mujoco", PERTURB, times=3)
    nominal, perturbed = sim.engine_model(0), sim.engine_model(1)
    body = nominal.body("panda_link3").id
    dof = nominal.joint("panda_joint2").dofadr[0]
    act = nominal.actuator("panda_joint2").id
    assert perturbed.body_mass[body] == pytest.approx(1.3 * nominal.body_mass[body])
    np.testing.assert_allclose(perturbed.body_inertia[body], nominal.body_inertia[body] * 1.3 * 0.5)
    np.testing.assert_allclose(perturbed.body_ipos[body], nominal.body_ipos[body] + [0.01, 0.02, -0.03])
    assert perturbed.dof_damping[dof] == pytest.approx(nominal.dof_damping[dof] + 0.4)
    assert perturbed.dof_frictionloss[dof] == pytest.approx(0.3)
    assert perturbed.dof_armature[dof] == pytest.approx(0.05)
    assert perturbed.actuator_gainprm[act, 0] == pytest.approx(1.5 * nominal.actuator_gainprm[act, 0])
    assert perturbed.actuator_biasprm[act, 2] == pytest.approx(1.5 * nominal.actuator_biasprm[act, 2])
    np.testing.assert_allclose(perturbed.actuator_forcerange[act], 0.5 * nominal.actuator_forcerange[act])
    # set_const followed: the subtree mass includes the heavier link.
    assert perturbed.body_subtreemass[0] == pytest.approx(nominal.body_subtreemass[0] + 0.3 * nominal.body_mass[body])


def test_pinocchio_mapping_reads_back_and_never_compounds():
    sim = _apply("pinocchio", PERTURB, times=3)
    nominal, perturbed = sim.engine_model(0), sim.engine_model(1)
    jid = nominal.getJointId("panda_joint3")  # panda_link3 rides on joint 3
    m0, m1 = nominal.inertias[jid], perturbed.inertias[jid]
    assert m1.mass == pytest.approx(1.3 * m0.mass)
    np.testing.assert_allclose(m1.lever, m0.lever + [0.01, 0.02, -0.03])
    np.testing.assert_allclose(m1.inertia, m0.inertia * 1.3 * 0.5, atol=1e-12)
    v = nominal.idx_vs[nominal.getJointId("panda_joint2")]
    assert perturbed.armature[v] == pytest.approx(0.05)
    assert sim.params.joint_damping(PANDA)[1, 1] == pytest.approx(0.4)


def test_pinocchio_recomposes_merged_links_exactly():
    """Pinocchio merges fixed children into their joint's body; recomposing from the URDF's
    per-link inertials must give back exactly Pinocchio's own nominal inertias."""
    robot = robots.load("cartpole")  # the pole carries a fixed, massless tip
    sim = make_simulator("pinocchio", robot, 1)
    for jid in range(1, sim.model.njoints):
        np.testing.assert_allclose(
            sim.engine_model(0).inertias[jid].matrix(), sim.model.inertias[jid].matrix(), atol=1e-15
        )


def test_pybullet_mapping_reads_back_and_never_compounds():
    supported = PhysicsParams(
        link_mass_scale=PERTURB.link_mass_scale,
        link_inertia_scale=PERTURB.link_inertia_scale,
        joint_damping_delta=PERTURB.joint_damping_delta,
        joint_friction_delta=PERTURB.joint_friction_delta,
    )
    sim = _apply("pybullet", supported, times=3)
    nominal, perturbed = sim.engine_dynamics(0, "panda_link3"), sim.engine_dynamics(1, "panda_link3")
    assert perturbed[0] == pytest.approx(1.3 * nominal[0])
    np.testing.assert_allclose(perturbed[2], np.array(nominal[2]) * 1.3 * 0.5)
    np.testing.assert_allclose(perturbed[3], nominal[3])  # inertial frame untouched


@pytest.mark.parametrize("backend", BACKENDS)
def test_heavier_link_changes_the_dynamics_the_same_way(backend):
    """Mass x1.3 on the forearm raises the gravity load on the shoulder joints, in every backend."""
    from pipeline.sim import JointState

    state = JointState(np.array([PANDA.default_pose] * 2), np.zeros((2, 7)))
    sim = make_simulator(backend, PANDA, 2)
    sim.set_params(
        ParamBatch.from_params(PANDA, [PhysicsParams(), PhysicsParams(link_mass_scale={"panda_link4": 1.3})])
    )
    acc = sim.forward_dynamics(state, np.zeros((2, 7)))
    assert not np.allclose(acc[0], acc[1])
    ref = make_simulator("mujoco", PANDA, 2)
    ref.set_params(
        ParamBatch.from_params(PANDA, [PhysicsParams(), PhysicsParams(link_mass_scale={"panda_link4": 1.3})])
    )
    np.testing.assert_allclose(acc, ref.forward_dynamics(state, np.zeros((2, 7))), rtol=1e-6, atol=1e-6)


def test_mujoco_uses_euler_with_implicit_damping_and_no_contacts():
    model = make_simulator("mujoco", PANDA, 1).model
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert not model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert model.nu == 7 and not model.jnt_actfrclimited.any()
