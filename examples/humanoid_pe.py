#!/usr/bin/env python
"""A humanoid's persistently exciting trajectory on one leg (seed paper, section 3.2), validated in MuJoCo,
and the identification it enables.

The robot is Talos (``talos_data/robots/talos_reduced.urdf`` of example-robot-data, 90.3 kg, 32 joints,
its URDF inertias taken as the "CAD" values). HRP-4 is not public; of the two public humanoids the project
uses, Talos ships sole frames (``left_sole_link`` / ``right_sole_link``), an SRDF with its half-sitting
posture and collision meshes, and is the humanoid the library is checked against Pinocchio with
(re-rooted at its sole included). Its weight makes the seed's friction limits harder than on HRP-4
(39 kg): |F_x|, |F_y| <= 20 N allow only ~0.22 m/s^2 of horizontal CoM acceleration. G1 (33 kg, closer
to HRP-4's size) has no sole frame and no SRDF posture.

Problem (as in the seed):

- Stance on the left foot: ``tc.load_urdf(..., root_link="left_sole_link")``, a fixed base at the sole,
  whose frame is the world (x forward, z up, origin at the sole centre). ``tc.external_wrench`` is then
  the ground reaction at the sole about the sole centre, ``tc.zmp`` its ZMP on the floor (Eqs. 39-40),
  and ``tc.inverse_dynamics`` the real actuator torques (re-rooting keeps every joint's coordinate; the
  reversed leg joints' torques equal the pelvis-rooted model's with the ground reaction applied at the
  sole, as the library's tests check against Pinocchio).
- Every joint (32: stance leg, free leg, torso, head, arms, grippers) is a degree-5 clamped B-spline
  over 8 s with 24 control points, starting and ending at rest (zero velocity and acceleration) in a
  standing-on-one-leg posture computed first (CoM over the sole centre, so the static ZMP is there; free
  sole 10 cm above the floor and level; pelvis upright; close to the SRDF's half-sitting).
- Cost: the condition number of the stacked base-parameter regressor of the joint torques and the ground
  reaction (``tc.regressor_condition_number(kind="both")``, columns scaled to unit norm; its smooth
  log-sum-exp variant at temperature 0.05 in the optimiser, on every 20th sample: 41 samples, 1558 rows for
  225 base parameters). Why not the base-link regressor of the seed's reference [4] (the ground reaction
  alone, no joint torque sensing)? It has the same 225 base parameters here (``tc.base_parameters``: 225
  for the wrench rows, 220 for the torque rows, 225 for both), but on one-leg motions within these limits
  its condition number stays at 2e4-1e5 (the inertias of the small distal bodies are nearly collinear in
  the ground reaction), and least squares on it fails even from noise-free MuJoCo data (parameter errors
  of several hundred per cent). With Talos' joint torque sensing (it is a torque-controlled humanoid) the
  stacked regressor starts near 600 and the optimiser halves that. The example reports the wrench-only
  identification beside the other.
- Constraints on every one of the 801 samples (100 Hz): ZMP within +-4 cm (x, front) and +-1 cm (y,
  lateral) of the sole centre; |F_x|, |F_y| <= 20 N and |n_z| <= 4 Nm of the ground reaction; the
  URDF's joint position, velocity and torque limits; no self-collision between the free leg and the
  stance leg, the arms and the torso/pelvis, the forearms and hands and the thighs (capsules fitted to the
  limbs' collision meshes, capsules covering the torso's and the pelvis' oriented bounding boxes, calibrated
  against the meshes in the standing posture; closed-form distances in torch; the meshes themselves are
  checked at the end with python-fcl); the free sole at least 3 cm above the floor. Each group is scaled
  as ``g / limit - 1`` for ``torch_cmtm.optim``.
- Gradients are analytic throughout: the ZMP, wrench and torque Jacobians through the library's
  Functions (Eqs. 25-42), the cost through the regressor's Function.

Stages: (1) the posture; (2) random B-spline starts made feasible by the penalty method with L-BFGS (no
cost): these are the *initial* trajectories; (3) the penalty method with L-BFGS on the condition number
from them, batched; (4) the best start checked on 801 and 8001 samples against the true limits (the
optimiser works with 5 % margins). A constraint left unmet is named with its excess and the example
exits non-zero without saving.

Validation: MuJoCo simulates the floating-base robot read from the same URDF (meshes stripped; box soles
and a floor added; joint damping and friction of the URDF zeroed, as rigid-body inverse dynamics has
none; stiff sole contacts, see :func:`mujoco_model`) from the planned initial state on the stance foot,
with feed-forward torques from ``tc.inverse_dynamics`` plus joint PD tracking at 1 kHz (0.25 ms physics
steps). Asserted: the base height stays within 2 cm of the plan, the stance foot slips < 5 mm and tilts
< 1 degree, the ZMP of MuJoCo's contact forces stays inside the sole, the free foot never touches the floor.

Identification: from each MuJoCo run (the optimised and the initial trajectory) the joint angles, joint
torques and ground reaction with sensor noise (joint torque sensors 0.5 Nm, force/torque sensor 2 N and
0.2 Nm, white at 1 kHz; 18-bit encoders), zero-phase low-pass filtered at 10 Hz (every channel alike:
Gautier's parallel filtering), velocities and accelerations by central differences, decimated to 100 Hz;
``tc.identify_base_parameters`` (ordinary least squares, the conditioning the trajectory was optimised
for) gives the base parameters, compared with the URDF's (MuJoCo's true values) and by predicting a
separate validation motion (another feasible start) run in MuJoCo; medians over 6 noise realisations.

    python examples/humanoid_pe.py --out pe.npz --fig-dir figs
    python examples/humanoid_pe.py --quick --out pe.npz    # polish the shipped solution (examples/data)
"""
from __future__ import annotations

import argparse
import math
import os
import re
import site
import time
import xml.etree.ElementTree as ET

import numpy as np
import torch

import torch_cmtm as tc
from torch_cmtm import costs as C
from torch_cmtm.optim import penalty_method
from torch_cmtm.trajectory import BSpline

HERE = os.path.dirname(os.path.abspath(__file__))
SOLUTION_PATH = os.path.join(HERE, "data", "humanoid_pe_solution.npz")
ROBOT = "talos_data/robots/talos_reduced.urdf"
SRDF = "talos_data/srdf/talos.srdf"
STANCE, SWING = "left_sole_link", "right_sole_link"
STANCE_FOOT, SWING_FOOT = "leg_left_6_link", "leg_right_6_link"
T_END, RATE, FINE_RATE = 8.0, 100, 1000
N_CTRL, DEGREE = 24, 5
ZMP_X, ZMP_Y = 0.04, 0.01          # m, front and lateral half-widths of the ZMP area about the sole centre
F_XY, N_Z = 20.0, 4.0              # N, Nm: friction limits of the ground reaction
LIFT, SWING_Y = 0.10, -0.20        # free sole in the standing posture (m, stance-sole frame)
FOOT_CLEAR = 0.03                  # m, free foot above the floor
CLEARANCE = 0.01                   # m, capsule distance on top of the mesh calibration
KIND = "both"                      # the identification regressor: joint torques and the ground reaction
COND_STRIDE = 20                   # the cost sees every 20th sample (5 Hz, 41 samples, 1558 rows)
TEMPERATURE = 0.05                 # of the smooth condition number (log-sum-exp over the log singular values)
MARGIN = 0.05                      # optimiser limits 5 % inside the true ones (ZMP, wrench, torque, speed)
Q_MARGIN = 0.02                    # rad inside the position limits
NOISE = dict(torque=0.5, force=2.0, moment=0.2, encoder_bits=18, cutoff=10.0)
N_NOISE = 6                        # noise realisations of the identification


# ------------------------------------------------------------------------------------------------------
# robot, posture, geometry
def robots_dir(explicit=None) -> str:
    """example-robot-data's ``robots`` folder: ``explicit``, ``$EXAMPLE_ROBOT_DATA_ROBOTS`` or the one the
    ``example-robot-data`` wheel installs under ``site-packages/cmeel.prefix``."""
    cands = [explicit, os.environ.get("EXAMPLE_ROBOT_DATA_ROBOTS")]
    for sp in site.getsitepackages() + [site.getusersitepackages()]:
        cands.append(os.path.join(sp, "cmeel.prefix", "share", "example-robot-data", "robots"))
    for c in cands:
        if c and os.path.exists(os.path.join(c, ROBOT)):
            return c
    raise FileNotFoundError(f"humanoid_pe: {ROBOT} not found; pip install example-robot-data or pass --robots "
                            "(the folder holding talos_data/)")


def load_model(robots: str, dtype=torch.float64) -> tc.Model:
    """Talos re-rooted at the stance sole: a fixed base whose frame is the world."""
    return tc.load_urdf(os.path.join(robots, ROBOT), root_link=STANCE, dtype=dtype)


