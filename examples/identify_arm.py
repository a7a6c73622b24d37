#!/usr/bin/env python
"""Dynamic parameter identification of a Panda arm with an optimised excitation trajectory.

The robot: the Panda of example-robot-data (fixed base, seven revolute joints; the fingers welded to the
hand). The "real" robot is that URDF with every link's inertial parameters perturbed (mass +-20 %, centre
of mass by ~1 cm, rotational inertia scaled and turned), loaded into MuJoCo from the URDF text (visual and
collision geometry stripped, joint damping removed); its joint torques, from ``mj_inverse``, with Gaussian
noise added, are the measurements. The model we identify with is the unperturbed URDF (the "CAD" values).

1. Excitation trajectory (as in the identification literature, e.g. Swevers et al. 1997): a finite Fourier
   series per joint, 5 harmonics of a 10 s period. The non-optimised one has random coefficients, scaled
   to respect the limits; the optimised one minimises the condition number of the stacked base regressor
   (:func:`torch_cmtm.regressor_condition_number`, column-normalised, its smooth log form) under the
   Panda's joint position, velocity and torque limits (the URDF's, with margins), by the augmented
   Lagrangian of :mod:`torch_cmtm.optim` with exact gradients (the regressor's analytic backward).
2. Both trajectories are sampled at 100 Hz over one period and "measured" in MuJoCo.
3. Identification on each: the base parameters by weighted least squares
   (:func:`torch_cmtm.identify_base_parameters`) and a physically consistent model
   (:func:`torch_cmtm.fit_inertial_parameters`, log-Cholesky coordinates, prior towards the CAD values).
4. Printed: the condition number before and after, the error of the identified base parameters against
   the true robot's, the torque prediction error on a separate validation trajectory (also measured in
   MuJoCo), for both trajectories. Figures (``--fig-dir``): singular values, predicted vs measured torques.

    python examples/identify_arm.py --fig-dir out          # about a minute
    python examples/identify_arm.py --quick                # shortened, asserts the outcome (the test)
"""
from __future__ import annotations

import argparse
import os
import re
import time
import xml.etree.ElementTree as ET

import numpy as np
import torch

import torch_cmtm as tc
from torch_cmtm.optim import augmented_lagrangian
from torch_cmtm.trajectory import Fourier, JointTrajectory

PERIOD = 10.0
HARMONICS = 5
NOISE = np.array([0.5, 0.5, 0.5, 0.5, 0.1, 0.1, 0.1])  # torque noise (Nm): ~0.6 % / 0.8 % of the limits
MARGIN_Q = 0.1      # rad inside the position limits
MARGIN_V = 0.9      # fraction of the velocity limits
MARGIN_TAU = 0.9    # fraction of the torque limits (the CAD model's torques; the real robot differs)


# ---- the robot: URDF text for our model and for MuJoCo --------------------------------------------------

def panda_urdf() -> str:
    """The example-robot-data Panda URDF as text, fingers welded, without meshes or joint dynamics."""
    import site  # example-robot-data installs its robots under site-packages/cmeel.prefix

    rel = os.path.join("example-robot-data", "robots", "panda_description", "urdf", "panda.urdf")
    for sp in site.getsitepackages() + [site.getusersitepackages()]:
        path = os.path.join(sp, "cmeel.prefix", "share", rel)
        if os.path.exists(path):
            break
    else:
        raise FileNotFoundError("example-robot-data's panda.urdf (pip install example-robot-data)")
    s = open(path).read()
    s = re.sub(r"<visual>.*?</visual>|<collision>.*?</collision>", "", s, flags=re.S)
    s = re.sub(r"<dynamics[^>]*/>|<mimic[^>]*/>|<safety_controller[^>]*/>", "", s)
    return re.sub(r'(<joint name="panda_finger_joint\d" type=")prismatic', r"\1fixed", s)


