"""What joint logs can tell about a fixed-base robot's inertial parameters, and a score of a fit's
inertial parameters that means something for a serial arm.

Rigid-body joint torques are linear in each joint body's ten standard inertial parameters (mass,
first moment m c, rotational inertia about the joint frame; Pinocchio's ``toDynamicParameters``)
and in the joints' armature: tau = Y(q, qd, qdd) theta (``pin.computeJointTorqueRegressor``, plus
diag(qdd) for armature). Only theta's projection on the row space of Y stacked over the logged
states -- the base parameters of Gautier and Khalil -- changes any torque, so only it can be
identified; the rest moves nothing a log can see. For a serial chain of revolute joints no single
link mass lies in that space (the Panda's torque logs of ``record``: 48 combinations of its 70
standard parameters and 7 armatures; the share of link 1's and link 2's mass in the identifiable
space is 0 -- link 1 turns about a vertical axis through its own frame and link 2's frame sits on
that axis -- and of links 3-7 0.20-0.32): a link's mass only acts together with its neighbours' first
moments and inertias. A mass comes out of a fit only through the fit's parameterisation (a mass scale
that also scales the link's inertia, one more inertia scale and a COM offset per link): that ties
the ten parameters of a link together, and where the truth has the same shape (the profiles scale
every link uniformly) the masses are recovered on logs the model class holds exactly (the Panda,
MuJoCo-recorded, inertial terms only, no noise: links 3-7 within 0.1 %, links 1-2 within 5 % at the
prior's pull). Along those ties the dependence is weak, so what the model cannot express moves the
masses far while the torques stay right: the Panda in the moderate proxy, masses 0.80-2.0 x nominal
for the true 1.1, torques within 0.26 %; in a proxy world of the profile's physics terms alone,
torques within 0.06 %, masses still 0.89-2.0 (README, calibrate).

The score that the logs do support: the inertial model's joint torques against the truth's over
the logged motion, ``|Y (theta_model - theta_true)| / |Y theta_true|`` per joint and overall -- the
identifiable part of the parameter error, in the units that act on the robot, whatever the
parameterisation. The truth's inertials include the reality profile's payload (a point mass on its
link, which a fit can only take into that link's inertials).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from pipeline.calibration.logs import Run
from pipeline.sim.reference import PinocchioModel
from randomization import ParamBatch
from randomization.profiles import ProxyTerms

MAX_SAMPLES = 2000
"""Logged rows used (evenly spaced over all runs). The row space settles long before: on the Panda's
torque logs 100, 200, 500 and 2000 rows give the same 48 combinations and mass shares."""
RANK_TOLERANCE = 1e-9
"""A singular value of the column-scaled regressor below this fraction of the largest is a
direction no torque depends on."""


def samples(runs: list[Run], max_samples: int = MAX_SAMPLES) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(q, qd, qdd), (S, J) each, from the measured logs: qdd by central differences of the measured
    velocities (noisy, but the same states serve every model compared)."""
    qs, qds, qdds = [], [], []
    for run in runs:
        if run.rows < 3:
            continue
        qdd = np.gradient(run.qd, run.time_s, axis=0)
        qs.append(run.q[1:-1])
        qds.append(run.qd[1:-1])
        qdds.append(qdd[1:-1])
    q, qd, qdd = (np.concatenate(x) for x in (qs, qds, qdds))
    keep = np.unique(np.linspace(0, len(q) - 1, min(max_samples, len(q))).round().astype(int))
    return q[keep], qd[keep], qdd[keep]


