"""Core oracle tests: every public kinematics/dynamics function against Pinocchio on real robots.

Panda (fixed base), Talos ``talos_reduced.urdf`` and G1 ``g1_29dof_rev_1_0.urdf`` (floating base), random
states, float64 to 3e-13 and float32 to 1e-4 relative to the largest magnitude of the quantity over the
states compared (see RTOL64 for what was measured). Joints are mapped by name (tests/oracles.py).
"""
from __future__ import annotations

import functools

import numpy as np
import pinocchio as pin
import pytest
import torch

import torch_cmtm as tc
import oracles as O

ROBOTS = ["panda", "talos", "g1"]
SEEDS = {"panda": 101, "talos": 202, "g1": 303}  # fixed (str hashes vary between runs)
N_STATES = 20
# Tolerances, relative to the largest magnitude of the quantity over the states compared, ~100x above the
# worst errors measured with `pytest tests/test_pinocchio.py --oracle-errors` (2-core Xeon, AVX2 build and
# pure-torch path): float64 2.4e-15 (the torch path's mass matrix; FK, tau, F_ex, CoM, joint forces
# <= 1.3e-15), float32 9.2e-7 (torch path's mass matrix), a float32-rounded model in float64 5.5e-8.
RTOL64 = 3e-13
RTOL32 = 1e-4
RTOL_ROUNDED_MODEL = 1e-5
RTOL_BATCH = 1e-14  # batched vs one-by-one calls, relative to max(1, scale): measured 0 (C++ kernels)


assert_rel = O.assert_rel  # max |ours - ref| <= rtol * max |ref| (the quantity's scale over the states)


def pin_reference(m, pm, q, qd, qdd, gravity=None):
    """Pinocchio's answers for the states (numpy arrays, n states) in our ordering."""
    pm = pm.copy()
    if gravity is not None:
        pm.gravity = pin.Motion(np.asarray(gravity, dtype=np.float64), np.zeros(3))
    pd = pm.createData()
    P = O.v_perm(m, pm)
    fids = [pm.getFrameId(n, pin.BODY) for n in m.link_names]
    out = {k: [] for k in ("R", "p", "v", "w", "dv", "dw", "tau", "Fex", "com", "vcom", "acom", "M", "nle",
                           "f", "fj")}
    # our bodies as Pinocchio joints (by name); a fixed base's root body is Pinocchio's universe (joint 0)
    jids = [0 if n is None else pm.getJointId(n) for n in m.body_joint_names]
    for i in range(q.shape[0]):
        qp, vp, ap = O.to_pin(m, pm, q[i], qd[i], qdd[i])
        pin.forwardKinematics(pm, pd, qp, vp, ap)
        pin.updateFramePlacements(pm, pd)
        R, p, v, w, dv, dw = [], [], [], [], [], []
        for f in fids:
            R.append(pd.oMf[f].rotation.copy())
            p.append(pd.oMf[f].translation.copy())
            V = pin.getFrameVelocity(pm, pd, f, pin.LOCAL)
            Acc = pin.getFrameAcceleration(pm, pd, f, pin.LOCAL)
            v.append(V.linear.copy()); w.append(V.angular.copy())
            dv.append(Acc.linear.copy()); dw.append(Acc.angular.copy())
        for k, x in zip(("R", "p", "v", "w", "dv", "dw"), (R, p, v, w, dv, dw)):
            out[k].append(np.stack(x))
        tau = pin.rnea(pm, pd, qp, vp, ap)
        out["tau"].append(tau[P])
        Fex = O.pin_external_wrench(pm, pd)
        out["Fex"].append(Fex)
        # joint forces: after rnea, data.f[j] is the wrench joint j transmits to its body (local frame, about
        # the joint origin); the inertial force of the body is I a_gf + v x* (I v) from rnea's own v, a_gf
        # (a_gf includes the base acceleration -g). The universe of a fixed base: F_ex (world = its frame).
        f, fj = [], []
        for j in jids:
            if j == 0:
                f.append((pm.inertias[0] * pin.Motion(-pm.gravity.linear, np.zeros(3))).vector)
                fj.append(Fex)
                continue
            Iv = pm.inertias[j] * pd.v[j]
            f.append((pm.inertias[j] * pd.a_gf[j] + pd.v[j].cross(Iv)).vector)
            fj.append(pd.f[j].vector.copy())
        out["f"].append(np.stack(f))
        out["fj"].append(np.stack(fj))
        c, vc, ac = O.pin_com_with_universe(pm, pd, qp, vp, ap)
        out["com"].append(c); out["vcom"].append(vc); out["acom"].append(ac)
        H = pin.crba(pm, pd, qp)
        H = np.triu(H) + np.triu(H, 1).T
        out["M"].append(H[np.ix_(P, P)])
        out["nle"].append(pin.nle(pm, pd, qp, vp)[P])
    return {k: np.stack(x) for k, x in out.items()}


