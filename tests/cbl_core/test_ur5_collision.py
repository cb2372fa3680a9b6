"""The analytic UR5 + pusher collision model (cbl_core.ur5_collision): obstacle and self
collision, the segment distance it relies on, and agreement with the simulator."""
import numpy as np
import pytest
import torch

from cbl_core import ur5_kinematics as kin
from cbl_core import ur5_model
from cbl_core.ur5_collision import Box, UR5CollisionModel, segment_distance
from cbl_core.ur5_model import CAPSULES, PUSHER_RADIUS, TCP_OFFSET
from actors.sapien_handles import entities, physx_bodies

PUSH = "CBL-CubePushDifficult-v0"
SIM_TASK = "CBL-CubePushSimple-v0"
# Chain order of the links that carry capsules; pusher_link is rigid on wrist_3 (tool0).
CHAIN = ("base_link", "shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link",
         "wrist_2_link", "wrist_3_link", "pusher_link")
FRAME_OF = {**{n: i for i, n in enumerate(CHAIN[:7])}, "pusher_link": 6}


@pytest.fixture(scope="module")
def model():
    return UR5CollisionModel()


@pytest.fixture(scope="module")
def obstacles():
    from actors.hap_spaces import task_space
    return {b.name: b for b in task_space(PUSH).obstacles}


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def urdf_link_frames(q):
    """Independent of the model: the URDF chain (joint origins, then Rz(q_i)) -> 7 frames."""
    frames = [np.eye(4)]
    for i, (xyz, rpy) in enumerate(ur5_model.joint_origins()):
        assert rpy[1] == 0 and rpy[2] == 0
        T = np.eye(4)
        T[:3, :3] = _rot_x(rpy[0]) @ _rot_z(q[i])
        T[:3, 3] = xyz
        frames.append(frames[-1] @ T)
    return np.stack(frames)


def capsule_endpoints(frames):
    """World endpoints (C, 2, 3), radii (C,), links (C,) of every capsule of CAPSULES."""
    ends, radii, links = [], [], []
    for c in CAPSULES:
        F = frames[FRAME_OF[c.link]]
        ends.append([F[:3, :3] @ np.asarray(c.p0, float) + F[:3, 3],
                     F[:3, :3] @ np.asarray(c.p1, float) + F[:3, 3]])
        radii.append(c.radius)
        links.append(c.link)
    return np.asarray(ends), np.asarray(radii), links


def self_overlaps(q):
    """(link a, link b, distance - (ra + rb)) of every capsule pair of links that are not
    joined by a joint (base and upper arm excepted: fixed 4 mm apart by the shoulder)."""
    ends, radii, links = capsule_endpoints(urdf_link_frames(q))
    out = []
    for a in range(len(links)):
        for b in range(a + 1, len(links)):
            ia, ib = CHAIN.index(links[a]), CHAIN.index(links[b])
            if abs(ia - ib) < 2 or {links[a], links[b]} == {"base_link", "upper_arm_link"}:
                continue
            d = segment_distance(ends[a, 0][None], ends[a, 1][None], ends[b, 0][None], ends[b, 1][None])[0]
            out.append((links[a], links[b], d - radii[a] - radii[b]))
    return out


def tcp_down_config(tcp, roll=0.0):
    """nearest_ik (from the rest pose) of the tool pointing down with its TCP at `tcp`."""
    from actors.demonstrator import R_DOWN
    from actors.ur5_agent import REST_QPOS
    R = _rot_x(roll) @ R_DOWN
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(tcp, float) - R @ TCP_OFFSET
    q, ok = kin.nearest_ik(T, REST_QPOS)
    assert ok, f"no IK for TCP {tcp}"
    F = kin.fk_matrix(q)
    np.testing.assert_allclose(F[:3, 3] + F[:3, :3] @ TCP_OFFSET, tcp, atol=1e-9)
    return q


# ----------------------------------------------------------------------------- model frames
def test_model_link_frames_are_the_urdf_frames(model):
    rng = np.random.default_rng(3)
    q = rng.uniform(kin.JOINT_LOWER, kin.JOINT_UPPER, (20, 6))
    F = model.link_frames(q)
    for n in range(len(q)):
        np.testing.assert_allclose(F[n], urdf_link_frames(q[n]), atol=1e-12)