def half_sitting(model: tc.Model, robots: str) -> np.ndarray:
    """The SRDF's ``half_sitting`` joint values in ``model.joint_names`` order (0 for joints it omits)."""
    root = ET.parse(os.path.join(robots, SRDF)).getroot()
    vals = {}
    for gs in root.iter("group_state"):
        if gs.get("name") == "half_sitting":
            vals = {j.get("name"): [float(x) for x in j.get("value").split()] for j in gs.iter("joint")}
    q = np.zeros(model.nq)
    for n in model.joint_names:
        if n in vals:
            q[model.q_slice(n)] = vals[n]
    return q


def standing_posture(model: tc.Model, q_ref: np.ndarray) -> np.ndarray:
    """Standing on the stance leg: CoM over the sole centre (so the ZMP at rest is there), free sole level at
    ``(0, SWING_Y, LIFT)``, pelvis upright, otherwise close to ``q_ref`` (half-sitting); joint limits kept
    with a 0.03 rad margin. L-BFGS-B on forward kinematics and the CoM (analytic gradients)."""
    import scipy.optimize

    iS, iB = model.link(SWING), model.link("base_link")
    qr = torch.as_tensor(q_ref)
    target = torch.tensor([0.0, SWING_Y, LIFT], dtype=torch.float64)

    def f(x):
        q = torch.tensor(x, requires_grad=True)
        fk = tc.forward_kinematics(model, q)
        c = tc.center_of_mass(model, q)
        Rs, Rb = fk.R[iS], fk.R[iB]
        level = Rs[0, 2] ** 2 + Rs[1, 2] ** 2 + Rs[0, 1] ** 2
        upright = Rb[0, 2] ** 2 + Rb[1, 2] ** 2 + Rb[0, 1] ** 2
        val = 1e4 * c[:2].square().sum() + 1e3 * (fk.p[iS] - target).square().sum() + 1e2 * (level + upright) \
            + (q - qr).square().sum()
        val.backward()
        return float(val.detach()), q.grad.numpy()

    lo, hi = model.lower.numpy() + 0.03, model.upper.numpy() - 0.03
    x0 = np.clip(q_ref, lo, hi)
    res = scipy.optimize.minimize(f, x0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                                  options=dict(maxiter=3000, ftol=1e-15, gtol=1e-10))
    return res.x


def link_transform(model: tc.Model, a: str, b: str):
    """Pose (R, p) of link ``b``'s frame in link ``a``'s frame (numpy; both links of one rigid body or any
    two links at q = 0)."""
    fk = tc.forward_kinematics(model, torch.zeros(model.nq, dtype=model.dtype))
    Ra, pa = fk.R[model.link(a)].numpy(), fk.p[model.link(a)].numpy()
    Rb, pb = fk.R[model.link(b)].numpy(), fk.p[model.link(b)].numpy()
    return Ra.T @ Rb, Ra.T @ (pb - pa)


def sole_rectangle(model: tc.Model, mesh, foot: str, sole: str):
    """The sole's rectangle ``(x_min, x_max, y_min, y_max)`` in the sole frame: the foot collision mesh's
    vertices within 1 cm of its lowest point."""
    R, p = link_transform(model, sole, foot)  # foot frame in the sole frame
    V = mesh.vertices @ R.T + p
    low = V[V[:, 2] < V[:, 2].min() + 0.01]
    return (float(low[:, 0].min()), float(low[:, 0].max()), float(low[:, 1].min()), float(low[:, 1].max()))


def sole_box(model: tc.Model, rect, foot: str, sole: str, thickness: float = 0.02) -> C.Box:
    """The sole as a box in the foot link's frame, its bottom face on the sole plane."""
    R, p = link_transform(model, foot, sole)  # sole frame in the foot frame
    x0, x1, y0, y1 = rect
    c_sole = np.array([(x0 + x1) / 2, (y0 + y1) / 2, thickness / 2])
    return C.Box(R @ c_sole + p, [(x1 - x0) / 2, (y1 - y0) / 2, thickness / 2], R)


def fit_capsule(vertices: np.ndarray, rng: np.random.Generator, pct: float = 95.0) -> C.Capsule:
    """A capsule fitted to a link's collision mesh: the principal axis of uniform samples of the mesh's convex
    hull, radius the ``pct`` percentile of their distances to it, the end caps reaching the extreme samples."""
    from scipy.spatial import ConvexHull

    H = ConvexHull(vertices)
    lo, hi = vertices.min(0), vertices.max(0)
    X = rng.uniform(lo, hi, (8000, 3))
    X = X[(X @ H.equations[:, :3].T + H.equations[:, 3] <= 0).all(1)]
    c = X.mean(0)
    ax = np.linalg.svd(X - c, full_matrices=False)[2][0]
    t = (X - c) @ ax
    r = float(np.percentile(np.linalg.norm((X - c) - t[:, None] * ax, axis=1), pct))
    ta, tb = t.min() + r, t.max() - r
    if ta > tb:
        ta = tb = 0.5 * (t.min() + t.max())
    return C.Capsule(c + ta * ax, c + tb * ax, r)


def segment_distance(p1, q1, p2, q2):
    """Distance between the segments ``p1``-``q1`` and ``p2``-``q2`` (..., 3) -> (...): the closest points by
    clamped line parameters (Ericson, Real-Time Collision Detection, 5.1.9), for segments of non-zero length;
    differentiable by autograd (the parameters are stationary or clamped at the minimum)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = (d1 * d1).sum(-1), (d2 * d2).sum(-1), (d2 * r).sum(-1)
    b, c = (d1 * d2).sum(-1), (d1 * r).sum(-1)
    den = a * e - b * b
    par = den <= 1e-12 * a * e
    s = torch.where(par, torch.zeros_like(den), (b * f - c * e) / torch.where(par, torch.ones_like(den), den))
    s = s.clamp(0.0, 1.0)
    t_raw = (b * s + f) / e
    t = t_raw.clamp(0.0, 1.0)
    s = torch.where(t_raw < 0, (-c / a).clamp(0.0, 1.0), torch.where(t_raw > 1, ((b - c) / a).clamp(0.0, 1.0), s))
    w = r + d1 * s[..., None] - d2 * t[..., None]
    return (w * w).sum(-1).clamp_min(1e-30).sqrt()


def box_capsules(box: C.Box):
    """Capsules covering a box's bulk: radius its smallest half-extent, axes along the longer of the other two,
    stacked along the third so that the box's extent along it is covered."""
    h = np.asarray(box.half_extents)
    thin = int(np.argmin(h))
    a, s = sorted((i for i in range(3) if i != thin), key=lambda i: -h[i])
    r = float(h[thin])
    n = max(1, int(math.ceil(h[s] / r - 1e-9)))
    offs = np.linspace(-(h[s] - r), h[s] - r, n) if n > 1 else np.zeros(1)
    out = []
    for o in offs:
        e0, e1 = np.zeros(3), np.zeros(3)
        e0[a], e1[a] = -(h[a] - r), h[a] - r
        e0[s] = e1[s] = o
        out.append(C.Capsule(box.center + box.R @ e0, box.center + box.R @ e1, r))
    return out


def obb(vertices: np.ndarray) -> C.Box:
    """The oriented bounding box of a mesh (trimesh)."""
    import trimesh

    ob = trimesh.Trimesh(vertices).bounding_box_oriented.primitive
    return C.Box(ob.transform[:3, 3], ob.extents / 2, ob.transform[:3, :3])


LEG = [f"leg_{{}}_{i}_link" for i in (3, 4, 5, 6)]
ARM = [f"arm_{{}}_{i}_link" for i in (3, 4, 5, 7)] + ["gripper_{}_base_link"]
BODY = ["torso_2_link", "base_link"]


def collision_pairs():
    """Link pairs kept apart: free leg - stance leg; arms - torso and pelvis; forearms/hands - thighs."""
    free, stance = [s.format("right") for s in LEG], [s.format("left") for s in LEG]
    arms = [s.format(side) for side in ("left", "right") for s in ARM]
    pairs = [(a, b) for a in free for b in stance] + [(a, b) for a in arms for b in BODY]
    pairs += [(a, b) for a in arms if not a.endswith(("_3_link", "_4_link"))
              for b in ("leg_left_3_link", "leg_right_3_link")]
    return pairs