class InertialRegressor:
    """The stacked regressor of ``robot``'s joint torques over the states (q, qd, qdd): columns the
    ten standard parameters of each Pinocchio joint body (joint order), then each joint's armature."""

    def __init__(self, robot, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray):
        if robot.floating_base:
            raise ValueError(f"{robot.name}: the inertial regressor is for fixed-base robots")
        self.robot = robot
        self.layout = PinocchioModel(robot)
        model, lay = self.layout.model, self.layout
        data = model.createData()
        nv, bodies = model.nv, model.njoints - 1
        blocks = []
        for qi, vi, ai in zip(q, qd, qdd, strict=True):
            pq, pv, pa = lay.to_pin_q(qi), lay.to_pin_v(vi), lay.to_pin_v(ai)
            rows = np.zeros((nv, 10 * bodies + nv))
            rows[:, : 10 * bodies] = pin.computeJointTorqueRegressor(model, data, pq, pv, pa)
            rows[:, 10 * bodies :] = np.diag(pa)
            blocks.append(rows[lay.v_idx])  # canonical joint order
        self.matrix = np.stack(blocks)
        """(S, J, P): per sample, per joint, per parameter."""
        self.bodies = bodies

    def theta(self, model: pin.Model) -> np.ndarray:
        """(P,) a Pinocchio model's standard parameters and armature, in the regressor's columns."""
        inertial = [model.inertias[j].toDynamicParameters() for j in range(1, model.njoints)]
        return np.concatenate([*inertial, model.armature])

    def torques(self, theta: np.ndarray) -> np.ndarray:
        """(S, J) rigid-body joint torques at the samples."""
        return self.matrix @ theta

    def identifiable_space(self) -> np.ndarray:
        """(R, P) orthonormal rows spanning the parameters' identifiable space (columns scaled to
        unit norm first, so that kg and kg m^2 weigh alike in the rank decision)."""
        flat = self.matrix.reshape(-1, self.matrix.shape[2])
        norms = np.linalg.norm(flat, axis=0)
        # A column no torque depends on is zero up to round-off (the Panda's link 1 mass: ~1e-16);
        # scaled to unit norm that round-off would count as a direction of its own.
        used = norms > RANK_TOLERANCE * norms.max()
        _, s, vt = np.linalg.svd(flat[:, used] / norms[used], full_matrices=False)
        rank = int(np.sum(s > s[0] * RANK_TOLERANCE))
        # Back to unscaled columns: flat = scaled x diag(norms), so its row space is spanned by the
        # rows of vt x diag(norms) on the used columns.
        basis = np.zeros((rank, flat.shape[1]))
        basis[:, used] = vt[:rank] * norms[used]
        q, _ = np.linalg.qr(basis.T)
        return q.T

    def mass_shares(self, space: np.ndarray | None = None) -> dict[str, float]:
        """Per joint body (its joint's name): the share of its mass's unit vector in the identifiable
        space (1: the logs fix that mass alone; 0: no torque depends on it alone). ``space``: that
        space if the caller has it already (``identifiable_space``, an SVD of the whole regressor)."""
        space = self.identifiable_space() if space is None else space
        out = {}
        for j in range(self.bodies):
            name = self.layout.model.names[j + 1]
            unit = np.zeros(space.shape[1])
            unit[10 * j] = 1.0
            out[name] = float(np.linalg.norm(space @ unit))
        return out


def model_at(
    robot, params: ParamBatch, proxy: ProxyTerms | None = None, layout: PinocchioModel | None = None
) -> pin.Model:
    """The Pinocchio model at ``params`` (row 0), with the payload of ``proxy`` (a reality profile's
    proxy terms) composed into its link as the reality proxy composes it: a point mass of
    payload_mass_fraction x the link's mass at ``payload_position_m``. ``layout``: ``robot``'s
    PinocchioModel if the caller has one (a regressor's), so the URDF is not read again."""
    layout = PinocchioModel(robot) if layout is None else layout
    mass, com, inertia = (
        np.array(params.link_mass_kg(robot)[0]),
        np.array(params.link_com_m(robot)[0]),
        np.array(params.link_inertia_kgm2(robot)[0]),
    )
    if proxy is not None and proxy.payload_mass_fraction > 0:
        i = robot.link_names.index(proxy.payload_link_name(robot))
        point = pin.Inertia(proxy.payload_mass_fraction * mass[i], proxy.payload_position_m(com[i]), np.zeros((3, 3)))
        total = pin.Inertia(mass[i], com[i], inertia[i]) + point
        mass[i], com[i], inertia[i] = total.mass, total.lever, total.inertia
    return layout.compose(mass, com, inertia, params.joint_armature(robot)[0])


def torque_error(regressor: InertialRegressor, model: pin.Model, truth: pin.Model) -> dict:
    """RMS joint-torque error of ``model``'s inertials against ``truth``'s over the regressor's
    samples, relative to the truth's RMS torque: overall and per joint."""
    true = regressor.torques(regressor.theta(truth))
    err = regressor.torques(regressor.theta(model)) - true
    rms_true = np.sqrt(np.mean(true**2, axis=0))
    per_joint = np.sqrt(np.mean(err**2, axis=0)) / np.maximum(rms_true, 1e-12)
    return {
        "overall": float(np.sqrt(np.mean(err**2)) / max(np.sqrt(np.mean(true**2)), 1e-12)),
        "per_joint": {j: float(e) for j, e in zip(regressor.robot.joint_names, per_joint, strict=True)},
    }
