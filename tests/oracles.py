"""Shared helpers for the oracle tests: example-robot-data paths, Pinocchio state conversion."""
from __future__ import annotations

import os
import site

import numpy as np
import pinocchio as pin
import torch

import torch_cmtm as tc

# worst relative error seen per comparison label (see assert_rel); ``pytest --oracle-errors`` prints them,
# which is how the tolerances of the oracle tests were chosen (about 100x above the measured worst)
MEASURED: dict = {}


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def rel_error(ours, ref, floor: float = 0.0) -> float:
    """``max |ours - ref| / max(max |ref|, floor)``: the error relative to the quantity's scale over all
    the states compared (``floor`` keeps near-zero quantities from dividing by ~0)."""
    a, b = _np(ours), _np(ref)
    assert a.shape == b.shape, f"shape {a.shape} vs {b.shape}"
    if b.size == 0:
        return 0.0
    scale = max(float(np.abs(b).max()), floor, 1e-300)
    return float(np.abs(a - b).max()) / scale


def record(what: str, err: float) -> float:
    """Remember the worst ``err`` seen for the comparison ``what`` (printed by ``--oracle-errors``)."""
    key = what.split(": ")[0]
    MEASURED[key] = max(MEASURED.get(key, 0.0), err)
    return err


def assert_rel(ours, ref, rtol: float, what: str, floor: float = 1e-12) -> None:
    """``max |ours - ref| <= rtol * max(max |ref|, floor)``, recorded under the label ``what``."""
    a, b = _np(ours), _np(ref)
    assert a.shape == b.shape, f"{what}: shape {a.shape} vs {b.shape}"
    err = record(what, rel_error(a, b, floor))
    assert err <= rtol, f"{what}: relative error {err:.3e} > {rtol:.1e} (scale {np.abs(b).max() if b.size else 0:.3e})"


def erd_path(rel: str) -> str:
    """Path of ``rel`` in example-robot-data's ``robots`` folder (the cmeel prefix beside Pinocchio).

    Raises FileNotFoundError when example-robot-data is not installed: it is a test requirement
    (requirements-test.txt), never skipped.
    """
    for sp in site.getsitepackages() + [site.getusersitepackages()]:
        p = os.path.join(sp, "cmeel.prefix", "share", "example-robot-data", "robots", rel)
        if os.path.exists(p):
            return p
    raise FileNotFoundError(f"example-robot-data file {rel!r} not found under cmeel.prefix/share/example-robot-data/"
                            "robots in site-packages: install the test requirements (pip install -r "
                            "requirements-test.txt)")


ROBOTS = {
    "panda": ("panda_description/urdf/panda.urdf", False),
    "talos": ("talos_data/robots/talos_reduced.urdf", True),
    "g1": ("g1_description/urdf/g1_29dof_rev_1_0.urdf", True),
}


def load_pair(name: str):
    """(torch_cmtm model, pinocchio model) for one of ROBOTS."""
    rel, fb = ROBOTS[name]
    path = erd_path(rel)
    m = tc.load_urdf(path, floating_base=fb)
    pm = pin.buildModelFromUrdf(path, pin.JointModelFreeFlyer()) if fb else pin.buildModelFromUrdf(path)
    return m, pm


def to_pin(model: "tc.Model", pm, q, qd=None, qdd=None):
    """Map our (q, qd, qdd) (numpy, 1 state) to Pinocchio's by joint name (quaternions for free joints)."""
    qp = pin.neutral(pm)
    vp = np.zeros(pm.nv)
    ap = np.zeros(pm.nv)
    for name in model.joint_names:
        s = model.q_slice(name)
        pname = name
        jid = pm.getJointId(pname)
        j = pm.joints[jid]
        iq, iv = j.idx_q, j.idx_v
        jt = model.joint_types[model.joint_names.index(name)]
        if jt == "free":
            p, r = q[s][:3], q[s][3:]
            quat = tc.so3.rotvec_to_quat(torch.as_tensor(r)).numpy()  # w x y z
            qp[iq:iq + 3] = p
            qp[iq + 3:iq + 7] = [quat[1], quat[2], quat[3], quat[0]]
        elif jt == "spherical":
            quat = tc.so3.rotvec_to_quat(torch.as_tensor(q[s])).numpy()  # w x y z
            qp[iq:iq + 4] = [quat[1], quat[2], quat[3], quat[0]]
        elif jt == "planar":  # ours [x, y, theta], Pinocchio's [x, y, cos, sin]; same velocity
            x, y, th = q[s]
            qp[iq:iq + 4] = [x, y, np.cos(th), np.sin(th)]
        elif j.nq == 2 and j.nv == 1:  # Pinocchio's unbounded revolute: (cos, sin)
            qp[iq:iq + 2] = [np.cos(q[s][0]), np.sin(q[s][0])]
        else:
            qp[iq:iq + j.nq] = q[s]
        if qd is not None:
            vp[iv:iv + j.nv] = qd[s]
        if qdd is not None:
            ap[iv:iv + j.nv] = qdd[s]
    return qp, vp, ap