class Geometry:
    """Collision model: capsules fitted to the limbs' collision meshes, capsules covering the oriented
    bounding boxes of the torso and the pelvis; distances of the capsule pairs in closed form
    (:func:`segment_distance`), batched in torch on the link poses of
    ``tc.forward_kinematics``. ``offset`` (per link pair): by how much the capsules are further apart than
    the meshes (python-fcl) in the standing posture; the constraint is ``d_capsules - offset >= CLEARANCE``.
    ``mesh_term`` measures the same link pairs on the meshes (python-fcl), for the final check. The free
    sole's rectangle gives its height above the floor (its lowest corner)."""

    def __init__(self, model: tc.Model, robots: str, q_stand: np.ndarray, seed: int = 0):
        geo = tc.load_collision_geometry(os.path.join(robots, ROBOT), model, package_dirs=[robots])
        rng = np.random.default_rng(seed)
        self.link_pairs = collision_pairs()
        links = sorted({n for p in self.link_pairs for n in p})
        self.capsules = {n: box_capsules(obb(geo[n][0].vertices)) if n in BODY
                         else [fit_capsule(geo[n][0].vertices, rng)] for n in links}
        caps, owner = [], []
        for n in links:
            for c in self.capsules[n]:
                caps.append((model.link(n), c))
                owner.append(n)
        self.cap_link = torch.tensor([l for l, _ in caps])
        self.cap_a = torch.tensor(np.array([c.p0 for _, c in caps]))
        self.cap_b = torch.tensor(np.array([c.p1 for _, c in caps]))
        self.cap_r = torch.tensor([c.radius for _, c in caps], dtype=torch.float64)
        I, J, L = [], [], []
        for k, (la, lb) in enumerate(self.link_pairs):
            for i in (i for i, o in enumerate(owner) if o == la):
                for j in (j for j, o in enumerate(owner) if o == lb):
                    I.append(i), J.append(j), L.append(k)
        self.I, self.J, self.pair_link = torch.tensor(I), torch.tensor(J), torch.tensor(L)
        keep = {frozenset(p) for p in self.link_pairs}
        exclude = [(a, b) for i, a in enumerate(links) for b in links[i + 1:] if frozenset((a, b)) not in keep]
        self.mesh_term = C.SelfCollision(model, {n: geo[n] for n in links}, exclude=exclude)
        self.mesh_pairs = [(self.mesh_term.shapes[i][0], self.mesh_term.shapes[j][0]) for i, j in self.mesh_term.pairs]
        self.rect = sole_rectangle(model, geo[STANCE_FOOT][0], STANCE_FOOT, STANCE)
        self.rect_swing = sole_rectangle(model, geo[SWING_FOOT][0], SWING_FOOT, SWING)
        self.swing_box = sole_box(model, self.rect_swing, SWING_FOOT, SWING)
        self.stance_box = sole_box(model, self.rect, STANCE_FOOT, STANCE)
        x0, x1, y0, y1 = self.rect_swing
        self.swing_corners = torch.tensor([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]],
                                          dtype=torch.float64)
        self.offset = torch.zeros(len(self.link_pairs), dtype=torch.float64)
        with torch.no_grad():
            fk = tc.forward_kinematics(model, torch.as_tensor(q_stand))
            d_cap = self.link_distances(fk.R, fk.p)  # offset still 0 here
            d_mesh = self.mesh_link_distances(model, torch.as_tensor(q_stand)[None])[0]
        self.offset = torch.clamp(d_cap - d_mesh, min=0.0)

    def capsule_distances(self, R, p) -> torch.Tensor:
        """Distances of the capsule pairs (..., K) for link poses R (..., L, 3, 3), p (..., L, 3)."""
        l = self.cap_link.to(p.device)
        Rl, pl = R.index_select(-3, l), p.index_select(-2, l)
        a = pl + (Rl @ self.cap_a.to(p)[..., None])[..., 0]
        b = pl + (Rl @ self.cap_b.to(p)[..., None])[..., 0]
        I, J = self.I.to(p.device), self.J.to(p.device)
        d = segment_distance(a.index_select(-2, I), b.index_select(-2, I), a.index_select(-2, J),
                             b.index_select(-2, J))
        r = self.cap_r.to(p)
        return d - r[I] - r[J]

    def clearance(self, R, p) -> torch.Tensor:
        """Calibrated capsule clearance ``d - offset`` of every capsule pair (..., K)."""
        return self.capsule_distances(R, p) - self.offset.to(p)[self.pair_link.to(p.device)]

    def link_distances(self, R, p) -> torch.Tensor:
        """Per link pair, the smallest calibrated capsule clearance (..., link pairs)."""
        d = self.clearance(R, p)
        return torch.stack([d[..., self.pair_link == k].amin(-1) for k in range(len(self.link_pairs))], -1)

    def mesh_link_distances(self, model, q) -> torch.Tensor:
        """Per link pair, the mesh distance by python-fcl (T, link pairs) at joint positions q (T, nq)."""
        with torch.no_grad():
            d = self.mesh_term.distances(C.Context(model, q[None]))[0]
        order = [self.mesh_pairs.index(p) if p in self.mesh_pairs else self.mesh_pairs.index(p[::-1])
                 for p in self.link_pairs]
        return d[:, order]

    def foot_height(self, R, p, model) -> torch.Tensor:
        """Height of the free sole's lowest corner above the floor (...,)."""
        i = model.link(SWING)
        z = p[..., i, 2:3] + (R[..., i, 2:3, :] @ self.swing_corners.to(p).T)[..., 0, :]
        return z.amin(-1)


_GEOMETRY = {}


def geometry(model: tc.Model, robots: str, q_stand: np.ndarray, seed: int = 0) -> Geometry:
    """:class:`Geometry` for this posture, cached per process (the tests run the example several times)."""
    key = (robots, np.asarray(q_stand, dtype=np.float64).tobytes(), seed)
    if key not in _GEOMETRY:
        _GEOMETRY[key] = Geometry(model, robots, q_stand, seed=seed)
    return _GEOMETRY[key]


# ------------------------------------------------------------------------------------------------------
# the optimisation problem
class Problem:
    """B-splines of every joint (batch of starts); constraints as scaled groups; the condition-number cost."""

    def __init__(self, model, geom, q_stand, base, batch=1, rate=RATE, margin=MARGIN, q_margin=Q_MARGIN):
        self.model, self.geom, self.base = model, geom, base
        self.q_stand = torch.as_tensor(q_stand, dtype=torch.float64)
        self.spline = BSpline(model.nq, N_CTRL, DEGREE, (0.0, T_END), (batch,), start=self.q_stand, end=self.q_stand,
                              start_zero_derivs=2, end_zero_derivs=2)
        self.t = torch.linspace(0.0, T_END, int(T_END * rate) + 1, dtype=torch.float64)
        k = 1.0 - margin
        X, Y = k * ZMP_X, k * ZMP_Y
        self.zmp = C.ZMPSupport(model, [[-X, -Y], [X, -Y], [X, Y], [-X, Y]])
        self.zmp_scale = torch.tensor([Y, X, Y, X], dtype=torch.float64)
        inf = math.inf
        self.wrench = C.WrenchLimit(model, [-k * F_XY, -k * F_XY, -inf, -inf, -inf, -k * N_Z],
                                    [k * F_XY, k * F_XY, inf, inf, inf, k * N_Z])
        self.wrench_scale = k * torch.tensor([F_XY, F_XY, N_Z] * 2, dtype=torch.float64)
        self.torque = C.TorqueLimit(model, k * model.effort_limit)
        self.velocity = C.JointVelocityLimit(model, k * model.velocity_limit)
        self.position = C.JointPositionLimit(model, model.lower + q_margin, model.upper - q_margin)
        half = 0.5 * (model.upper - model.lower)
        self.position_scale = torch.cat((half, half))
        self.record = []  # (evaluation, smooth log cond per start, worst violation per start)
        self.temperature = TEMPERATURE
        self.bar = None

    def set_control_points(self, ctrl):
        """All control points (batch, N_CTRL, nq) (the tied end blocks must equal q_stand)."""
        ctrl = torch.as_tensor(ctrl, dtype=torch.float64)
        with torch.no_grad():
            sp = self.spline
            self.spline.free.copy_(ctrl[:, sp.n_start:sp.n_ctrl - sp.n_end])

    def control_points(self) -> np.ndarray:
        return self.spline.coefficients().detach().numpy().copy()

    def states(self, t=None):
        t = self.t if t is None else t
        return self.spline(t, 2)

    def constraints(self, ctx) -> dict:
        """Every constraint group scaled to ``g / limit - 1`` (feasible iff <= 0), (batch, m)."""
        B, T = ctx.q.shape[0], ctx.q.shape[1]
        flat = lambda g: g.reshape(B, -1)  # noqa: E731
        fk = tc.forward_kinematics(self.model, ctx.q)
        g = {
            "zmp": flat(self.zmp.residual(ctx).reshape(B, T, 4) / self.zmp_scale),
            "wrench": flat(self.wrench.residual(ctx).reshape(B, T, 6) / self.wrench_scale),
            "torque": flat(self.torque.residual(ctx).reshape(B, T, -1) / self.torque.limit),
            "velocity": flat(self.velocity.residual(ctx).reshape(B, T, -1) / self.velocity.limit),
            "position": flat(self.position.residual(ctx).reshape(B, T, -1) / self.position_scale),
            "collision": flat((CLEARANCE - self.geom.clearance(fk.R, fk.p)) / 0.05),
            "floor": flat((FOOT_CLEAR - self.geom.foot_height(fk.R, fk.p, self.model)) / 0.05),
        }
        return g

    def log_condition(self, q, qd, qdd, smooth=True) -> torch.Tensor:
        s = slice(None, None, COND_STRIDE)
        c = tc.regressor_condition_number(self.model, q[:, s], qd[:, s], qdd[:, s], base=self.base, kind=KIND,
                                          smooth=smooth, temperature=self.temperature)
        return c if smooth else torch.log(c)

    def fun(self, with_cost: bool):
        def f():
            q, qd, qdd = self.states()
            ctx = C.Context(self.model, q, qd, qdd)
            g = self.constraints(ctx)
            cost = self.log_condition(q, qd, qdd) if with_cost else None
            worst = torch.stack([torch.relu(v.detach()).amax(-1) for v in g.values()]).amax(0)
            self.record.append((len(self.record), None if cost is None else cost.detach().clone(), worst.clone()))
            if self.bar is not None:
                self.bar.update(1)
                post = {"viol": f"{float(worst.min()):.1e}"}
                if cost is not None:
                    post["cond"] = f"{math.exp(float(cost.detach().min())):.3g}"
                self.bar.set_postfix(post)
            return cost, g
        return f

    def solve(self, with_cost, max_outer, inner_iters, weight0, desc, progress=True):
        from tqdm.auto import tqdm
        self.bar = tqdm(desc=desc, unit="eval", disable=not progress, leave=True)
        try:
            res = penalty_method(self.fun(with_cost), [self.spline.free], batch_shape=self.spline.batch_shape,
                                 weight0=weight0, growth=10.0, tol=1e-4, max_outer=max_outer,
                                 inner_iters=inner_iters, history_size=20, progress=False)
        finally:
            self.bar.close()
            self.bar = None
        return res


