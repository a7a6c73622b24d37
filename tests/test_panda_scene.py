"""The Panda the examples use (examples/panda_scene.py): the 7-joint model with the fingers locked against
Pinocchio's reduced model of the original URDF, the collision description's kinematics and inertials equal
to the main URDF's, and the collision spheres inside and along their capsules."""
import numpy as np
import pinocchio as pin
import pytest
import torch

import torch_cmtm as tc
from example_modules import load_example
from oracles import erd_path

ps = load_example("panda_scene")
D = torch.float64


@pytest.fixture(scope="module")
def model():
    return ps.load_panda()


def test_locked_fingers_model(model):
    assert model.nq == model.nv == 7
    assert model.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    assert model.effort_limit.tolist() == [87.0] * 4 + [12.0] * 3
    assert model.velocity_limit.tolist() == [2.175] * 4 + [2.61] * 3
    for name in (ps.EE_LINK, "panda_hand_tcp", "panda_leftfinger"):
        assert name in model.link_names


def test_matches_pinocchio_reduced_model(model):
    """Inverse dynamics and hand pose against Pinocchio's buildReducedModel of panda.urdf with the finger
    joints locked at 0 (the fixed joints of our XML edit)."""
    rng = np.random.default_rng(14)
    full = pin.buildModelFromUrdf(erd_path(ps.PANDA_URDF))
    lock = [full.getJointId(n) for n in ps.FINGER_JOINTS]
    red = pin.buildReducedModel(full, lock, pin.neutral(full))
    data = red.createData()
    assert red.nq == 7 and [red.names[i] for i in range(1, 8)] == model.joint_names
    fid = red.getFrameId("panda_hand_tcp")
    q = rng.uniform(model.lower.numpy(), model.upper.numpy(), (16, 7))
    qd, qdd = rng.normal(size=(2, 16, 7))
    tau = tc.inverse_dynamics(model, torch.as_tensor(q), torch.as_tensor(qd), torch.as_tensor(qdd)).numpy()
    fk = tc.forward_kinematics(model, torch.as_tensor(q))
    li = model.link("panda_hand_tcp")
    for k in range(16):
        ref = pin.rnea(red, data, q[k], qd[k], qdd[k])
        assert np.abs(tau[k] - ref).max() < 1e-11 * max(1.0, np.abs(ref).max())
        pin.framesForwardKinematics(red, data, q[k])
        M = data.oMf[fid]
        assert np.abs(fk.p[k, li].numpy() - M.translation).max() < 1e-13
        assert np.abs(fk.R[k, li].numpy() - M.rotation).max() < 1e-13


def test_collision_description_has_the_same_dynamics():
    a = tc.load_urdf(ps.urdf_text(ps.PANDA_URDF))
    b = tc.load_urdf(ps.urdf_text(ps.PANDA_COLLISION_URDF))
    assert a.link_names == b.link_names and a.joint_names == b.joint_names
    for k in ("R0", "p0", "axis", "M", "link_R", "link_p", "effort_limit", "velocity_limit", "lower", "upper"):
        assert torch.equal(getattr(a, k), getattr(b, k)), k


def test_urdf_text_strips_and_locks():
    xml = ps.urdf_text(ps.PANDA_COLLISION_URDF, strip=("visual",))
    assert "<visual" not in xml and "<mesh" not in xml and "<dynamics" not in xml and "<collision" in xml
    assert xml.count('type="fixed"') == ps.urdf_text(ps.PANDA_URDF).count('type="fixed"')
    assert 'name="panda_finger_joint1" type="fixed"' in xml


def test_spheres_fill_the_capsules():
    caps = ps.collision_capsules()
    assert len(caps) == 13 and {c[0] for c in caps} >= {f"panda_link{i}" for i in range(8)} | {"panda_hand"}
    for spacing in (1.0, 0.5):
        sph = ps.link_spheres(spacing=spacing)
        assert all(s[0] != "panda_link0" for s in sph)
        for name, p0, p1, r in caps:
            if name == "panda_link0":
                continue
            mine = [(np.asarray(o), rs) for (ln, o, rs) in sph if ln == name and rs == r]
            d = p1 - p0
            L = np.linalg.norm(d)
            # every centre on the capsule's axis segment, radius = the capsule's: inside the capsule
            s = [float((o - p0) @ d / (L * L)) for o, _ in mine if np.linalg.norm(np.cross(o - p0, d)) < 1e-12 * L
                 and -1e-12 <= (o - p0) @ d <= L * L + 1e-12]
            s = sorted(s)
            assert s[0] == pytest.approx(0.0, abs=1e-12) and s[-1] == pytest.approx(1.0, abs=1e-12)
            assert max(np.diff(s)) * L <= spacing * r + 1e-12