def v_perm(model: "tc.Model", pm) -> np.ndarray:
    """Index array P with ours[i] == pinocchio[P[i]] for velocity-space vectors."""
    P = []
    for name in model.joint_names:
        j = pm.joints[pm.getJointId(name)]
        P.extend(range(j.idx_v, j.idx_v + j.nv))
    return np.asarray(P, dtype=np.int64)


def random_state(model: "tc.Model", n: int, seed: int = 0, scale_v: float = 1.0, scale_a: float = 1.0):
    """``n`` random states (numpy float64): q (n, nq), qd, qdd (n, nv).

    Revolute/prismatic coordinates uniform in [-pi, pi] / [-0.5, 0.5] (inside URDF limits when they are
    finite), free joints: position in [-1, 1]^3, rotation vector of angle < pi; spherical: angle < pi;
    planar: (x, y) in [-1, 1]^2, theta in [-pi, pi].
    """
    rng = np.random.default_rng(seed)
    q = np.zeros((n, model.nq))
    lo, hi = model.lower.double().numpy(), model.upper.double().numpy()
    for name, jt in zip(model.joint_names, model.joint_types):
        s = model.q_slice(name)
        if jt == "free":
            q[:, s.start:s.start + 3] = rng.uniform(-1, 1, (n, 3))
            q[:, s.start + 3:s.stop] = _rand_rotvec(rng, n)
        elif jt == "spherical":
            q[:, s] = _rand_rotvec(rng, n)
        elif jt == "planar":
            q[:, s.start:s.start + 2] = rng.uniform(-1, 1, (n, 2))
            q[:, s.start + 2] = rng.uniform(-np.pi, np.pi, n)
        else:
            span = np.pi if jt == "revolute" else 0.5
            a, b = max(lo[s.start], -span), min(hi[s.start], span)
            q[:, s.start] = rng.uniform(a, b, n)
    qd = scale_v * rng.standard_normal((n, model.nv))
    qdd = scale_a * rng.standard_normal((n, model.nv))
    return q, qd, qdd