def perturbed_urdf(urdf: str, seed: int) -> str:
    """The same robot with every link's inertial parameters perturbed (physically consistent)."""
    rng = np.random.default_rng(seed)
    root = ET.fromstring(urdf)
    for link in root.iter("link"):
        inertial = link.find("inertial")
        if inertial is None:
            continue
        mass = inertial.find("mass")
        mass.set("value", repr(float(mass.get("value")) * rng.uniform(0.8, 1.2)))
        origin = inertial.find("origin")
        if origin is None:
            origin = ET.SubElement(inertial, "origin", xyz="0 0 0", rpy="0 0 0")
        xyz = np.array([float(x) for x in origin.get("xyz", "0 0 0").split()]) + rng.normal(scale=0.01, size=3)
        origin.set("xyz", " ".join(repr(float(x)) for x in xyz))
        el = inertial.find("inertia")
        k = {n: float(el.get(n)) for n in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
        I = np.array([[k["ixx"], k["ixy"], k["ixz"]], [k["ixy"], k["iyy"], k["iyz"]], [k["ixz"], k["iyz"], k["izz"]]])
        Rm = tc.so3.exp(torch.as_tensor(rng.normal(scale=0.2, size=3))).numpy()
        I = rng.uniform(0.8, 1.2) * Rm @ I @ Rm.T  # consistent if I is
        for n, (i, j) in {"ixx": (0, 0), "ixy": (0, 1), "ixz": (0, 2), "iyy": (1, 1), "iyz": (1, 2),
                          "izz": (2, 2)}.items():
            el.set(n, repr(float(I[i, j])))
    return ET.tostring(root, encoding="unicode")


class MujocoRobot:
    """The real robot: MuJoCo's inverse dynamics of a URDF, constraints disabled (rigid-body dynamics)."""

    def __init__(self, urdf: str, model: tc.Model):
        import mujoco

        self.mujoco = mujoco
        self.mj = mujoco.MjModel.from_xml_string(urdf)
        self.mj.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
        for name in ("dof_armature", "dof_damping", "dof_frictionloss"):
            assert np.all(getattr(self.mj, name) == 0), name
        self.data = mujoco.MjData(self.mj)
        names = [self.mj.joint(i).name for i in range(self.mj.njnt)]
        self.index = np.array([names.index(n) for n in model.joint_names])  # ours[i] = MuJoCo's index[i]

    def torques(self, q, qd, qdd) -> np.ndarray:
        out = np.empty(q.shape)
        d = self.data
        for i in range(q.shape[0]):
            d.qpos[self.index], d.qvel[self.index], d.qacc[self.index] = q[i], qd[i], qdd[i]
            self.mujoco.mj_inverse(self.mj, d)
            out[i] = d.qfrc_inverse[self.index]
        return out


# ---- excitation trajectories ------------------------------------------------------------------------

class Excitation:
    """A Fourier trajectory of the model's joints and its constraint residuals (feasible iff <= 0)."""

    def __init__(self, model: tc.Model, n_samples: int):
        self.model = model
        self.curve = Fourier(model.nq, HARMONICS, t_span=(0.0, PERIOD))
        self.traj = JointTrajectory(model, self.curve)
        self.t = torch.linspace(0.0, PERIOD, n_samples + 1, dtype=torch.float64)[:-1]  # one period
        self.lo, self.up = model.lower + MARGIN_Q, model.upper - MARGIN_Q
        self.vmax, self.taumax = MARGIN_V * model.velocity_limit, MARGIN_TAU * model.effort_limit

    def states(self, t=None):
        return self.traj(self.t if t is None else t)

    def constraints(self, q, qd, qdd):
        tau = tc.inverse_dynamics(self.model, q, qd, qdd)
        span = self.up - self.lo
        flat = lambda g: g.reshape(g.shape[:-2] + (-1,))
        return {"position": flat(torch.cat(((q - self.up) / span, (self.lo - q) / span), -1)),
                "velocity": flat(qd.abs() / self.vmax - 1),
                "torque": flat(tau.abs() / self.taumax - 1)}

    def randomize(self, seed: int, slack: float = 0.1):
        """Random coefficients (amplitudes falling as 1/k) about the middle of the joint ranges, scaled as
        large as the limits allow with ``slack`` to spare (every scaled residual <= -slack): a feasible,
        non-optimised trajectory that uses the workspace."""
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            c = torch.randn(self.curve.coef.shape, generator=g, dtype=torch.float64)
            k = torch.cat((torch.ones(1), torch.arange(1, HARMONICS + 1).repeat(2))).to(torch.float64)
            c = c / k[:, None]
            c[0] = 0.5 * (self.lo + self.up)
            lo, hi = 0.0, 10.0
            for _ in range(50):  # bisection on the amplitude scale
                s = 0.5 * (lo + hi)
                self.curve.coef.copy_(torch.cat((c[:1], s * c[1:])))
                worst = max(float(v.max()) for v in self.constraints(*self.states()).values())
                lo, hi = (s, hi) if worst <= -slack else (lo, s)
            self.curve.coef.copy_(torch.cat((c[:1], lo * c[1:])))
        return self


def limits_used(model, robot, exc: Excitation) -> dict:
    """How close a trajectory comes to the real limits (the URDF's, no margins; MuJoCo's torques)."""
    t = torch.linspace(0.0, PERIOD, 2001, dtype=torch.float64)
    with torch.no_grad():
        q, qd, qdd = exc.states(t)
    tau = robot.torques(q.numpy(), qd.numpy(), qdd.numpy())
    return {"position": float(torch.minimum(q - model.lower, model.upper - q).min()),
            "velocity": float((qd.abs() / model.velocity_limit).max()),
            "torque": float((np.abs(tau) / model.effort_limit.numpy()).max())}


def optimise(exc: Excitation, base, outer: int, iters: int, progress: bool):
    """Minimise the smooth log condition number under the limits (augmented Lagrangian + L-BFGS)."""
    def fun():
        q, qd, qdd = exc.states()
        cost = tc.regressor_condition_number(exc.model, q, qd, qdd, base=base, smooth=True)
        return cost, exc.constraints(q, qd, qdd)

    return augmented_lagrangian(fun, [exc.curve.coef], rho0=10.0, max_outer=outer, inner_iters=iters,
                                tol=1e-4, progress=progress)


# ---- the experiment ---------------------------------------------------------------------------------

def measure(robot: MujocoRobot, exc: Excitation, n: int, rng) -> dict:
    t = torch.linspace(0.0, PERIOD, n + 1, dtype=torch.float64)[:-1]
    with torch.no_grad():
        q, qd, qdd = exc.states(t)
    tau = robot.torques(q.numpy(), qd.numpy(), qdd.numpy())
    return dict(t=t, q=q, qd=qd, qdd=qdd, tau_true=torch.as_tensor(tau),
                tau=torch.as_tensor(tau + NOISE * rng.standard_normal(tau.shape)))


def identify(model, data, base, beta_true):
    w = torch.as_tensor(1.0 / NOISE ** 2)
    ls = tc.identify_base_parameters(model, data["q"], data["qd"], data["qdd"], tau=data["tau"], weights=w, base=base)
    fitted, info = tc.fit_inertial_parameters(model, data["q"], data["qd"], data["qdd"], tau=data["tau"], weights=w,
                                              return_info=True)
    err = lambda beta: float((beta - beta_true).norm() / beta_true.norm())
    return dict(ls=ls, fitted=fitted, info=info, err_ls=err(ls.beta), err_fit=err(base.beta(info.phi)),
                consistent=not tc.physical_consistency(fitted).problems)


def rms(x):
    return x.square().mean(0).sqrt()


def run(args) -> dict:
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    urdf = panda_urdf()
    model = tc.load_urdf(urdf)                              # the CAD model
    true_urdf = perturbed_urdf(urdf, seed=args.seed)
    true_model = tc.load_urdf(true_urdf)                    # the real robot's parameters (for the errors)
    robot = MujocoRobot(true_urdf, model)
    base = tc.base_parameters(model)
    beta_true = base.beta(tc.inertial_parameters(true_model))
    beta_cad = base.beta(tc.inertial_parameters(model))
    print(f"Panda (fixed base, {model.nv} joints, {model.nb} bodies): {base.n_base} base parameters of "
          f"{10 * model.nb}; "
          f"CAD vs real robot: base parameters differ by {float((beta_cad - beta_true).norm() / beta_true.norm()):.1%}")

    # MuJoCo's torques of the real robot against torch_cmtm's inverse dynamics of the perturbed URDF
    chk = Excitation(model, 50).randomize(seed=args.seed + 100)
    with torch.no_grad():
        q, qd, qdd = chk.states()
    diff = np.abs(robot.torques(q.numpy(), qd.numpy(), qdd.numpy())
                  - tc.inverse_dynamics(true_model, q, qd, qdd).numpy()).max()
    print(f"MuJoCo mj_inverse vs torch_cmtm inverse dynamics of the real robot: max |difference| {diff:.1e} Nm")

    initial = Excitation(model, args.opt_samples).randomize(seed=args.seed + 1)
    optimised = Excitation(model, args.opt_samples)
    with torch.no_grad():
        optimised.curve.coef.copy_(initial.curve.coef)
    cond = lambda e, n: float(tc.regressor_condition_number(model, *e.states(torch.linspace(
        0.0, PERIOD, n + 1, dtype=torch.float64)[:-1]), base=base))
    with torch.no_grad():
        cond0 = cond(initial, args.data_samples)
    t0 = time.perf_counter()
    res = optimise(optimised, base, args.outer, args.iters, not args.no_progress)
    t_opt = time.perf_counter() - t0
    with torch.no_grad():
        cond1 = cond(optimised, args.data_samples)
    print(f"\nexcitation trajectory ({HARMONICS} harmonics, {PERIOD:g} s period): optimised in {t_opt:.1f} s "
          f"({res.n_outer} outer iterations, {res.n_evals} evaluations)")
    print(f"  condition number (column-normalised base regressor, {args.data_samples} samples): "
          f"{cond0:.1f} (random, non-optimised) -> {cond1:.1f} (optimised)")
    viol = {}
    for name, e in (("non-optimised", initial), ("optimised", optimised)):
        lim = limits_used(model, robot, e)
        viol[name] = lim
        print(f"  {name:13s} on 2001 samples, the real robot: min distance to a position limit "
              f"{lim['position']:.3f} rad, max |qd| / limit {lim['velocity']:.3f}, "
              f"max |tau| / limit {lim['torque']:.3f}")

    rng = np.random.default_rng(args.seed + 2)
    data = {"non-optimised": measure(robot, initial, args.data_samples, rng),
            "optimised": measure(robot, optimised, args.data_samples, rng)}
    val_exc = Excitation(model, 50).randomize(seed=args.seed + 3)
    val = measure(robot, val_exc, args.data_samples, rng)
    out = {"cond": {"non-optimised": cond0, "optimised": cond1}, "violation": viol, "time_opt": t_opt}
    with torch.no_grad():
        cad_err = rms(tc.inverse_dynamics(model, val["q"], val["qd"], val["qdd"]) - val["tau_true"])
    print(f"\nidentification from {args.data_samples} samples (noise {', '.join(f'{x:g}' for x in NOISE)} Nm); "
          f"validation on another trajectory against the real robot's noiseless torques (CAD model: rms "
          f"{float(cad_err.mean()):.3f} Nm)")
    print(f"  {'trajectory':15s} {'cond':>7s} {'beta error LS':>14s} {'beta error fit':>15s} "
          f"{'val rms LS':>11s} {'val rms fit':>12s}  consistent")
    results = {}
    for name, d in data.items():
        r = identify(model, d, base, beta_true)
        with torch.no_grad():
            r["val_ls"] = rms(r["ls"].predict(model, val["q"], val["qd"], val["qdd"]) - val["tau_true"])
            r["val_fit"] = rms(tc.inverse_dynamics(r["fitted"], val["q"], val["qd"], val["qdd"]) - val["tau_true"])
        results[name] = r
        print(f"  {name:15s} {out['cond'][name]:7.1f} {r['err_ls']:14.2%} {r['err_fit']:15.2%} "
              f"{float(r['val_ls'].mean()):9.4f} Nm {float(r['val_fit'].mean()):9.4f} Nm  {r['consistent']}")
    pct = lambda r: ", ".join(f"{float(x):.1%}" for x in torch.quantile(r["ls"].relative_std, torch.tensor(
        [0.5, 0.9], dtype=torch.float64)))
    print(f"  relative standard deviations of the base parameters (median, 90th percentile): optimised "
          f"{pct(results['optimised'])}; non-optimised {pct(results['non-optimised'])}")
    out.update({k: {"err_ls": r["err_ls"], "err_fit": r["err_fit"], "val_ls": float(r["val_ls"].mean()),
                    "val_fit": float(r["val_fit"].mean()), "consistent": r["consistent"]} for k, r in results.items()})
    out["cad_val"] = float(cad_err.mean())
    if args.fig_dir:
        figures(args.fig_dir, model, base, data, results, val)
    print(f"\ntotal {time.perf_counter() - t_start:.1f} s")
    return out


def figures(fig_dir, model, base, data, results, val):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(fig_dir, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, d in data.items():
        with torch.no_grad():
            W = base.reduce(tc.joint_torque_regressor(model, d["q"], d["qd"], d["qdd"])).reshape(-1, base.n_base)
        s = torch.linalg.svdvals(W / W.norm(dim=0)).numpy()
        ax.semilogy(s, "o-", ms=3, label=f"{name} (cond {s[0] / s[-1]:.1f})")
    ax.set_xlabel("index")
    ax.set_ylabel("singular value")
    ax.set_title("stacked base regressor, unit-norm columns", fontsize=10)
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(os.path.join(fig_dir, "identify_arm_singular_values.png"), dpi=120)
    plt.close(fig)
    fig, axes = plt.subplots(model.nv, 1, figsize=(8, 1.6 * model.nv), sharex=True)
    t = val["t"].numpy()
    with torch.no_grad():
        pred = {name: tc.inverse_dynamics(r["fitted"], val["q"], val["qd"], val["qdd"]).numpy()
                for name, r in results.items()}
    for j, ax in enumerate(axes):
        ax.plot(t, val["tau"][:, j].numpy(), color="0.6", lw=0.8, label="measured (MuJoCo + noise)")
        ax.plot(t, pred["optimised"][:, j], lw=1.0, label="fit, optimised trajectory")
        ax.plot(t, pred["non-optimised"][:, j], lw=1.0, ls="--", label="fit, non-optimised trajectory")
        ax.set_ylabel(f"tau{j + 1} (Nm)")
    axes[0].legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("t (s), validation trajectory")
    fig.tight_layout()
    fig.savefig(os.path.join(fig_dir, "identify_arm_torques.png"), dpi=120)
    plt.close(fig)
    print(f"figures in {fig_dir}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fig-dir", default=None, help="save the figures here")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--opt-samples", type=int, default=200, help="trajectory samples in the optimisation")
    ap.add_argument("--data-samples", type=int, default=1000, help="measured samples per trajectory (100 Hz)")
    ap.add_argument("--outer", type=int, default=8, help="augmented-Lagrangian outer iterations")
    ap.add_argument("--iters", type=int, default=100, help="L-BFGS iterations per outer iteration")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--quick", action="store_true",
                    help="shortened run (fewer samples and iterations) that asserts the outcome")
    args = ap.parse_args(argv)
    if args.quick:
        args.opt_samples, args.data_samples, args.outer, args.iters = 100, 400, 4, 50
        args.no_progress = True
    out = run(args)
    if args.quick:
        c, o, n = out["cond"], out["optimised"], out["non-optimised"]
        assert c["optimised"] < 0.5 * c["non-optimised"], c
        for lim in out["violation"].values():  # the real limits hold
            assert lim["position"] > 0 and lim["velocity"] < 1 and lim["torque"] < 1, out["violation"]
        assert o["err_ls"] < n["err_ls"] and o["val_ls"] < n["val_ls"], (o, n)
        assert o["val_fit"] < n["val_fit"] and o["consistent"] and n["consistent"], (o, n)
        assert o["val_fit"] < 0.1 * out["cad_val"], (o, out["cad_val"])
        print("quick run: all assertions hold")
    return out


if __name__ == "__main__":
    main()