@functools.lru_cache(maxsize=None)
def _case(name):
    m, pm = O.load_pair(name)
    q, qd, qdd = O.random_state(m, N_STATES, seed=SEEDS[name])
    ref = pin_reference(m, pm, q, qd, qdd)
    T = lambda x: torch.as_tensor(x, dtype=torch.float64)
    return dict(name=name, m=m, pm=pm, q=q, qd=qd, qdd=qdd, ref=ref, tq=T(q), tqd=T(qd), tqdd=T(qdd))


@pytest.fixture(scope="module", params=ROBOTS)
def case(request):
    return _case(request.param)


# ------------------------------------------------------------------------------------------------------
def check_all(c, q, qd, qdd, rtol, model=None, gravity=None, ref=None):
    """Every public function on (q, qd, qdd) against the reference."""
    m = c["m"] if model is None else model
    ref = c["ref"] if ref is None else ref
    tag = f"[{c['name']}, {str(q.dtype).split('.')[-1]}, {q.device.type}, backend {tc.get_backend()}]"
    fk = tc.forward_kinematics(m, q, qd, qdd)
    for k in ("R", "p", "v", "w", "dv", "dw"):
        assert_rel(getattr(fk, k), ref[k], rtol, f"FK {k} {tag}")
    assert_rel(tc.inverse_dynamics(m, q, qd, qdd, gravity=gravity), ref["tau"], rtol, f"tau {tag}")
    assert_rel(tc.bias_forces(m, q, qd, gravity=gravity), ref["nle"], rtol, f"nle {tag}")
    assert_rel(tc.mass_matrix(m, q), ref["M"], rtol, f"mass matrix {tag}")
    com, vcom, acom = tc.center_of_mass(m, q, qd, qdd)
    assert_rel(com, ref["com"], rtol, f"com {tag}")
    assert_rel(vcom, ref["vcom"], rtol, f"vcom {tag}")
    assert_rel(acom, ref["acom"], rtol, f"acom {tag}")
    assert_rel(tc.external_wrench(m, q, qd, qdd, gravity=gravity), ref["Fex"], rtol, f"F_ex {tag}")


def test_all_quantities_float64(case):
    check_all(case, case["tq"], case["tqd"], case["tqdd"], RTOL64)


@pytest.mark.parametrize("backend", ["torch", "cpp"])
def test_all_quantities_each_backend(case, backend):
    """The pure-torch reference and the C++ extension (when built) each agree with Pinocchio."""
    if backend == "cpp" and not tc._cpp.available():
        pytest.skip(f"C++ extension not available: {tc._cpp.load_error()}")
    old = tc.get_backend()
    tc.set_backend(backend)
    try:
        check_all(case, case["tq"], case["tqd"], case["tqdd"], RTOL64)
        n = 4
        ref = {k: v[:n] for k, v in case["ref"].items()}
        check_all(case, *(x[:n].float() for x in (case["tq"], case["tqd"], case["tqdd"])), RTOL32, ref=ref)
    finally:
        tc.set_backend(old)


def test_link_frames_cover_pinocchio_bodies(case):
    """Every BODY frame Pinocchio has (every URDF link) is one of our links, and vice versa."""
    pm, m = case["pm"], case["m"]
    pin_links = {f.name for f in pm.frames if f.type == pin.FrameType.BODY}
    assert pin_links == set(m.link_names)


