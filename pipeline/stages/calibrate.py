"""Calibrate stage: fit engine-neutral physical parameters to joint logs, MuJoCo as the model.

``calibrate(robot, logs_dir, out_dir, ...)`` reads a log folder (``pipeline.calibration.logs``: the
sidecar, train/ and heldout/ runs), fits the parameter groups asked for (``fit.GROUPS``) by
multiple shooting, every window's start solved beside them (``pipeline.calibration.fit``: the
model; ``free_starts``: the starts; ``optimise``: the least squares and intervals), and writes,
through a temporary folder:

- ``params.json``: the fitted parameters in the PhysicsParams JSON form (relative to the robot's
  nominal, links and joints by name), usable as a new nominal;
- ``summary.json``: per parameter the value, its 95 % interval, its bounds and whether the logs
  identify it; the chosen command delay (control steps) and motor lag (torque robots); residuals
  (cost at nominal and at the fit, the windows' start rows included); held-out RMSE per joint of windows of ``heldout_horizon_s``
  predicted from the measured state (a local cubic at its start), before (the nominal model) and after; and, for logs
  ``record`` wrote (their sidecar names the profile), each parameter's error against the profile's
  truth and whether its interval covers it; and for fixed-base robots ``inertial``
  (``pipeline.calibration.identifiability``): how many combinations of the inertial parameters the
  logged motion identifies, each joint body's mass share in them, and, for recorded logs, the RMS
  joint-torque error of the nominal and of the calibrated inertials against the truth's (payload
  included) over the logged motion -- the identifiable part of the parameter error, which a serial
  arm's per-link masses are not;
- ``heldout_predictions.parquet`` (with held-out runs): those held-out windows row by row, measured,
  predicted by the nominal model and by the calibrated one (``_predictions``), for the report's overlays;
- ``manifest.json``.

What the fit cannot express it absorbs into what it can: see the README ("calibrate") for how the
proxy-only terms land in the parameters. Warnings (to stderr and summary.json's ``warnings``):
parameters the logs do not identify (near-singular directions), parameters at a bound, no held-out
runs, PD gains asked for from torque logs (which bypass the PD: the fit models the robot's
torque-driven twin, ``logs.driven_robot``, and fits its motor lag instead). Errors: a LogError naming the file and problem, or too few samples for the parameters.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from pipeline.artifacts import StageError, atomic_output, write_manifest
from pipeline.calibration import fit as F
from pipeline.calibration import identifiability, optimise
from pipeline.calibration.logs import LogError, driven_robot, read_logs
from randomization import ParamBatch
from randomization.profiles import RealityProfile

MIN_SAMPLES_PER_PARAMETER = 20
"""A fit needs at least this many residual samples (rows x channels in windows) per parameter."""
MIN_WINDOWS = 4
HELDOUT_PREDICTIONS = "heldout_predictions.parquet"
HORIZONS_S = (0.5, 1.0)
"""Default (fit window, held-out window) in seconds."""
OPEN_LOOP_HORIZONS_S = (0.2, 0.2)
"""The defaults for torque logs of a PD robot: replayed open loop, an arm's links above their joints
are inverted pendulums (e-folding ~0.2 s), so the truth's own predictions of the Panda's torque logs
err 0.12 / 0.29 / 3.5 x the channels' spread at 0.2 / 0.5 / 1 s, and 0.5 s windows bury the
parameters under that divergence (lag 13 ms for the true 10, friction 2 of 7 joints within 10 %)."""


def calibrate(
    robot,
    logs_dir: Path,
    out_dir: Path,
    groups=F.DEFAULT_GROUPS,
    horizon_s: float | None = None,
    heldout_horizon_s: float | None = None,
    max_delay: int = 3,
    max_iter: int = 20,
    threads: int = 0,
    progress: bool = True,
) -> dict:
    out_dir = Path(out_dir)
    if out_dir.exists():
        raise StageError(f"{out_dir} exists; calibrate writes a new folder")
    unknown = [g for g in groups if g not in F.GROUPS]
    if unknown:
        raise StageError(f"--fit: unknown group(s) {', '.join(unknown)} (known: {', '.join(F.GROUPS)})")
    logs = read_logs(logs_dir, robot)
    own = robot
    robot = driven_robot(robot, logs.sidecar["command"])  # torque logs of a PD robot: its PD bypassed
    fit_default, heldout_default = OPEN_LOOP_HORIZONS_S if robot is not own else HORIZONS_S
    horizon_s = fit_default if horizon_s is None else horizon_s
    heldout_horizon_s = heldout_default if heldout_horizon_s is None else heldout_horizon_s
    dt = float(logs.sidecar["dt_s"])
    rows = max(1, int(round(horizon_s / dt)))
    weights = F.channel_weights(logs.train)
    shooting = F.Shooting(robot, logs.train, rows, max_delay, weights, threads)
    params = F.parameters(robot, groups)
    _check_enough(shooting, params, Path(logs_dir))
    start = time.time()
    result = optimise.fit(shooting, robot, params, max_delay, max_iter, progress)
    fit_s = time.time() - start
    unc = optimise.uncertainty(result)
    warnings = _warnings(params, result, unc) + _bypassed(robot is not own and "pd_gain" in groups)
    summary = _summary(robot, logs, logs_dir, rows * dt, shooting, params, result, unc, fit_s, warnings)
    profile = _profile(logs.sidecar)
    truth = _truth(robot, profile)
    if truth is not None:
        _score(summary["parameters"], params, truth, robot)
    if not robot.floating_base:
        summary["inertial"] = _inertial(robot, logs, params, result, truth, profile)
    predictions = None
    if logs.heldout:
        summary["heldout"], predictions = _heldout(
            robot, logs.heldout, dt, heldout_horizon_s, max_delay, weights, threads, params, result, truth
        )
    else:
        warnings.append("no held-out runs (heldout/*.parquet): the fit is not validated")
    shooting.close()
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    with atomic_output(out_dir) as tmp:
        (tmp / "params.json").write_text(
            json.dumps(F.to_physics_params(params, result.x).to_dict(), indent=2, sort_keys=True)
        )
        (tmp / "summary.json").write_text(json.dumps(summary, indent=2))
        if predictions is not None:
            predictions.to_parquet(tmp / HELDOUT_PREDICTIONS, index=False)
        write_manifest(
            tmp, {}, {"robot": robot.name, "groups": list(groups), "horizon_s": horizon_s, "max_delay": max_delay}
        )
    return summary


def _summary(robot, logs, logs_dir, horizon_s, shooting, params, result, unc, fit_s, warnings) -> dict:
    summary = {
        "robot": robot.name,
        "logs": str(logs_dir),
        "train_runs": [r.name for r in logs.train],
        "heldout_runs": [r.name for r in logs.heldout],
        "command": logs.sidecar["command"],
        "horizon_s": horizon_s,
        "windows": shooting.windows,
        "delay_steps": result.delay,
        "delay_costs_at_nominal": {str(k): v for k, v in result.delay_costs.items()},
        "cost_nominal": result.delay_costs[0],
        "cost_fit": result.cost,
        "rms_residual_fit": float(np.sqrt(result.cost / result.residual.size)),
        "iterations": result.iterations,
        "fit_wall_s": fit_s,
        "parameters": _parameter_table(params, result, unc),
        "warnings": warnings,
    }
    return summary


def _bypassed(gains_asked: bool) -> list[str]:
    """The warning for PD gains asked of torque logs of a PD robot."""
    return ["pd_gain: torque logs bypass the robot's PD, so its gains are not fitted (nominal kept)"] * gains_asked


def _check_enough(shooting, params, folder: Path) -> None:
    needed = MIN_SAMPLES_PER_PARAMETER * len(params)
    if shooting.windows < MIN_WINDOWS or shooting.size < needed:
        raise LogError(
            f"{folder}: too few samples to fit {len(params)} parameters: {shooting.windows} windows, "
            f"{shooting.size} samples (need {MIN_WINDOWS} windows and {needed} samples; record longer runs)"
        )


def _parameter_table(params, result, unc) -> list[dict]:
    vals = F.values(params, result.x)
    rows = []
    for p, v, s in zip(params, vals, unc.sigma_x, strict=True):
        half = 1.96 * s * p.unit
        rows.append(
            {
                "key": p.key,
                "field": p.field,
                "name": p.name,
                "value": float(v),
                "ci_low": float(v - half) if np.isfinite(half) else None,
                "ci_high": float(v + half) if np.isfinite(half) else None,
                "bounds": [p.lower, p.upper],
                "identified": bool(np.isfinite(half)),
            }
        )
    return rows


def _warnings(params, result, unc) -> list[str]:
    out = []
    for group in unc.weak:
        names = ", ".join(params[i].key for i in group)
        out.append(
            f"unidentifiable: {names} (the logs determine at most a combination of them; the prior pulls each towards nominal)"
        )
    lo, hi = F.bounds_of(params)
    for p, x, a, b in zip(params, result.x, lo, hi, strict=True):
        if np.isclose(x, a) or np.isclose(x, b):
            out.append(f"at bound: {p.key} = {p.neutral + x * p.unit:.4g} (bounds {p.lower:.4g}..{p.upper:.4g})")
    return out


def _profile(sidecar: dict) -> RealityProfile | None:
    """The reality profile ``record`` drew the logs in (its sidecar says), or None for other logs."""
    profile = sidecar.get("source", {}).get("profile")
    return None if profile is None else RealityProfile.from_dict(profile, where="log.json: source.profile")


def _truth(robot, p: RealityProfile | None):
    """(ParamBatch of 1, latency steps, motor lag s) of the world record drew in (``_profile``), or
    None for other logs."""
    if p is None:
        return None
    return p.physics.compose(ParamBatch.nominal(robot, 1)), int(p.loop.latency_steps), p.proxy.motor_time_constant_s


def _score(table: list[dict], params, truth, robot) -> None:
    """Each parameter's truth, its error (relative to the true total: nominal + delta for damping and
    friction) and whether its interval covers the truth."""
    batch, _, lag = truth
    joints = {j.name: j for j in robot.joints}
    nominal = {"joint_damping_delta": "damping", "joint_friction_delta": "friction"}
    for row, p in zip(table, params, strict=True):
        true = lag if p.field == F.LAG else float(getattr(batch, p.field)[(0, *p.column)])
        base = getattr(joints[p.name], nominal[p.field]) if p.field in nominal else 0.0
        total_true, total_fit = base + true, base + row["value"]
        row["truth"] = true
        row["error_rel"] = (total_fit / total_true - 1) if total_true else None
        row["ci_covers_truth"] = row["ci_low"] is not None and row["ci_low"] <= true <= row["ci_high"]


def _inertial(robot, logs, params, result, truth, profile: RealityProfile | None) -> dict:
    """What the logs identify of the inertials (``identifiability``): the regressor's rank over the
    logged motion, each joint body's mass share in the identifiable space, and for recorded logs
    (``truth``, ``profile``: ``_truth``, ``_profile``) the torque score of the nominal and the
    calibrated inertials against the truth (payload included when the proxy recorded them)."""
    regressor = identifiability.InertialRegressor(robot, *identifiability.samples(logs.train + logs.heldout))
    space = regressor.identifiable_space()
    out = {
        "samples": int(regressor.matrix.shape[0]),
        "parameters": int(regressor.matrix.shape[2]),
        "identifiable_combinations": int(space.shape[0]),
        "mass_share_identifiable": regressor.mass_shares(space),
    }
    if truth is not None:
        # Another backend recorded the physics terms only (record warns): no payload in that world.
        proxy = profile.proxy if logs.sidecar["source"].get("backend", "proxy") == "proxy" else None
        fitted, _ = F.to_batch(robot, params, result.x[:, None])
        true_model, nominal, calibrated = (
            identifiability.model_at(robot, batch, terms, regressor.layout)
            for batch, terms in ((truth[0], proxy), (ParamBatch.nominal(robot, 1), None), (fitted, None))
        )
        out["torque_error_vs_truth"] = {
            "nominal": identifiability.torque_error(regressor, nominal, true_model),
            "calibrated": identifiability.torque_error(regressor, calibrated, true_model),
        }
    return out


def _heldout(
    robot, runs, dt, horizon_s, max_delay, weights, threads, params, result, truth
) -> tuple[dict, pd.DataFrame]:
    """Held-out RMSE per joint (positions, velocities) and normalised, for the nominal model, the fit,
    the fit without its delay, and (recorded logs) the truth's expressible part; and the measured,
    nominal and calibrated held-out windows row by row (``_predictions``)."""
    rows = max(1, int(round(horizon_s / dt)))
    shooting = F.Shooting(robot, runs, rows, max_delay, weights, threads)
    objective = F.Objective(shooting, robot, params)
    models = {
        "nominal": (np.zeros(len(params)), 0),
        "calibrated": (result.x, result.delay),
        "calibrated_without_delay": (result.x, 0),
    }
    out = {"horizon_s": rows * dt, "windows": shooting.windows}
    for name, (x, delay) in models.items():
        out[name] = _rmse(robot, shooting, objective.data(x[:, None], delay)[:, 0], weights)
    if truth is not None:
        batch, latency, lag = truth
        r = shooting.residual(batch, latency, np.array([lag]) if robot.actuator_kind == "torque" else None)
        out["truth_physics_terms"] = _rmse(robot, shooting, r[:, 0], weights)
    before, after = out["nominal"]["normalised"], out["calibrated"]["normalised"]
    out["reduction"] = 1 - after / before if before > 0 else None
    predictions = _predictions(robot, shooting, params, {k: models[k] for k in ("nominal", "calibrated")})
    shooting.close()
    return out, predictions


def _predictions(robot, shooting, params, models: dict) -> pd.DataFrame:
    """heldout_predictions.parquet: one row per (model, window, row) -- ``model`` measured, nominal or
    calibrated; ``run`` (file), ``window`` (each restarts from the measured state at ``start_s``),
    ``time_s``, ``q/<joint>`` and ``qd/<joint>`` (the log's units) -- for overlays before and after."""
    w, rows = shooting.windows, shooting.sample_steps.shape[1]
    time_s = np.array([shooting.runs[ri].time_s[s + 1 : s + rows + 1] for ri, s in shooting.starts]).reshape(w, rows)
    start_s = np.array([shooting.runs[ri].time_s[s] for ri, s in shooting.starts])
    series = {"measured": shooting.measured}
    for name, (x, delay) in models.items():
        batch, lag = F.to_batch(robot, params, x[:, None])
        series[name] = shooting.predict(batch, delay, lag)[0]
    frames = []
    for name, data in series.items():
        frame = {
            "model": name,
            "run": np.repeat([shooting.runs[ri].name for ri, _ in shooting.starts], rows),
            "window": np.repeat(np.arange(w), rows),
            "start_s": np.repeat(start_s, rows),
            "time_s": time_s.ravel(),
        }
        nj = robot.n_joints
        frame |= {f"q/{j}": data[:, :, i].ravel() for i, j in enumerate(robot.joint_names)}
        frame |= {f"qd/{j}": data[:, :, nj + i].ravel() for i, j in enumerate(robot.joint_names)}
        frames.append(pd.DataFrame(frame))
    return pd.concat(frames, ignore_index=True)


def _rmse(robot, shooting, r: np.ndarray, weights: np.ndarray) -> dict:
    err = r.reshape(shooting.windows, -1, 2 * robot.n_joints) / weights
    nj = robot.n_joints
    rms = np.sqrt(np.mean(err**2, axis=(0, 1)))
    return {
        "normalised": float(np.sqrt(np.mean(r**2))),
        "position": {j: float(rms[i]) for i, j in enumerate(robot.joint_names)},
        "velocity": {j: float(rms[nj + i]) for i, j in enumerate(robot.joint_names)},
    }