def time_split(prob: "Problem", repeat: int = 3) -> dict:
    """CPU seconds of one evaluation with its gradient, per part (each part evaluates the spline itself):
    the spline alone; forward kinematics with the collision, floor and position constraints; inverse
    dynamics with the ZMP, wrench, torque and velocity constraints; the condition number (regressor, QR, SVD
    and their backward)."""
    m, geom = prob.model, prob.geom

    def kinematic(q, qd, qdd):
        fk = tc.forward_kinematics(m, q)
        ctx = C.Context(m, q)
        return (geom.clearance(fk.R, fk.p).square().sum() + geom.foot_height(fk.R, fk.p, m).square().sum()
                + prob.position.residual(ctx).square().sum())

    def dynamic(q, qd, qdd):
        ctx = C.Context(m, q, qd, qdd)
        return sum(t.residual(ctx).square().sum() for t in (prob.zmp, prob.wrench, prob.torque, prob.velocity))

    parts = {"spline": lambda q, qd, qdd: q.sum() + qd.sum() + qdd.sum(), "kinematics + collisions": kinematic,
             "dynamics constraints": dynamic,
             "condition number": lambda q, qd, qdd: prob.log_condition(q, qd, qdd).sum()}
    out = {}
    for name, f in parts.items():
        best = math.inf
        for _ in range(repeat):
            prob.spline.zero_grad()
            c0 = time.process_time()
            f(*prob.states()).backward()
            best = min(best, time.process_time() - c0)
        out[name] = best
    return out


def random_starts(q_stand: np.ndarray, model: tc.Model, batch: int, seed: int, amplitude: float = 0.3):
    """Random control points about the posture: normal, standard deviation ``amplitude`` times a quarter of
    each joint's range, at most 0.2 rad (the tied end blocks are reset to the posture by the spline)."""
    rng = np.random.default_rng(seed)
    span = np.minimum(0.25 * (model.upper - model.lower).numpy(), 0.2)
    ctrl = q_stand + amplitude * span * rng.standard_normal((batch, N_CTRL, model.nq))
    lo, hi = model.lower.numpy() + Q_MARGIN, model.upper.numpy() - Q_MARGIN
    return np.clip(ctrl, lo, hi)


# ------------------------------------------------------------------------------------------------------
# the check against the true limits
@torch.no_grad()
def constraint_report(model, geom, q, qd, qdd):
    """Every constraint's worst value and limit on the samples (numpy (T, n) in, rows out), true limits."""
    q, qd, qdd = (torch.as_tensor(x)[None] for x in (q, qd, qdd))
    ctx = C.Context(model, q, qd, qdd)
    F, z, tau = ctx.wrench[0], ctx.zmp()[0], ctx.tau[0]
    fk = tc.forward_kinematics(model, q)
    lo, hi = model.lower, model.upper
    pos = torch.maximum(q[0] - hi, lo - q[0]).amax(0)  # signed excess per joint (<= 0 inside)
    rows = [
        ("ZMP x (front), |x| [cm]", 100 * float(z[:, 0].abs().max()), 100 * ZMP_X, "<="),
        ("ZMP y (lateral), |y| [cm]", 100 * float(z[:, 1].abs().max()), 100 * ZMP_Y, "<="),
        ("|F_x| [N]", float(F[:, 0].abs().max()), F_XY, "<="),
        ("|F_y| [N]", float(F[:, 1].abs().max()), F_XY, "<="),
        ("|n_z| [Nm]", float(F[:, 5].abs().max()), N_Z, "<="),
        ("F_z min [N] (unilateral)", float(F[:, 2].min()), 0.0, ">="),
        ("max |tau| / limit", float((tau.abs() / model.effort_limit).max()), 1.0, "<="),
        ("max |qd| / limit", float((qd[0].abs() / model.velocity_limit).max()), 1.0, "<="),
        ("position: worst excess over the limits [rad]", float(pos.max()), 0.0, "<="),
        ("collision: min calibrated capsule clearance [mm]", 1000 * float(geom.link_distances(fk.R, fk.p).min()), 0.0,
         ">="),
        ("free sole above the floor, min [cm]", 100 * float(geom.foot_height(fk.R, fk.p, model).min()), 0.0, ">="),
    ]
    ok = {name: (val <= lim + 1e-12 if op == "<=" else val >= lim - 1e-12) for name, val, lim, op in rows}
    return rows, ok


def print_table(rows, ok, title):
    print(title)
    print(f"  {'constraint':50s} {'worst':>10s} {'limit':>10s}  ok")
    for name, val, lim, op in rows:
        print(f"  {name:50s} {val:10.4g} {op} {lim:7.4g}  {'yes' if ok[name] else 'NO'}")


# ------------------------------------------------------------------------------------------------------
# MuJoCo
def mujoco_model(model: tc.Model, robots: str, geom: Geometry, q_stand: np.ndarray, physics_dt: float = 2.5e-4,
                 pd_hz: float = 8.0, solref=(-2e5, -6e3)):
    """The floating-base Talos in MuJoCo from the same URDF: visual and collision meshes stripped, a free
    joint on ``base_link``, box soles (the sole rectangles, 2 cm thick) and a floor the only colliding
    geoms, joint damping/friction/armature zeroed (rigid-body dynamics, as ``tc.inverse_dynamics``), and per
    joint a PD actuator (position servo, ``kp = M_ii w^2``, ``kv = 2 M_ii w``, ``w = 2 pi pd_hz``, M the
    joint-space inertia in the standing posture; its damping implicit in MuJoCo's ``implicitfast``) plus a
    motor for the feed-forward torque. The sole contacts are stiff (``solref`` as stiffness and damping,
    -2e5 N/m and -6e3 N s/m per contact row: with MuJoCo's default, mass-scaled soft contact the sole rocks
    by 0.4 degrees and the robot with it, and the ground reaction strays from the plan by tens of newtons);
    friction 1 (condim 3). MuJoCo's free-joint conventions (qpos ``[p, quat wxyz]``, qvel ``[world linear,
    body angular]``) only enter the initial state, at rest."""
    import mujoco

    txt = open(os.path.join(robots, ROBOT)).read()
    txt = re.sub(r"<visual>.*?</visual>", "", txt, flags=re.S)
    txt = re.sub(r"<collision>.*?</collision>", "", txt, flags=re.S)
    spec = mujoco.MjSpec.from_string(txt)
    spec.body("base_link").add_freejoint()
    spec.option.timestep = physics_dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], name="floor")
    for foot, box in ((STANCE_FOOT, geom.stance_box), (SWING_FOOT, geom.swing_box)):
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(box.R).reshape(-1))
        g = spec.body(foot).add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=box.half_extents, pos=box.center,
                                     quat=quat, name=foot + "_sole", mass=0.0)
        g.solref = list(solref)
    for j in spec.joints:
        j.damping = np.zeros(3)
        j.frictionloss = 0.0
        j.armature = 0.0
    Mii = tc.mass_matrix(model, torch.as_tensor(q_stand)).diagonal().numpy()
    w = 2 * math.pi * pd_hz
    for n, Mi in zip(model.joint_names, Mii):
        a = spec.add_actuator()
        a.name, a.target, a.trntype = "pd_" + n, n, mujoco.mjtTrn.mjTRN_JOINT
        a.set_to_position(kp=float(Mi * w * w), kv=float(2 * Mi * w))
    for n in model.joint_names:
        a = spec.add_actuator()
        a.name, a.target, a.trntype = "ff_" + n, n, mujoco.mjtTrn.mjTRN_JOINT
        a.set_to_motor()
    return spec.compile()