@pytest.mark.parametrize("name", [r for r in ROBOTS if O.ROBOTS[r][1]])
def test_floating_base_wrench_is_fex(name):
    """For a floating base, tau[:6] is the base wrench in the base frame, and torch_cmtm's F_ex is that
    wrench seen in the world about the origin, ``F_ex = A(p, R)^-T tau[:6] = [R f; R n + p x R f]``:
    checked on torch_cmtm's own outputs (its tau, F_ex and base pose), and both against Pinocchio."""
    c = _case(name)
    m, ref = c["m"], c["ref"]
    tau = tc.inverse_dynamics(m, c["tq"], c["tqd"], c["tqdd"])
    F = tc.external_wrench(m, c["tq"], c["tqd"], c["tqdd"])
    fk = tc.forward_kinematics(m, c["tq"])
    li = m.link(m.root_link)
    R, p = fk.R[:, li], fk.p[:, li]
    f = (R @ tau[:, :3, None])[..., 0]
    n = (R @ tau[:, 3:6, None])[..., 0] + torch.linalg.cross(p, f)
    assert_rel(F, torch.cat((f, n), -1), RTOL64, f"F_ex = A^-T tau[:6] [{name}]")
    assert_rel(tau[:, :6], ref["tau"][:, :6], RTOL64, f"base wrench vs pin.rnea [{name}]")
    assert_rel(F, ref["Fex"], RTOL64, f"F_ex vs Pinocchio [{name}]")
    # the oracle is consistent with itself: Pinocchio's base wrench moved by its own base pose
    fid = c["pm"].getFrameId(m.root_link, pin.BODY)
    pd = c["pm"].createData()
    for i in range(3):
        qp, _, _ = O.to_pin(m, c["pm"], c["q"][i])
        pin.framesForwardKinematics(c["pm"], pd, qp)
        assert_rel(pd.oMf[fid].act(pin.Force(ref["tau"][i, :6])).vector, ref["Fex"][i], RTOL64,
                   f"oracle consistency [{name}]")


def test_joint_forces(case):
    """``joint_forces``: per-body inertial forces (Eq. 18) and joint constraint forces (Eq. 31), body frame,
    against Pinocchio's rnea (``data.f`` after the backward pass; ``I a_gf + v x* I v`` from its forward
    pass) on every body, the root included."""
    m, ref = case["m"], case["ref"]
    fr = tc.joint_forces(m, case["tq"], case["tqd"], case["tqdd"])
    assert fr.f.shape == fr.fj.shape == (N_STATES, m.nb, 6)
    assert_rel(fr.f, ref["f"], RTOL64, f"inertial forces f_b [{case['name']}]")
    assert_rel(fr.fj, ref["fj"], RTOL64, f"joint forces f_b^p(b) [{case['name']}]")
    # the torques are the joint forces projected on the joint axes (Eq. 36)
    tau = torch.cat([fr.fj[:, b] @ m.K[b] for b in range(m.nb) if m.nqj[b]], -1)
    assert_rel(tau, ref["tau"], RTOL64, f"K^T f_b^p(b) = tau [{case['name']}]")


@pytest.mark.parametrize("h", [0.0, 0.37])
def test_zmp(case, h):
    m, ref = case["m"], case["ref"]
    z_ref = np.stack([O.zmp_np(F, h) for F in ref["Fex"]])
    if np.abs(ref["Fex"][:, 2]).min() < 1e-6:
        pytest.skip("f_z ~ 0 in a sample")
    z = tc.zmp(m, case["tq"], case["tqd"], case["tqdd"], plane_height=h)
    assert_rel(z, z_ref, RTOL64, f"{case['name']} zmp h={h}")