def test_in_collision_is_clearance_or_self(model, obstacles):
    rng = np.random.default_rng(4)
    q = rng.uniform(kin.JOINT_LOWER, kin.JOINT_UPPER, (3000, 6))
    q[:, 2] = rng.uniform(-np.pi, np.pi, len(q))
    boxes = list(obstacles.values())
    clear = model.obstacle_clearance(q, boxes)
    expected = (clear < 0) | model.self_collision(q)
    # Only configurations on the boundary itself may differ by rounding.
    agree = (model.in_collision(q, boxes) == expected) | (np.abs(clear) < 1e-12)
    assert agree.all()
    assert 0.05 < expected.mean() < 0.95  # the sample exercises both answers


# ----------------------------------------------------------------------------- obstacles
def test_rest_configuration_is_free(model, obstacles):
    from actors.ur5_agent import REST_QPOS
    boxes = list(obstacles.values())
    assert not model.in_collision(REST_QPOS, boxes)[0]
    assert not model.self_collision(REST_QPOS)[0]
    assert model.obstacle_clearance(REST_QPOS, boxes)[0] > 0
    assert min(d for *_, d in self_overlaps(REST_QPOS)) > 0


def test_tcp_in_wall_or_table_collides_and_clear_pose_does_not(model, obstacles):
    from actors.tasks.cube_push_simple import WALL_FACE_Y
    boxes = list(obstacles.values())
    wall, table = obstacles["wall"], obstacles["table"]
    # Pusher tip sphere touching the wall face, then 2 cm further in.
    into_wall = tcp_down_config((0.45, WALL_FACE_Y + PUSHER_RADIUS - 0.02, 0.10))
    assert model.in_collision(into_wall, boxes)[0]
    assert model.obstacle_clearance(into_wall, [wall])[0] < -0.01
    below_table = tcp_down_config((0.45, 0.05, -0.01))  # TCP 1 cm below the table top
    assert model.in_collision(below_table, boxes)[0]
    assert model.obstacle_clearance(below_table, [table])[0] < -0.01
    free = tcp_down_config((0.45, WALL_FACE_Y + 0.10, 0.10))  # 10 cm above table, 10 from wall
    assert not model.in_collision(free, boxes)[0]
    assert model.obstacle_clearance(free, boxes)[0] > 0
    # The margin argument: the free pose is within 10 cm of the table.
    assert model.in_collision(free, boxes, margin=0.10)[0]


def test_box_distance():
    b = Box("b", (1.0, 0.0, 0.0), (0.1, 0.2, 0.3), _rot_z(np.pi / 2))
    pts = np.array([[1.0, 0.0, 0.0], [1.0, 0.5, 0.0], [1.5, 0.0, 0.0], [1.0, 0.0, -0.5]])
    # Rotated by 90 deg about z: the 0.2 half extent lies along world x.
    np.testing.assert_allclose(b.distance(pts), [0.0, 0.4, 0.3, 0.2], atol=1e-12)


# ----------------------------------------------------------------------------- self
def test_folded_elbow_is_self_collision(model):
    for elbow in (3.0, -3.0):
        q = np.array([0.0, -1.2, elbow, 0.0, 1.57, 0.0])
        assert model.self_collision(q)[0]
        overlaps = [o for o in self_overlaps(q) if o[2] < 0]
        assert overlaps, "the model reports a self collision no capsule pair shows"
        assert any("upper_arm_link" in o[:2] for o in overlaps)


def test_self_collision_agrees_with_capsule_distances(model):
    rng = np.random.default_rng(5)
    q = rng.uniform(kin.JOINT_LOWER, kin.JOINT_UPPER, (400, 6))
    hit = model.self_collision(q)
    assert 0.05 < hit.mean() < 0.6
    pusher_into_arm = 0
    for qi, h in zip(q, hit):
        overlaps = self_overlaps(qi)
        worst = min(d for *_, d in overlaps)
        if abs(worst) < 1e-9:
            continue  # exactly touching: either answer is right
        assert h == (worst < 0), (qi, worst)
        pusher_into_arm += any(d < 0 and "pusher_link" in (a, b) and
                               {a, b} & {"upper_arm_link", "shoulder_link", "base_link"}
                               for a, b, d in overlaps)
    assert pusher_into_arm > 0, "no folded configuration put the pusher into the arm or base"


# ----------------------------------------------------------------------------- segment distance
def _brute_segment_distance(p0, p1, q0, q1, n=4001):
    """Dense samples along p, each with its exact closest point on q."""
    s = np.linspace(0.0, 1.0, n)
    P = p0 + (p1 - p0) * s[:, None]
    d2 = q1 - q0
    e = d2 @ d2
    t = np.clip((P - q0) @ d2 / e, 0, 1) if e > 0 else np.zeros(n)
    return np.min(np.linalg.norm(P - (q0 + d2 * t[:, None]), axis=1))