def simulate(mj, model: tc.Model, spline_states, control_dt: float = 1e-3, settle: float = 0.5):
    """Run the trajectory in MuJoCo: feed-forward ``tc.inverse_dynamics`` torques plus PD tracking, both
    updated at 1 kHz (zero-order hold over the physics steps), after ``settle`` s standing still in the
    initial posture (the robot starts touching the floor and settles into MuJoCo's soft contact).
    ``spline_states(t)`` gives (q, qd, qdd) of the plan at times t. Returns the 1 kHz log: t, the joint
    angles, velocities, accelerations (MuJoCo's), actuator torques,
    the stance ground reaction (world frame about the origin, from the contact forces), base position,
    stance-foot pose, the free foot's contact count."""
    import mujoco

    d = mujoco.MjData(mj)
    n = model.nq
    N = int(round(T_END / control_dt))
    t = np.arange(N + 1) * control_dt
    q_ref, qd_ref, qdd_ref = (x.detach() for x in spline_states(torch.as_tensor(t)))
    tau_ff = tc.inverse_dynamics(model, q_ref, qd_ref, qdd_ref).numpy()
    q_ref, qd_ref = q_ref.numpy(), qd_ref.numpy()
    jid = [mj.joint(nm).id for nm in model.joint_names]
    qadr, vadr = mj.jnt_qposadr[jid], mj.jnt_dofadr[jid]
    # initial state: the plan's at t = 0 (at rest), base pose by forward kinematics of the re-rooted model
    fk = tc.forward_kinematics(model, torch.as_tensor(q_ref[0]))
    ib = model.link("base_link")
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, fk.R[ib].numpy().reshape(-1))
    free = int(mj.jnt_qposadr[mj.body("base_link").jntadr[0]])  # the free joint: [p, quat wxyz]
    d.qpos[free:free + 3] = fk.p[ib].numpy()
    d.qpos[free + 3:free + 7] = quat
    d.qpos[qadr] = q_ref[0]
    mujoco.mj_forward(mj, d)
    sub = int(round(control_dt / mj.opt.timestep))
    stance_geom, swing_geom, floor = (mj.geom(nm).id for nm in (STANCE_FOOT + "_sole", SWING_FOOT + "_sole", "floor"))
    foot = mj.body(STANCE_FOOT).id
    base = mj.body("base_link").id
    shapes = (("q", (n,)), ("qd", (n,)), ("qdd", (n,)), ("tau", (n,)), ("wrench", (6,)), ("base", (3,)),
              ("foot_p", (3,)), ("foot_R", (3, 3)), ("swing_contacts", ()))
    log = {k: np.zeros((N + 1,) + s) for k, s in shapes}
    f6 = np.zeros(6)

    def contact_wrench():
        """The stance sole's ground reaction (world, about the origin) and the free sole's contact count."""
        W, ns = np.zeros(6), 0
        for i in range(d.ncon):
            c = d.contact[i]
            pair = {c.geom1, c.geom2}
            if pair == {stance_geom, floor}:
                mujoco.mj_contactForce(mj, d, i, f6)
                f = c.frame.reshape(3, 3).T @ f6[:3]  # on geom2, along the normal from geom1 to geom2
                if c.geom2 != stance_geom:
                    f = -f
                W[:3] += f
                W[3:] += np.cross(c.pos, f)
            elif swing_geom in pair:
                ns += 1
        return W, ns

    def step(k, W, qdd, tau):
        """One control period; the wrench, joint torques and accelerations averaged over its physics steps
        (the contact forces of a stiff contact alternate from one physics step to the next: a sample of one
        would alias), as sensors with an anti-aliasing filter give them."""
        W[:], qdd[:], tau[:], ns = 0.0, 0.0, 0.0, 0
        for _ in range(sub):
            mujoco.mj_step(mj, d)
            w, n_swing = contact_wrench()
            W += w / sub
            qdd += d.qacc[vadr] / sub
            tau += d.qfrc_actuator[vadr] / sub
            ns = max(ns, n_swing)
        if k is not None:
            log["q"][k], log["qd"][k], log["qdd"][k], log["tau"][k] = d.qpos[qadr], d.qvel[vadr], qdd, tau
            log["wrench"][k], log["swing_contacts"][k] = W, ns
            log["base"][k], log["foot_p"][k] = d.xpos[base], d.xpos[foot]
            log["foot_R"][k] = d.xmat[foot].reshape(3, 3)

    nj = len(jid)
    W, qdd, tau = np.zeros(6), np.zeros(n), np.zeros(n)
    # settle into the contact for ``settle`` s holding the initial posture (static feed-forward); sample k
    # is the state at t_k = k dt, after the control period [t_{k-1}, t_k] (the wrench: its average)
    d.ctrl[:nj], d.ctrl[nj:] = q_ref[0], tau_ff[0]
    n_settle = int(round(settle / control_dt))
    for k in range(n_settle):
        step(0 if k == n_settle - 1 else None, W, qdd, tau)
    for k in range(N):
        d.ctrl[:nj] = q_ref[k]
        # the servo's damping acts on -qd: kv qd_ref in the feed-forward makes it a PD on the tracking error
        d.ctrl[nj:] = tau_ff[k] - mj.actuator_biasprm[:nj, 2] * qd_ref[k]
        step(k + 1, W, qdd, tau)
    log["t"] = t
    log["q_ref"], log["tau_ff"] = q_ref, tau_ff
    return log


def mujoco_verdict(model, geom, log, planned_base, planned_zmp):
    """Base height vs plan, stance-foot slip and tilt, ZMP of the contact forces inside the sole, free foot
    contacts; returns (rows, ok)."""
    W = log["wrench"]
    z = np.stack((-W[:, 4] / W[:, 2], W[:, 3] / W[:, 2]), -1)  # ZMP on z = 0 (Eq. 40)
    # the ZMP in the stance foot's current sole frame
    Rs, ps = link_transform(model, STANCE_FOOT, STANCE)
    R_sole = log["foot_R"] @ Rs
    p_sole = log["foot_p"] + log["foot_R"] @ ps
    rel = np.einsum("tji,tj->ti", R_sole, np.concatenate((z, np.zeros((len(z), 1))), -1) - p_sole)[:, :2]
    x0, x1, y0, y1 = geom.rect
    inside = np.minimum.reduce([rel[:, 0] - x0, x1 - rel[:, 0], rel[:, 1] - y0, y1 - rel[:, 1]])
    slip = np.linalg.norm(p_sole[:, :2] - p_sole[0, :2], axis=-1)
    tilt = np.degrees(np.arccos(np.clip(R_sole[:, 2, 2], -1, 1)))
    dz = np.abs(log["base"][:, 2] - planned_base[:, 2])
    track = np.abs(log["q"] - log["q_ref"]).max()
    rows = [
        ("base height vs plan, max |dz| [cm]", 100 * float(dz.max()), 2.0, "<"),
        ("stance foot slip, max [mm]", 1000 * float(slip.max()), 5.0, "<"),
        ("stance foot tilt, max [deg]", float(tilt.max()), 1.0, "<"),
        ("ZMP (contact forces) inside the sole, min margin [cm]", 100 * float(inside.min()), 0.0, ">"),
        ("free foot contacts with the floor", float(log["swing_contacts"].max()), 0.0, "<="),
        ("ZMP (contact forces) |x|, |y| max [cm]", 100 * float(np.abs(z[:, 0]).max()),
         100 * float(np.abs(z[:, 1]).max()), "info"),
        ("ZMP MuJoCo - plan, max [cm]", 100 * float(np.abs(z[::10] - planned_zmp).max()), math.nan, "info"),
        ("joint tracking error, max [rad]", float(track), math.nan, "info"),
    ]
    ok = {}
    for name, val, lim, op in rows:
        ok[name] = {"<": val < lim, ">": val > lim, "<=": val <= lim, "info": True}[op]
    return rows, ok, dict(zmp=z, slip=slip, tilt=tilt, dz=dz, inside=inside)


def print_verdict(rows, ok, title):
    print(title)
    for name, val, lim, op in rows:
        if op == "info":
            extra = "" if math.isnan(lim) else f", {lim:.3g}"
            print(f"  {name:55s} {val:9.4g}{extra}")
        else:
            print(f"  {name:55s} {val:9.4g} {op} {lim:g}  {'yes' if ok[name] else 'NO'}")