def test_gravity_override(case):
    """A per-call gravity (and zero gravity) against Pinocchio with model.gravity set."""
    m, pm = case["m"], case["pm"]
    n = 5
    q, qd, qdd = case["q"][:n], case["qd"][:n], case["qdd"][:n]
    for g in [(0.0, 0.0, 0.0), (1.5, -2.0, -3.0)]:
        ref = pin_reference(m, pm, q, qd, qdd, gravity=g)
        tq, tqd, tqdd = (torch.as_tensor(x) for x in (q, qd, qdd))
        assert_rel(tc.inverse_dynamics(m, tq, tqd, tqdd, gravity=g), ref["tau"], RTOL64, f"tau g={g}")
        assert_rel(tc.inverse_dynamics(m, tq, tqd, tqdd, gravity=torch.tensor(g)), ref["tau"], RTOL64,
                   f"tau g={g} (tensor)")
        assert_rel(tc.bias_forces(m, tq, tqd, gravity=g), ref["nle"], RTOL64, f"nle g={g}")
        assert_rel(tc.external_wrench(m, tq, tqd, tqdd, gravity=g), ref["Fex"], RTOL64, f"F_ex g={g}")
    # the model's own gravity is untouched by an override
    assert torch.equal(m.gravity, torch.tensor([0.0, 0.0, -9.81], dtype=m.gravity.dtype))
    assert_rel(tc.inverse_dynamics(m, tq, tqd, tqdd), case["ref"]["tau"][:n], RTOL64, "tau default gravity")


def test_batch_shapes_match_one_by_one(case):
    """(), (B,), (B, T) batches give the numbers of one-by-one calls."""
    m = case["m"]
    B, T = 2, 3
    q, qd, qdd = (x[:B * T] for x in (case["tq"], case["tqd"], case["tqdd"]))
    fns = {
        "fk": lambda *a: torch.cat([x.reshape(x.shape[:-3] + (-1,)) if x.shape[-2:] == (3, 3)
                                    else x.reshape(x.shape[:-2] + (-1,)) for x in tc.forward_kinematics(m, *a)], -1),
        "tau": lambda *a: tc.inverse_dynamics(m, *a),
        "M": lambda q_, qd_, qdd_: tc.mass_matrix(m, q_),
        "nle": lambda q_, qd_, qdd_: tc.bias_forces(m, q_, qd_),
        "Fex": lambda *a: tc.external_wrench(m, *a),
        "com": lambda *a: torch.cat(tc.center_of_mass(m, *a), -1),
    }
    for k, f in fns.items():
        singles = torch.stack([f(q[i], qd[i], qdd[i]) for i in range(B * T)])
        b1 = f(q, qd, qdd)
        b2 = f(q.reshape(B, T, -1), qd.reshape(B, T, -1), qdd.reshape(B, T, -1))
        assert b1.shape == singles.shape, k
        assert b2.shape == (B, T) + singles.shape[1:], k
        assert_rel(b1, singles, RTOL_BATCH, f"(B,) batch vs one by one {k} [{case['name']}]", floor=1.0)
        assert_rel(b2.reshape(singles.shape), singles, RTOL_BATCH, f"(B, T) batch vs one by one {k} [{case['name']}]",
                   floor=1.0)
    # an unbatched call has no batch dims
    assert tc.inverse_dynamics(m, q[0], qd[0], qdd[0]).shape == (m.nv,)
    assert tc.mass_matrix(m, q[0]).shape == (m.nv, m.nv)
    if m.floating_base:
        assert tc.zmp(m, q[0], qd[0], qdd[0]).shape == (2,)
    fk = tc.forward_kinematics(m, q.reshape(B, T, -1))
    L = len(m.link_names)
    assert fk.R.shape == (B, T, L, 3, 3) and fk.p.shape == (B, T, L, 3) and fk.X.shape == (B, T, L, 18, 18)


def test_float32(case):
    """float32 inputs: float32 outputs, within 1e-4 (relative to scale) of Pinocchio's float64."""
    n = 6
    q, qd, qdd = (x[:n].float() for x in (case["tq"], case["tqd"], case["tqdd"]))
    ref = {k: v[:n] for k, v in case["ref"].items()}
    assert tc.inverse_dynamics(case["m"], q, qd, qdd).dtype == torch.float32
    assert tc.forward_kinematics(case["m"], q, qd, qdd).R.dtype == torch.float32
    check_all(case, q, qd, qdd, RTOL32, ref=ref)