def _random_segments(rng, kinds):
    out = []
    for kind in kinds:
        p0, p1, q0, q1 = rng.uniform(-1, 1, (4, 3))
        if kind == "parallel":
            q1 = q0 + (p1 - p0) * rng.uniform(-1.5, 1.5)
        elif kind == "collinear":
            q0 = p0 + (p1 - p0) * rng.uniform(-1, 2)
            q1 = p0 + (p1 - p0) * rng.uniform(-1, 2)
        elif kind == "crossing":
            m = p0 + (p1 - p0) * rng.uniform(0, 1)
            q1 = m + (m - q0) * rng.uniform(0.1, 1)
        elif kind == "p_point":
            p1 = p0.copy()
        elif kind == "q_point":
            q1 = q0.copy()
        elif kind == "both_points":
            p1, q1 = p0.copy(), q0.copy()
        elif kind == "tiny":
            p1 = p0 + rng.normal(size=3) * 1e-7
        out.append((p0, p1, q0, q1))
    return np.asarray(out)


def _check_segments(segs, symmetric=False):
    got = segment_distance(segs[:, 0], segs[:, 1], segs[:, 2], segs[:, 3])
    want = np.array([_brute_segment_distance(*s) for s in segs])
    # The sampled minimum can only overestimate the true one (segments shorter than 1e-6
    # count as points).
    assert np.all(got <= want + 1e-6), np.max(got - want)
    np.testing.assert_allclose(got, want, atol=1e-3)
    if symmetric:  # the same with the two segments swapped
        swapped = segment_distance(segs[:, 2], segs[:, 3], segs[:, 0], segs[:, 1])
        np.testing.assert_allclose(swapped, want, atol=1e-3)


def test_segment_distance_matches_brute_force():
    rng = np.random.default_rng(6)
    kinds = (["generic"] * 700 + ["parallel"] * 100 + ["collinear"] * 50 + ["crossing"] * 50
             + ["p_point"] * 40 + ["both_points"] * 30 + ["tiny"] * 30)
    segs = _random_segments(rng, kinds)
    assert len(segs) == 1000
    _check_segments(segs)
    # Exact values of a few hand-made cases.
    a = lambda *v: np.array([v], float)  # noqa: E731
    assert segment_distance(a(0, 0, 0), a(1, 0, 0), a(0, 1, 0), a(1, 1, 0))[0] == pytest.approx(1.0)
    assert segment_distance(a(0, 0, 0), a(1, 0, 0), a(2, 1, 0), a(3, 1, 0))[0] == pytest.approx(np.sqrt(2))
    assert segment_distance(a(0, 0, 0), a(0, 0, 0), a(0, 0, 0), a(0, 0, 0))[0] == 0.0


def test_segment_distance_second_segment_a_point():
    a = lambda *v: np.array([v], float)  # noqa: E731
    assert segment_distance(a(0, 0, 0), a(1, 0, 0), a(0.5, 1, 0), a(0.5, 1, 0))[0] == pytest.approx(1.0)
    segs = _random_segments(np.random.default_rng(7), ["q_point"] * 100 + ["p_point"] * 100)
    _check_segments(segs, symmetric=True)


# ----------------------------------------------------------------------------- simulator
def _quat_matrix(q):
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _pose_matrix(p, q):
    T = np.eye(4)
    T[:3, :3] = _quat_matrix(q)
    T[:3, 3] = np.asarray(p, float)
    return T


@pytest.fixture(scope="module")
def sim(make_cbl_env):
    env = make_cbl_env(SIM_TASK, "pd_joint_pos")
    env.reset(seed=0)
    return env.unwrapped


def _set_q(sim, q):
    robot = sim.agent.robot
    qt = torch.as_tensor(np.asarray(q)[None], dtype=torch.float32)
    robot.set_qpos(qt)
    robot.set_qvel(torch.zeros_like(qt))
    robot.set_joint_drive_targets(qt, robot.get_active_joints())
    return qt[0].numpy().astype(np.float64)  # exactly what the simulator holds