# ------------------------------------------------------------------------------------------------------
# identification from the simulated motion
def measure(log, seed: int, noise=NOISE, rate: int = RATE):
    """Sensor data from a 1 kHz MuJoCo log: joint angles quantised by ``encoder_bits`` encoders, joint torques
    (the actuators' torques, as joint torque sensors measure them) with white noise ``torque`` Nm, the
    ground reaction with white noise ``force`` N and ``moment`` Nm (a 6-axis force/torque sensor), all low-pass
    filtered at ``cutoff`` Hz with a zero-phase 4th-order Butterworth filter (the same filter on every channel:
    Gautier's parallel filtering), velocities and accelerations by central differences of the filtered
    angles, decimated to ``rate`` Hz. Returns q, qd, qdd, tau, wrench at the decimated samples."""
    from scipy.signal import butter, filtfilt

    rng = np.random.default_rng(seed)
    dt = log["t"][1] - log["t"][0]
    res = 2 * math.pi / 2 ** noise["encoder_bits"]
    q = np.round(log["q"] / res) * res
    tau = log["tau"] + noise["torque"] * rng.standard_normal(log["tau"].shape)
    W = log["wrench"] + rng.standard_normal(log["wrench"].shape) * np.r_[[noise["force"]] * 3, [noise["moment"]] * 3]
    b, a = butter(4, noise["cutoff"], fs=1.0 / dt)
    qf, tf, Wf = (filtfilt(b, a, x, axis=0) for x in (q, tau, W))
    qd = np.gradient(qf, dt, axis=0)
    qdd = np.gradient(qd, dt, axis=0)
    sel = slice(0, None, int(round(1.0 / (rate * dt))))
    return tuple(np.ascontiguousarray(x[sel]) for x in (qf, qd, qdd, tf, Wf))


def stacked_regressor(model, q, qd, qdd, kind=KIND) -> torch.Tensor:
    """The regressor (..., rows, nb, 10) of ``kind``: ``"both"`` the joint torques then the ground reaction
    (the row order of ``tc.identify_base_parameters``), ``"wrench"`` the ground reaction."""
    x = [torch.as_tensor(v) for v in (q, qd, qdd)]
    W = tc.external_wrench_regressor(model, *x)
    return torch.cat((tc.joint_torque_regressor(model, *x), W), -3) if kind == "both" else W


def identify(model, base, data, kind=KIND):
    """Least squares of the base parameters (``tc.identify_base_parameters``, unweighted: its conditioning is
    the one the trajectory was optimised for) from (q, qd, qdd, tau, wrench); ``kind="wrench"``: from the
    ground reaction alone (``base`` of that kind)."""
    q, qd, qdd, tau, W = (torch.as_tensor(x) for x in data)
    return tc.identify_base_parameters(model, q, qd, qdd, tau=None if kind == "wrench" else tau, wrench=W, base=base)


def identification_errors(model, result, beta_true, validation, Y_plan):
    """Errors of an identification result: the parameter error (relative 2-norm; per base parameter: the
    median relative error and how many are within 10 %), the prediction of a validation data set (RMS per
    channel group against its measurements; ``rel_prediction``: the residual norm relative to the measured
    signals' variation, which includes the sensor noise), and ``rel_model``: the error the parameter error
    alone causes on the validation motion's planned states (noise-free), ``|Y (beta_hat - beta)| / |Y beta -
    mean|`` with ``Y_plan`` their base regressor (..., rows, n_base)."""
    q, qd, qdd, tau, W = (torch.as_tensor(x) for x in validation)
    nt = model.nv if result.kind == "both" else 0
    y = torch.cat((tau, W), -1).numpy() if nt else W.numpy()
    r = y - result.predict(model, q, qd, qdd).numpy()
    true = (Y_plan @ beta_true).numpy()
    dev = (Y_plan @ (result.beta - beta_true)).numpy()
    err = (result.beta - beta_true).numpy()
    rel = np.abs(err) / np.maximum(np.abs(beta_true.numpy()), 1e-12)
    return dict(
        kind=result.kind, cond=float(result.condition_number), n_base=int(len(rel)),
        param_error=float(np.linalg.norm(err) / np.linalg.norm(beta_true.numpy())),
        median_rel_error=float(np.median(rel)), within_10pct=float((rel < 0.1).sum()),
        rms_torque=float(np.sqrt((r[:, :nt] ** 2).mean())) if nt else math.nan,
        rms_force=float(np.sqrt((r[:, nt:nt + 3] ** 2).mean())), rms_moment=float(np.sqrt((r[:, nt + 3:] ** 2).mean())),
        rel_prediction=float(np.linalg.norm(r) / np.linalg.norm(y - y.mean(0))),
        rel_model=float(np.linalg.norm(dev) / np.linalg.norm(true - true.mean(0))),
    )


# ------------------------------------------------------------------------------------------------------
# figures
def skeleton(model: tc.Model):
    """Parent-child link pairs for a stick figure (moving bodies' frames)."""
    names = model.body_names
    return [(names[model.parent[b]], names[b]) for b in range(1, model.nb) if model.parent[b] >= 0]