def test_model_to_dtype(case):
    """``model.to(dtype=...)`` casts every tensor; results agree with the oracle in that dtype."""
    m32 = case["m"].to(dtype=torch.float32)
    for k in ("R0", "p0", "axis", "M", "link_R", "link_p", "gravity"):
        assert getattr(m32, k).dtype == torch.float32, k
    assert all(K.dtype == torch.float32 for K in m32.K)
    assert case["m"].M.dtype == torch.float64  # the original is untouched
    n = 4
    ref = {k: v[:n] for k, v in case["ref"].items()}
    q, qd, qdd = (x[:n].float() for x in (case["tq"], case["tqd"], case["tqdd"]))
    check_all(case, q, qd, qdd, RTOL32, model=m32, ref=ref)
    # a float32 model evaluated on float64 inputs runs in float64 (cast back from float32 constants)
    m64 = m32.to(dtype=torch.float64)
    tau = tc.inverse_dynamics(m64, case["tq"][:n], case["tqd"][:n], case["tqdd"][:n])
    assert tau.dtype == torch.float64
    assert_rel(tau, ref["tau"], RTOL_ROUNDED_MODEL, "float32-rounded model")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda(case):
    dev = torch.device("cuda")
    n = 6
    ref = {k: v[:n] for k, v in case["ref"].items()}
    q, qd, qdd = (x[:n].to(dev) for x in (case["tq"], case["tqd"], case["tqdd"]))
    tau = tc.inverse_dynamics(case["m"], q, qd, qdd)
    assert tau.device.type == "cuda"
    check_all(case, q, qd, qdd, RTOL64, ref=ref)
    mc = case["m"].to(device=dev)
    assert mc.M.device.type == "cuda"
    check_all(case, q, qd, qdd, RTOL64, model=mc, ref=ref)
    check_all(case, q.float(), qd.float(), qdd.float(), RTOL32, ref=ref)


def test_fixed_base_com_by_hand():
    """Panda: the CoM includes the root link (merged into the fixed base body), computed by hand from the
    URDF inertials and Pinocchio's link frames: c = sum m_l (p_l + R_l c_l) / sum m_l."""
    m, pm = O.load_pair("panda")
    pd = pm.createData()
    q, _, _ = O.random_state(m, 3, seed=5)
    from pytorch_kinematics.urdf_parser_py.urdf import URDF
    robot = URDF.from_xml_file(O.erd_path(O.ROBOTS["panda"][0]))
    for i in range(3):
        qp, _, _ = O.to_pin(m, pm, q[i])
        pin.framesForwardKinematics(pm, pd, qp)
        num, mt = np.zeros(3), 0.0
        for link in robot.links:
            if link.inertial is None:
                continue
            M = pd.oMf[pm.getFrameId(link.name, pin.BODY)]
            c = np.zeros(3) if link.inertial.origin is None else np.asarray(link.inertial.origin.xyz)
            num += link.inertial.mass * (M.translation + M.rotation @ c)
            mt += link.inertial.mass
        assert abs(mt - m.total_mass) < 1e-12
        assert_rel(tc.center_of_mass(m, torch.as_tensor(q[i])), num / mt, RTOL64, "panda com by hand")


def test_tolerance_catches_a_1e_9_inertia_error(case):
    """The tolerances have teeth: the heaviest body's inertia scaled by 1 + 1e-9 (a model error the old
    1e-10 tolerance let through on these robots) moves tau or the joint forces by more than RTOL64. A
    throwaway mutation run (a sign flipped in the Coriolis term or in the VJP's coupling term, Coriolis or
    one inertia scaled by 1 + 1e-9 / 1 + 1e-11) failed the oracle tests at these tolerances."""
    m, ref = case["m"], case["ref"]
    bad = m.to()
    b = int(bad.M[:, 0, 0].argmax())
    bad.M = bad.M.clone()
    bad.M[b] = bad.M[b] * (1 + 1e-9)
    args = (case["tq"], case["tqd"], case["tqdd"])
    assert O.rel_error(tc.inverse_dynamics(m, *args), ref["tau"]) <= RTOL64
    err_tau = O.rel_error(tc.inverse_dynamics(bad, *args), ref["tau"])
    err_f = O.rel_error(tc.joint_forces(bad, *args).fj, ref["fj"])
    assert max(err_tau, err_f) > 10 * RTOL64, (err_tau, err_f)