def _rand_rotvec(rng, n):
    ax = rng.standard_normal((n, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    return ax * rng.uniform(0, np.pi - 1e-3, (n, 1))


def pin_com_with_universe(pm, pd, qp, vp=None, ap=None):
    """Pinocchio CoM (position, velocity, acceleration) including the mass merged into the universe
    (``pm.inertias[0]``, e.g. a fixed base's root link), which ``pin.centerOfMass`` leaves out."""
    vp = np.zeros(pm.nv) if vp is None else vp
    ap = np.zeros(pm.nv) if ap is None else ap
    pin.centerOfMass(pm, pd, qp, vp, ap)
    m_rest = sum(pm.inertias[i].mass for i in range(1, pm.njoints))
    m0 = pm.inertias[0].mass
    c0 = pm.inertias[0].lever
    mt = m_rest + m0
    c = (m_rest * pd.com[0] + m0 * c0) / mt
    return c, m_rest * pd.vcom[0] / mt, m_rest * pd.acom[0] / mt


def pin_external_wrench(pm, pd):
    """F_ex in the world frame about the origin from a finished ``pin.rnea``: the wrench of every joint
    attached to the universe, mapped to the world (``liMi.act(f)``), plus the universe's own inertial
    force under gravity (the mass merged into it). Independent of our recursion."""
    F = np.zeros(6)
    for j in range(1, pm.njoints):
        if pm.parents[j] == 0:
            F += pd.liMi[j].act(pd.f[j]).vector  # the universe is the world: liMi = oMi (set by rnea)
    a0 = pin.Motion(-pm.gravity.linear, np.zeros(3))
    F += (pm.inertias[0] * a0).vector
    return F


def zmp_np(F: np.ndarray, h: float = 0.0) -> np.ndarray:
    """ZMP on z = h from F_ex = [f; n] (world, about the origin), as docs/conventions.md defines it."""
    return np.array([-(F[4] - h * F[0]) / F[2], (F[3] + h * F[1]) / F[2]])


def rel_err(ours, ref) -> float:
    """max |ours - ref| / max |ref| (0 for empty arrays; the scale floored at 1e-12)."""
    ours = ours.detach().double().numpy() if isinstance(ours, torch.Tensor) else np.asarray(ours, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if ref.size == 0:
        return 0.0
    return float(np.abs(ours - ref).max() / max(float(np.abs(ref).max()), 1e-12))


def compare_with_pinocchio(model: "tc.Model", pm, n: int, seed: int):
    """Max relative errors of ours against Pinocchio on ``n`` random states (``random_state``): joint
    torques (``rnea``); the gradients of ``(tau * w).sum()`` for a random ``w`` (the analytic backward of
    ``inverse_dynamics``) against ``w^T`` times ``computeRNEADerivatives``' Jacobians (the q-gradient mapped
    from Pinocchio's tangent to our coordinates by the torch reference map); and, for every link, the world
    pose and the LOCAL velocity and acceleration (``forwardKinematics`` + ``getFrameVelocity/Acceleration``).
    Returns {quantity: error}."""
    import pinocchio as pin

    q, qd, qdd = random_state(model, n, seed=seed)
    T = lambda x: torch.as_tensor(x, dtype=torch.float64)
    tau = tc.inverse_dynamics(model, T(q), T(qd), T(qdd)).numpy()
    fk = tc.forward_kinematics(model, T(q), T(qd), T(qdd))
    P = v_perm(model, pm)
    fids = [pm.getFrameId(name, pin.BODY) for name in model.link_names]
    assert all(f < pm.nframes for f in fids), "a link has no Pinocchio BODY frame"
    pd = pm.createData()
    ref = {k: np.zeros((n,) + tuple(getattr(fk, k).shape[1:])) for k in ("R", "p", "v", "w", "dv", "dw")}
    ref_tau = np.zeros((n, model.nv))
    for i in range(n):
        qp, vp, ap = to_pin(model, pm, q[i], qd[i], qdd[i])
        ref_tau[i] = pin.rnea(pm, pd, qp, vp, ap)[P]
        pin.forwardKinematics(pm, pd, qp, vp, ap)
        pin.updateFramePlacements(pm, pd)
        for li, f in enumerate(fids):
            V = pin.getFrameVelocity(pm, pd, f, pin.LOCAL)
            A = pin.getFrameAcceleration(pm, pd, f, pin.LOCAL)
            ref["R"][i, li], ref["p"][i, li] = pd.oMf[f].rotation, pd.oMf[f].translation
            ref["v"][i, li], ref["w"][i, li] = V.linear, V.angular
            ref["dv"][i, li], ref["dw"][i, li] = A.linear, A.angular
    errs = {"tau": rel_err(tau, ref_tau)}
    errs.update({k: rel_err(getattr(fk, k).numpy(), ref[k]) for k in ref})
    if model.nv:
        w = np.random.default_rng(seed).normal(size=(n, model.nv))
        xs = [T(x).requires_grad_() for x in (q, qd, qdd)]
        grads = torch.autograd.grad((tc.inverse_dynamics(model, *xs) * T(w)).sum(), xs)
        ref_g = np.zeros((3, n, model.nv))
        for i in range(n):
            qp, vp, ap = to_pin(model, pm, q[i], qd[i], qdd[i])
            J = pin.computeRNEADerivatives(pm, pd, qp, vp, ap)  # (dtau_dq, dtau_dv, M), Pinocchio's order
            for k, Jk in enumerate(J):
                Jk = np.array(Jk)
                if k == 2:
                    Jk = np.triu(Jk) + np.triu(Jk, 1).T  # Pinocchio fills M's upper triangle
                ref_g[k, i] = w[i] @ Jk[np.ix_(P, P)]
        with tc.use_backend("torch"):
            ref_g[0] = tc.autograd.tangent_to_coordinate_grad(model, T(q), T(ref_g[0])).numpy()
        # relative to the largest gradient entry: a gradient that vanishes (the qd-gradient of a robot of
        # axisymmetric rotors is 1e-20) is compared at the scale of the others, not of its own round-off
        scale = float(np.abs(ref_g).max())
        errs.update({f"grad {k}": rel_error(g.detach(), r, floor=scale)
                     for k, g, r in zip(("q", "qd", "qdd"), grads, ref_g)})
    return errs


def every_joint_model(dtype=torch.float64):
    """A builder model with every joint type: floating base, spherical, revolute (a non-unit axis),
    prismatic and planar joints, a fixed child (merged) and a branch."""
    b = tc.ModelBuilder(name="sph")
    rng = np.random.default_rng(3)
    for i in range(8):
        A = rng.normal(size=(3, 3))
        b.add_link(f"l{i}", mass=1.0 + i, com=rng.normal(size=3) * 0.1, inertia=A @ A.T * 0.01 + np.eye(3) * 0.01)
    b.add_link("tip", mass=0.3, com=(0.0, 0.0, 0.05), inertia=np.eye(3) * 1e-3)
    c, s = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    b.add_joint("s1", "spherical", "l0", "l1", xyz=(0, 0, 0.2), rot=rot)
    b.add_joint("r2", "revolute", "l1", "l2", xyz=(0.1, 0, 0.2), axis=(0, 1, 1))
    b.add_joint("s3", "spherical", "l2", "l3", xyz=(0, 0.1, 0.2))
    b.add_joint("p4", "prismatic", "l3", "l4", xyz=(0, 0, 0.1), axis=(1, 0, 1), rot=rot.T)
    b.add_joint("f5", "fixed", "l4", "tip", xyz=(0, 0, 0.1), rot=rot)
    b.add_joint("r5", "revolute", "l0", "l5", xyz=(0, 0.3, 0), axis=(1, 0, 0))
    b.add_joint("s6", "spherical", "l5", "l6", xyz=(0, 0.2, 0))
    b.add_joint("pl7", "planar", "l6", "l7", xyz=(0.1, 0.1, 0), axis=(0.3, -0.2, 1.0), rot=rot)
    return b.build(floating_base=True, dtype=dtype)


def mj_inverse(mj, sm, q, qd, qdd, gravity=None):
    """MuJoCo's ``mj_inverse`` of our states (through the loader's state map ``sm``), converted back to our
    tau (a tensor); ``gravity`` (3,) overrides the model's option first."""
    import mujoco

    if gravity is not None:
        mj.opt.gravity[:] = gravity
    d = mujoco.MjData(mj)
    qpos, qvel, qacc = (x.numpy() for x in sm.mujoco_state(q, qd, qdd))
    out = np.zeros((q.shape[0], mj.nv))
    for i in range(q.shape[0]):
        d.qpos[:], d.qvel[:], d.qacc[:] = qpos[i], qvel[i], qacc[i]
        mujoco.mj_inverse(mj, d)
        out[i] = d.qfrc_inverse
    return sm.tau(qpos, out)


def scaled_gradcheck(fn, inputs, eps: float = 1e-6, atol: float = 1e-8, rtol: float = 1e-6, **kw) -> bool:
    """``torch.autograd.gradcheck`` of ``fn``'s outputs divided by their largest magnitude at ``inputs``
    (at least 1), so that ``atol`` is relative to each output's scale. Central differences carry about
    ``2^-52 max|y| / eps`` of rounding: for forces of 50 N or accelerations of 4000 rad/s^2 that is
    1e-8 to 4e-7, as large as an absolute tolerance of that size, and whether such a check passed came down
    to the last bits of the kernels' arithmetic (which differ between the extension's SIMD builds). After
    the scaling the rounding is ~2e-10 of the scale whatever the output's units."""
    with torch.no_grad():
        y = fn(*inputs)
    single = isinstance(y, torch.Tensor)
    scales = [float(t.abs().max().clamp(min=1.0)) for t in ((y,) if single else y)]

    def scaled(*args):
        out = fn(*args)
        return out / scales[0] if single else tuple(o / s for o, s in zip(out, scales))
    return torch.autograd.gradcheck(scaled, inputs, eps=eps, atol=atol, rtol=rtol, **kw)