def test_model_capsules_are_the_sim_collision_shapes(sim, model):
    """The same geometry: every sim collision shape of the robot is a capsule of CAPSULES,
    in the same place in the world, for random configurations."""
    import sapien
    robot = sim.agent.robot
    rng = np.random.default_rng(8)
    for _ in range(5):
        q = _set_q(sim, rng.uniform(kin.JOINT_LOWER, kin.JOINT_UPPER))
        frames = model.link_frames(q[None])[0]
        want = {}
        for c in CAPSULES:
            F = frames[FRAME_OF[c.link]]
            ends = sorted(tuple(np.round(F[:3, :3] @ np.asarray(p, float) + F[:3, 3], 5)) for p in (c.p0, c.p1))
            want.setdefault(c.link, []).append((ends, c.radius))
        got = {}
        for link in robot.get_links():
            L = _pose_matrix(link.pose.p[0].numpy(), link.pose.q[0].numpy())
            for shape in entities(link)[0].get_collision_shapes():
                assert isinstance(shape, sapien.physx.PhysxCollisionShapeCapsule), (link.name, shape)
                S = L @ _pose_matrix(shape.local_pose.p, shape.local_pose.q)
                ends = [S[:3, :3] @ np.array([sgn * shape.half_length, 0, 0]) + S[:3, 3] for sgn in (-1, 1)]
                got.setdefault(link.name, []).append((ends, shape.radius))
        assert set(got) == set(want)
        for name in want:
            assert len(got[name]) == len(want[name]), name
            for ends_w, r_w in want[name]:
                match = [r for e, r in got[name]
                         if min(max(np.linalg.norm(np.subtract(e[0], ends_w[0])), np.linalg.norm(np.subtract(e[1], ends_w[1]))),
                                max(np.linalg.norm(np.subtract(e[1], ends_w[0])), np.linalg.norm(np.subtract(e[0], ends_w[1])))) < 1e-4]
                assert len(match) == 1, (name, ends_w)
                assert match[0] == pytest.approx(r_w, abs=1e-6)


def test_task_space_obstacles_are_the_sim_boxes(sim):
    import sapien
    from actors.hap_spaces import task_space
    boxes = {b.name: b for b in task_space(SIM_TASK).obstacles}
    for name, actor in (("wall", sim.wall), ("table", sim.table)):
        shapes = entities(actor)[0].find_component_by_type(sapien.physx.PhysxRigidBaseComponent).get_collision_shapes()
        assert len(shapes) == 1 and isinstance(shapes[0], sapien.physx.PhysxCollisionShapeBox)
        pose = actor.pose
        np.testing.assert_allclose(pose.p[0].numpy() + shapes[0].local_pose.p, boxes[name].centre, atol=1e-6)
        np.testing.assert_allclose(_quat_matrix(pose.q[0].numpy()), boxes[name].rot, atol=1e-6)
        np.testing.assert_allclose(shapes[0].half_size, boxes[name].half, atol=1e-6)


def _sim_separation(sim, bodies):
    """Smallest contact separation between robot links (not base_link) and bodies."""
    best = np.inf
    for c in sim.scene.px.get_contacts():
        b0, b1 = c.bodies
        if (b0 in sim._robot_components and b1 in bodies) or (b1 in sim._robot_components and b0 in bodies):
            best = min([best] + [p.separation for p in c.points])
    return best


def test_obstacle_contact_agrees_with_sim(sim, model):
    from actors.hap_spaces import task_space
    boxes = {b.name: b for b in task_space(SIM_TASK).obstacles}
    bodies = {"wall": set(physx_bodies(sim.wall)), "table": set(physx_bodies(sim.table))}
    rng = np.random.default_rng(9)
    n = {"clear": 0, "penetrating": 0}
    for _ in range(60):
        tcp = rng.uniform([0.3, -0.14, -0.03], [0.7, -0.02, 0.22])
        try:
            q = tcp_down_config(tcp, roll=rng.uniform(-0.7, 0.7))
        except AssertionError:
            continue
        q = _set_q(sim, q)
        sim.scene.step()  # one physics step: PhysX collects contacts at these poses
        for name in ("wall", "table"):
            clear = model.obstacle_clearance(q, [boxes[name]])[0]
            sep = _sim_separation(sim, bodies[name])
            if clear > 0.01:
                n["clear"] += 1
                assert sep > 0, (name, q, clear, sep)
            elif clear < -0.01:
                n["penetrating"] += 1
                assert sep < 0, (name, q, clear, sep)
            if np.isfinite(sep) and sep > 0:
                assert clear <= sep + 2e-3, (name, q, clear, sep)  # the model is conservative
    assert n["clear"] >= 10 and n["penetrating"] >= 10, n