def save_figures(fig_dir, model, geom, t, q, qd, qdd, zmp, wrench, q0_states, history, record, sv, mj_zmp):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(fig_dir, exist_ok=True)
    # snapshots: front (y-z) and side (x-z) stick figures
    fk = tc.forward_kinematics(model, torch.as_tensor(q))
    P = fk.p.numpy()
    bones = [(model.link(a), model.link(b)) for a, b in skeleton(model)]
    extra = [(model.link("leg_right_6_link"), model.link(SWING)), (model.link(STANCE_FOOT), model.link(STANCE))]
    times = np.linspace(0, T_END, 9)
    fig, axes = plt.subplots(2, len(times), figsize=(16, 5.2), sharey=True)
    for k, tk in enumerate(times):
        i = int(np.argmin(np.abs(t - tk)))
        for row, (ax, h) in enumerate(((axes[0, k], 1), (axes[1, k], 0))):
            for a, b in bones + extra:
                color = "C3" if "left" in model.link_names[b] else "C0"
                ax.plot(P[i, [a, b], h], P[i, [a, b], 2], "-", color=color, lw=2)
            ax.plot([-0.3, 0.3], [0, 0], color="0.4", lw=1)
            ax.set_aspect("equal")
            ax.set_xlim(-0.45, 0.45)
            ax.set_ylim(-0.02, 1.7)
            ax.set_xticks([])
            if row == 0:
                ax.set_title(f"t = {t[i]:.1f} s", fontsize=9)
    axes[0, 0].set_ylabel("front view (y-z)")
    axes[1, 0].set_ylabel("side view (x-z)")
    fig.suptitle("Optimised one-leg PE trajectory (stance leg red), cf. the seed's Fig. 4")
    fig.tight_layout()
    fig.savefig(os.path.join(fig_dir, "snapshots.png"), dpi=90)
    plt.close(fig)

    # ZMP path in the support rectangle
    fig, ax = plt.subplots(figsize=(6, 4.2))
    x0, x1, y0, y1 = geom.rect
    ax.add_patch(plt.Rectangle((100 * x0, 100 * y0), 100 * (x1 - x0), 100 * (y1 - y0), fill=False, color="k",
                               label="sole"))
    ax.add_patch(plt.Rectangle((-100 * ZMP_X, -100 * ZMP_Y), 200 * ZMP_X, 200 * ZMP_Y, fill=True, alpha=0.15,
                               color="C2", label="ZMP limits (+-4 cm, +-1 cm)"))
    z0 = tc.zmp(model, *(torch.as_tensor(x) for x in q0_states)).numpy()
    ax.plot(100 * z0[:, 0], 100 * z0[:, 1], color="0.6", lw=1, label="initial trajectory")
    ax.plot(100 * zmp[:, 0], 100 * zmp[:, 1], color="C0", lw=1.2, label="optimised (plan)")
    if mj_zmp is not None:
        ax.plot(100 * mj_zmp[:, 0], 100 * mj_zmp[:, 1], color="C3", lw=0.6, alpha=0.7, label="MuJoCo contact forces")
    ax.set_aspect("equal")
    ax.set_xlabel("x (front) [cm]")
    ax.set_ylabel("y (lateral) [cm]")
    ax.legend(fontsize=7, loc="upper right")
    ax.set_title("ZMP path in the stance sole frame")
    fig.tight_layout()
    fig.savefig(os.path.join(fig_dir, "zmp.png"), dpi=110)
    plt.close(fig)

    # wrench components against their limits
    fig, axes = plt.subplots(2, 2, figsize=(10, 5.5), sharex=True)
    for ax, k, lim, nm in ((axes[0, 0], 0, F_XY, "F_x [N]"), (axes[0, 1], 1, F_XY, "F_y [N]"),
                           (axes[1, 0], 5, N_Z, "n_z [Nm]"), (axes[1, 1], 2, None, "F_z [N]")):
        ax.plot(t, wrench[:, k], lw=1)
        if lim is not None:
            for s in (-lim, lim):
                ax.axhline(s, color="k", ls="--", lw=0.8)
        ax.set_ylabel(nm)
        ax.grid(alpha=0.3)
    axes[1, 0].set_xlabel("t [s]")
    axes[1, 1].set_xlabel("t [s]")
    fig.suptitle("Ground reaction of the optimised trajectory (tc.external_wrench) against the limits")
    fig.tight_layout()
    fig.savefig(os.path.join(fig_dir, "wrench.png"), dpi=110)
    plt.close(fig)

    # condition number over the iterations
    fig, ax = plt.subplots(figsize=(7, 4))
    ev = [r for r in record if r[1] is not None]
    if history is not None and len(history):
        ax.semilogy(np.arange(len(history)), history, lw=1.2, label="full run, the selected start")
    if ev:
        costs = torch.stack([r[1] for r in ev]).numpy()
        off = len(history) if (history is not None and len(ev) < len(history)) else 0
        for b in range(costs.shape[1]):
            ax.semilogy(off + np.arange(len(ev)), np.exp(costs[:, b]), lw=1, label=f"this run, start {b}")
    ax.set_xlabel("objective evaluation")
    ax.set_ylabel("smooth condition number bound (5 Hz samples)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("Condition number over the iterations")
    fig.tight_layout()
    fig.savefig(os.path.join(fig_dir, "condition_number.png"), dpi=110)
    plt.close(fig)

    # singular values before / after
    fig, ax = plt.subplots(figsize=(7, 4))
    for nm, s in sv.items():
        ax.semilogy(s / s[0], label=f"{nm}: cond {s[0] / s[-1]:.3g}")
    ax.set_xlabel("index")
    ax.set_ylabel("singular value / largest")
    ax.set_title("Singular values of the column-scaled base regressor (torques + ground reaction, 801 samples)",
                 fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(fig_dir, "singular_values.png"), dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------------
def singular_values(model, base, q, qd, qdd) -> np.ndarray:
    """Singular values of the unit-column-scaled stacked base regressor (joint torques and ground reaction)."""
    with torch.no_grad():
        A = base.reduce(stacked_regressor(model, q, qd, qdd)).reshape(-1, base.n_base)
        A = A / A.norm(dim=0)
        return torch.linalg.svdvals(A).numpy()


def run(argv=None) -> dict:
    """The whole experiment; returns a dict of results (``main`` prints them and sets the exit code)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="save the trajectory (.npz, keys as the README lists)")
    ap.add_argument("--fig-dir", default=None, help="save the figures here")
    ap.add_argument("--quick", action="store_true", help="polish the shipped solution (examples/data) only")
    ap.add_argument("--solution", default=SOLUTION_PATH, help="solution file read by --quick")
    ap.add_argument("--save-solution", default=None, help="write the control points to this .npz (for --quick)")
    ap.add_argument("--starts", type=int, default=4, help="random starts solved as one batch (>= 2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--feasible-iters", type=int, default=60, help="L-BFGS iterations per outer step, stage 2")
    ap.add_argument("--pe-iters", type=int, default=600, help="L-BFGS iterations per outer step, stage 3")
    ap.add_argument("--pe-outer", type=int, default=3, help="penalty updates in stage 3")
    ap.add_argument("--polish-iters", type=int, default=8, help="L-BFGS iterations of the --quick polish (0: none)")
    ap.add_argument("--robots", default=None, help="example-robot-data's robots folder")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    progress = not args.no_progress
    timers, cpu = {}, {}

    def tick(name, t0, c0):
        timers[name] = timers.get(name, 0.0) + time.perf_counter() - t0
        cpu[name] = cpu.get(name, 0.0) + time.process_time() - c0

    T0, P0 = time.perf_counter(), time.process_time()
    robots = robots_dir(args.robots)
    model = load_model(robots)
    t0, c0 = time.perf_counter(), time.process_time()
    base = tc.base_parameters(model, KIND)
    tick("base parameters", t0, c0)
    print(f"Talos re-rooted at {STANCE}: {model.nv} joints, {model.total_mass:.2f} kg; "
          f"{base.n_base} base parameters of the joint-torque and ground-reaction regressor")

    t0, c0 = time.perf_counter(), time.process_time()
    history = None  # smooth condition number at every evaluation of the full run (the selected start)
    if args.quick:
        sol = np.load(args.solution)
        q_stand = sol["q_stand"]
        ctrl_opt, ctrl_init, ctrl_val = sol["ctrl"], sol["ctrl0"], sol["ctrl_val"]
        history = sol["history"] if "history" in sol.files else None
    else:
        q_stand = standing_posture(model, half_sitting(model, robots))
    tick("posture", t0, c0)
    t0, c0 = time.perf_counter(), time.process_time()
    geom = geometry(model, robots, q_stand, seed=args.seed)
    tick("collision geometry", t0, c0)
    z = torch.zeros(model.nv, dtype=torch.float64)
    qs_t = torch.as_tensor(q_stand)
    print(f"standing posture: CoM {np.round(tc.center_of_mass(model, qs_t).numpy(), 4)} m, static ZMP "
          f"{np.round(tc.zmp(model, qs_t, z, z).numpy() * 100, 3)} cm, free sole at "
          f"{np.round(tc.forward_kinematics(model, qs_t).p[model.link(SWING)].numpy(), 3)} m; "
          f"{len(geom.link_pairs)} collision pairs")

    record = []
    if not args.quick:
        if args.starts < 2:
            raise SystemExit("humanoid_pe: --starts must be >= 2 (one start's initial trajectory is the validation "
                             "motion)")
        prob = Problem(model, geom, q_stand, base, batch=args.starts)
        prob.set_control_points(random_starts(q_stand, model, args.starts, args.seed))
        print(f"stage 2: {args.starts} random starts made feasible (penalty + L-BFGS, no cost)", flush=True)
        t0, c0 = time.perf_counter(), time.process_time()
        res = prob.solve(False, 10, args.feasible_iters, 1.0, "feasible starts", progress)
        tick("stage 2: feasible starts", t0, c0)
        feasible0 = res.converged.numpy()
        print(f"  {int(feasible0.sum())}/{args.starts} feasible after {res.n_evals} evaluations; worst violation "
              + ", ".join(f"{float(v):.1e}" for v in res.violation))
        if feasible0.sum() < 2:
            raise SystemExit("humanoid_pe: fewer than 2 feasible starts; try another --seed")
        ctrl0_all = prob.control_points()
        keep = np.flatnonzero(feasible0)
        prob = Problem(model, geom, q_stand, base, batch=len(keep))
        prob.set_control_points(ctrl0_all[keep])
        print(f"stage 3: penalty + L-BFGS on the condition number, {len(keep)} starts", flush=True)
        t0, c0 = time.perf_counter(), time.process_time()
        res = prob.solve(True, args.pe_outer, args.pe_iters, 1e2, "PE", progress)
        tick("stage 3: condition number", t0, c0)
        record = prob.record
        ctrl_all = prob.control_points()
        conv = res.converged.numpy()
        with torch.no_grad():
            q, qd, qdd = prob.states()
            c_all = tc.regressor_condition_number(model, q, qd, qdd, base=base, kind=KIND).numpy()
        print("  condition numbers (801 samples): " + ", ".join(
            f"{c:.4g}{'' if ok else ' (infeasible)'}" for c, ok in zip(c_all, conv)))
        if not conv.any():
            best = int(np.argmin(res.violation.numpy()))
        else:
            best = int(np.flatnonzero(conv)[np.argmin(c_all[conv])])
        ctrl_opt = ctrl_all[best]
        ctrl_init = ctrl0_all[keep[best]]
        ctrl_val = ctrl0_all[keep[(best + 1) % len(keep)]]
        history = np.exp(torch.stack([r[1][best] for r in record if r[1] is not None]).numpy())
        stats = dict(evals=len(record), outer=res.n_outer, split=time_split(prob), batch=len(keep))
        split = stats["split"]
        print(f"  one evaluation with its gradient, {len(keep)} starts x 801 samples, CPU s: " + ", ".join(
            f"{k} {v:.3f}" for k, v in split.items()) + " (each part includes the spline)")
    elif args.polish_iters > 0:
        # polish: a short penalty run from the shipped solution
        prob = Problem(model, geom, q_stand, base, batch=1)
        prob.set_control_points(ctrl_opt[None])
        t0, c0 = time.perf_counter(), time.process_time()
        res = prob.solve(True, 2, args.polish_iters, 1e2, "PE polish", progress)
        tick("polish", t0, c0)
        record = prob.record
        ctrl_opt = prob.control_points()[0]
        stats = dict(evals=len(record), outer=res.n_outer)
    else:
        stats = dict(evals=0, outer=0)

    def spline_of(ctrl):
        p = Problem(model, geom, q_stand, base, batch=1)
        p.set_control_points(ctrl[None])
        return p

    P_opt, P_init, P_val = spline_of(ctrl_opt), spline_of(ctrl_init), spline_of(ctrl_val)
    states = lambda P, tt: tuple(x[0] for x in P.spline(tt, 2))  # noqa: E731
    t = P_opt.t
    t_fine = torch.linspace(0.0, T_END, int(T_END * FINE_RATE) + 1, dtype=torch.float64)
    t0, c0 = time.perf_counter(), time.process_time()
    with torch.no_grad():
        q, qd, qdd = (x.numpy() for x in states(P_opt, t))
        q0, qd0, qdd0 = (x.numpy() for x in states(P_init, t))
        qf, qdf, qddf = (x.numpy() for x in states(P_opt, t_fine))
    rows, ok = constraint_report(model, geom, q, qd, qdd)
    rows_f, ok_f = constraint_report(model, geom, qf, qdf, qddf)
    rows0, ok0 = constraint_report(model, geom, q0, qd0, qdd0)
    mesh = geom.mesh_link_distances(model, torch.as_tensor(q[::10]))
    tick("final check", t0, c0)
    print_table(rows, ok, "\nevery constraint of the optimised trajectory, 801 samples (100 Hz), true limits:")
    print_table(rows_f, ok_f, "same on 8001 samples (1 kHz):")
    print(f"  collision meshes (python-fcl, 81 samples): min distance {1000 * float(mesh.min()):.1f} mm")
    print_table(rows0, ok0, "the initial trajectory (its feasible start), 801 samples:")
    feasible = all(ok.values()) and all(ok_f.values()) and float(mesh.min()) > 0
    sv = {"initial": singular_values(model, base, q0, qd0, qdd0), "optimised": singular_values(model, base, q, qd, qdd)}
    cond = {k: float(s[0] / s[-1]) for k, s in sv.items()}
    print(f"condition number of the base regressor (801 samples): initial {cond['initial']:.4g}, optimised "
          f"{cond['optimised']:.4g} ({cond['initial'] / cond['optimised']:.1f}x lower)")
    out = dict(feasible=feasible, rows=rows, ok=ok, rows_fine=rows_f, ok_fine=ok_f, rows_initial=rows0,
               mesh_min=float(mesh.min()), cond=cond, sv=sv, stats=stats, timers=timers, cpu=cpu, model=model,
               geom=geom, base=base, q_stand=q_stand, ctrl=ctrl_opt, ctrl0=ctrl_init, ctrl_val=ctrl_val)
    if not feasible:
        bad = [(n, v, lim, op) for n, v, lim, op in rows + rows_f if not (ok.get(n, True) and ok_f.get(n, True))]
        for n, v, lim, op in bad:
            print(f"UNMET: {n}: {v:.4g} (limit {op} {lim:g}, excess {abs(v - lim):.3g})")
        if float(mesh.min()) <= 0:
            print(f"UNMET: collision meshes penetrate by {-1000 * float(mesh.min()):.1f} mm")
        print("the trajectory is not saved")
        out["total_wall"], out["total_cpu"] = time.perf_counter() - T0, time.process_time() - P0
        return out

    if args.save_solution:
        np.savez(args.save_solution, q_stand=q_stand, ctrl=ctrl_opt, ctrl0=ctrl_init, ctrl_val=ctrl_val,
                 history=history if history is not None else np.zeros(0))
        print(f"saved the control points to {args.save_solution}")

    # MuJoCo
    t0, c0 = time.perf_counter(), time.process_time()
    mj = mujoco_model(model, robots, geom, q_stand)
    logs = {k: simulate(mj, model, lambda tt, P=P: states(P, tt)) for k, P in
            (("optimised", P_opt), ("initial", P_init), ("validation", P_val))}
    tick("MuJoCo", t0, c0)
    ib = model.link("base_link")
    verdicts = {}
    for k, P in (("optimised", P_opt), ("initial", P_init), ("validation", P_val)):
        with torch.no_grad():
            qq, qqd, qqdd = states(P, t_fine)
            pb = tc.forward_kinematics(model, qq).p[:, ib].numpy()
            zp = tc.zmp(model, *states(P, t)).numpy()
        verdicts[k] = mujoco_verdict(model, geom, logs[k], pb, zp)
        print_verdict(verdicts[k][0], verdicts[k][1], f"\nMuJoCo, {k} trajectory (floating base, 1 kHz FF + PD):")
    mujoco_ok = all(all(v[1].values()) for v in verdicts.values())

    # identification, over N_NOISE noise realisations of the sensors (the same three MuJoCo runs)
    t0, c0 = time.perf_counter(), time.process_time()
    phi = tc.inertial_parameters(model)
    base_w = tc.base_parameters(model, "wrench")
    with torch.no_grad():
        plan_val = states(P_val, t)
        Y_plan = {b.kind: b.reduce(stacked_regressor(model, *plan_val, kind=b.kind)) for b in (base, base_w)}
    runs = {k: [] for k in ("optimised", "initial", "optimised (wrench only)", "initial (wrench only)")}
    for i in range(N_NOISE):
        data = {k: measure(logs[k], seed=1000 * args.seed + 3 * i + j)
                for j, k in enumerate(("optimised", "initial", "validation"))}
        for k in ("optimised", "initial"):
            runs[k].append(identification_errors(model, identify(model, base, data[k]), base.beta(phi),
                                                 data["validation"], Y_plan[KIND]))
            runs[k + " (wrench only)"].append(identification_errors(
                model, identify(model, base_w, data[k], "wrench"), base_w.beta(phi), data["validation"],
                Y_plan["wrench"]))
    ident = {k: {m: float(np.median([e[m] for e in v])) if isinstance(v[0][m], float) else v[0][m] for m in v[0]}
             for k, v in runs.items()}
    better = sum(o["param_error"] < i["param_error"] for o, i in zip(runs["optimised"], runs["initial"]))
    better_pred = sum(o["rel_model"] < i["rel_model"] for o, i in zip(runs["optimised"], runs["initial"]))
    tick("identification", t0, c0)
    print(f"\nidentification from the MuJoCo runs, medians over {N_NOISE} noise realisations (joint torques "
          f"{NOISE['torque']} Nm, ground reaction {NOISE['force']} N / {NOISE['moment']} Nm, "
          f"{NOISE['encoder_bits']}-bit encoders; {NOISE['cutoff']:g} Hz zero-phase filter; 100 Hz); prediction of a "
          "third motion:")
    print(f"  {'':24s} {'cond':>8s} {'|dbeta|/|beta|':>14s} {'median rel':>10s} {'<10 %':>6s} "
          f"{'RMS tau':>8s} {'RMS F':>6s} {'RMS n':>6s} {'pred.':>6s} {'model':>7s}")
    for k, e in ident.items():
        print(f"  {k:24s} {e['cond']:8.4g} {e['param_error']:14.4g} {e['median_rel_error']:10.3g} "
              f"{e['within_10pct']:6g} {e['rms_torque']:8.3g} {e['rms_force']:6.3g} {e['rms_moment']:6.3g} "
              f"{e['rel_prediction']:6.3g} {e['rel_model']:7.3g}")
    print("  (RMS of the validation residuals in Nm, N, Nm; pred.: residual / signal variation, sensor noise included; "
          "model: the validation error of the parameter error alone, noise-free)")
    gain = {m: ident["initial"][m] / ident["optimised"][m]
            for m in ("param_error", "median_rel_error", "rel_prediction", "rel_model")}
    print("  optimised vs initial (joint torques + ground reaction): parameter error "
          f"{gain['param_error']:.2f}x lower (median per parameter {gain['median_rel_error']:.2f}x; lower in "
          f"{better} of {N_NOISE} realisations); validation error of the parameters {gain['rel_model']:.2f}x lower (in "
          f"{better_pred} of {N_NOISE}), with the sensor noise {gain['rel_prediction']:.2f}x")
    out.update(mujoco_ok=mujoco_ok, verdicts={k: (v[0], v[1]) for k, v in verdicts.items()}, ident=ident,
               ident_runs=runs, better=(better, better_pred), gain=gain, logs=logs,
               mj_zmp=verdicts["optimised"][2]["zmp"])

    t0, c0 = time.perf_counter(), time.process_time()
    with torch.no_grad():
        zmp = tc.zmp(model, *(torch.as_tensor(x) for x in (q, qd, qdd))).numpy()
        wrench = tc.external_wrench(model, *(torch.as_tensor(x) for x in (q, qd, qdd))).numpy()
    if args.out and mujoco_ok:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        np.savez(args.out, robot=ROBOT, stance_link=STANCE, joint_names=np.array(model.joint_names),
                 t=t.numpy(), q=q, qd=qd, qdd=qdd, q0=q0, qd0=qd0, qdd0=qdd0, zmp=zmp, wrench=wrench)
        print(f"saved {args.out}")
    if args.fig_dir:
        save_figures(args.fig_dir, model, geom, t.numpy(), q, qd, qdd, zmp, wrench, (q0, qd0, qdd0), history, record,
                     sv, out["mj_zmp"])
        print(f"figures in {args.fig_dir}")
    tick("output", t0, c0)
    out["total_wall"], out["total_cpu"] = time.perf_counter() - T0, time.process_time() - P0
    print("\ntime (wall / CPU, s): " + ", ".join(f"{k} {timers[k]:.1f}/{cpu[k]:.1f}" for k in timers)
          + f"; total {out['total_wall']:.1f}/{out['total_cpu']:.1f}")
    return out


def main(argv=None) -> int:
    out = run(argv)
    if not out["feasible"]:
        return 1
    if not out.get("mujoco_ok", False):
        print("MuJoCo validation failed")
        return 2
    o, i = out["ident"]["optimised"], out["ident"]["initial"]
    if not (o["param_error"] < i["param_error"] and o["rel_model"] < i["rel_model"]):
        print("the optimised trajectory does not identify better than the initial one")
        return 3
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
