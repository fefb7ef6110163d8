"""Physics hold test: does a hand pose keep the object when the object's weight pulls every way?

Protocol (MuJoCo C, one scene per hand and object, grasps run one after another):

1. The object is a free body whose collision shape is its CoACD convex decomposition
   (:mod:`jaxgws.hands.decompose`); its mass is ``density`` x the mesh volume, its centre of mass
   and inertia those of the solid mesh. It starts at rest in the mesh frame.
2. The hand's MJCF world frame is mounted on a mocap body at the wrist pose (``wrist_quat`` maps
   the hand frame to the object frame) and its joints start at the pose's values. The position
   actuators' targets close the hand past the contacts: the joint change (damped least squares on
   the contact geoms' Jacobians) that would move each contact geom within reach to ``squeeze``
   metres beyond its nearest point of the object (MuJoCo's ``mj_geomDistance``), along the
   inward normal there. The targets ramp from the pose to the squeeze over the first half of the
   settle time (a jump would swing the underdamped servos into the object).
3. Every contact has sliding friction ``friction`` (the hand's torsional and rolling coefficients
   stay as its file sets them); elliptic cones, ``impratio``, the implicit-fast integrator at
   ``timestep``. No gravity acts on the hand (its actuators hold it); the object's weight is a force
   ``m * gravity`` at its centre of mass.
4. ``settle_s`` seconds of squeeze without weight, then, from that state, the weight along +x, -x,
   +y, -y, +z, -z in turn (each run from the settled state) for ``hold_s`` seconds.
5. The grasp holds when in every direction the centre of mass stays within ``max_shift_m`` of where
   the squeeze left it and the object turns less than ``max_turn_deg`` from there (``settle_shift_m``
   reports how far the squeeze itself moved it). A run stops once both limits are
   exceeded, so values past the limits are lower bounds.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from jaxgws.geometry.mesh import ObjectMesh, load_mesh
from jaxgws.hands.decompose import ConvexPieces, DecomposeOptions, decompose

HAND_PREFIX = "hand/"
DIRECTIONS = np.array(
    [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=np.float64
)  # the weight's direction in each run, object frame
_CHECK_EVERY_S = 0.05  # how often a run samples the object's pose
_REACH_M = 0.05  # contact geoms farther than this from the object are not squeezed
_DAMPING = 1e-4  # damped least squares (m^2 per rad^2): joints the contacts barely move stay


class HoldOptions(NamedTuple):
    """The hold test's protocol (see the module docstring).

    Attributes:
      timestep: MuJoCo step (s).
      friction: sliding friction coefficient of every contact.
      density: object density (kg/m^3) that turns the mesh volume into a mass.
      squeeze: how far past the object's surface (m) the actuator targets press each contact geom.
      settle_s: squeeze time before any weight acts (s).
      hold_s: time the weight pulls along each direction (s).
      gravity: magnitude of the weight's acceleration (m/s^2).
      impratio: MuJoCo's ratio of frictional to normal constraint impedance.
      max_shift_m: largest centre-of-mass travel of a grasp that holds (m).
      max_turn_deg: largest rotation of a grasp that holds (degrees).
      decomposition: CoACD settings of the object's convex pieces.
      cache_dir: folder of cached decompositions (None: the default, see decompose.py).
    """

    timestep: float = 0.002
    friction: float = 0.5
    density: float = 1000.0
    squeeze: float = 0.01
    settle_s: float = 0.25
    hold_s: float = 1.0
    gravity: float = 9.81
    impratio: float = 10.0
    max_shift_m: float = 0.02
    max_turn_deg: float = 15.0
    decomposition: DecomposeOptions = DecomposeOptions()
    cache_dir: str | None = None


class HoldResult(NamedTuple):
    """Outcome of :func:`hold_test` for ``B`` grasps, directions in the order of ``DIRECTIONS``.

    Attributes:
      holds: ``(B,)`` bool, every direction within both limits.
      shift_m: ``(B, 6)`` largest centre-of-mass travel from the settled pose during each run (m).
      turn_deg: ``(B, 6)`` largest rotation from the settled pose during each run (degrees).
      settle_shift_m: ``(B,)`` centre-of-mass travel during the squeeze, before any weight (m).
    """

    holds: np.ndarray
    shift_m: np.ndarray
    turn_deg: np.ndarray
    settle_shift_m: np.ndarray


class HoldScene(NamedTuple):
    """A compiled hand-and-object MuJoCo scene, reusable across grasps.

    Attributes:
      model: the ``mujoco.MjModel``.
      object_body: body id of the object.
      object_qpos: ``(7,)`` qpos addresses of the object's free joint.
      joint_qpos: ``(J,)`` qpos addresses of the hand's joints, in the hand's joint order.
      joint_ctrl: ``(J,)`` actuator id driving each joint, -1 where none does.
      joint_dof: ``(J,)`` dof addresses of the hand's joints.
      contact_geoms: ``(n,)`` geom ids of the hand's contact geoms.
      object_geoms: ``(K,)`` geom ids of the object's convex pieces.
      mass: object mass (kg).
      com: ``(3,)`` object centre of mass in the object frame (m).
    """

    model: Any
    object_body: int
    object_qpos: np.ndarray
    joint_qpos: np.ndarray
    joint_ctrl: np.ndarray
    joint_dof: np.ndarray
    contact_geoms: np.ndarray
    object_geoms: np.ndarray
    mass: float
    com: np.ndarray


def _check_options(options: HoldOptions) -> None:
    if not isinstance(options, HoldOptions):
        raise TypeError(f"options must be a HoldOptions, got {type(options).__name__}")
    for name in ("timestep", "friction", "density", "hold_s", "impratio", "max_shift_m"):
        value = getattr(options, name)
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"options.{name} must be a finite number > 0, got {value}")
    for name in ("squeeze", "settle_s", "gravity"):
        value = getattr(options, name)
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"options.{name} must be a finite number >= 0, got {value}")
    if not 0 < options.max_turn_deg <= 180:
        raise ValueError(f"options.max_turn_deg must be in (0, 180], got {options.max_turn_deg}")


def _object_body(spec: Any, mesh: ObjectMesh, pieces: ConvexPieces, options: HoldOptions):
    """Add the object (free body, one mesh geom per convex piece); returns (mass, com)."""
    import mujoco

    props = mesh.trimesh.mass_properties  # unit density: mass = volume, inertia per unit density
    volume = float(props["mass"])
    if not volume > 0:
        raise ValueError(f"{mesh.name}: the mesh encloses no volume (is it closed?)")
    mass = options.density * volume
    com = np.asarray(props["center_mass"], dtype=np.float64)
    inertia = options.density * np.asarray(props["inertia"], dtype=np.float64)
    body = spec.worldbody.add_body(name="object", explicitinertial=True, mass=mass, ipos=com)
    body.fullinertia = [inertia[0, 0], inertia[1, 1], inertia[2, 2]] + [
        inertia[0, 1],
        inertia[0, 2],
        inertia[1, 2],
    ]
    body.add_freejoint(name="object")
    for k, (v, f) in enumerate(zip(pieces.vertices, pieces.faces, strict=True)):
        spec.add_mesh(name=f"object_piece{k}", uservert=v.ravel(), userface=f.ravel())
        body.add_geom(
            name=f"object_piece{k}",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=f"object_piece{k}",
            friction=[options.friction, 0.0, 0.0],  # contacts take the hand's torsion/rolling
            condim=3,
            density=0.0,
            rgba=[0.3, 0.6, 0.9, 1.0],
        )
    return mass, com


def _mount_hand(spec: Any, xml_path: str, friction: float) -> None:
    """Attach the hand file's bodies, its world frame on a mocap body named ``wrist``."""
    import mujoco

    hand = mujoco.MjSpec.from_file(xml_path)
    roots = list(hand.worldbody.bodies)
    if not roots:
        raise ValueError(f"{xml_path}: the hand file has no body")
    wrist = spec.worldbody.add_body(name="wrist", mocap=True)
    frame = wrist.add_frame()
    for root in roots:
        frame.attach_body(root, HAND_PREFIX, "")
    for geom in wrist.find_all(mujoco.mjtObj.mjOBJ_GEOM):
        geom.friction[0] = friction


def _joint_ctrl(model: Any, joint_ids: np.ndarray) -> np.ndarray:
    """Actuator id acting on each joint (first one found), -1 where none."""
    import mujoco

    ctrl = np.full(len(joint_ids), -1, dtype=np.int64)
    for a in range(model.nu):
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            continue
        hit = np.nonzero(joint_ids == model.actuator_trnid[a, 0])[0]
        if len(hit) and ctrl[hit[0]] < 0:
            ctrl[hit[0]] = a
    return ctrl


def build_scene(hand: Any, mesh: ObjectMesh | str, options: HoldOptions | None = None) -> HoldScene:
    """Compile the hold scene of ``hand`` (a :class:`jaxgws.hands.Hand`) and ``mesh``."""
    import mujoco

    options = HoldOptions() if options is None else options
    _check_options(options)
    if not isinstance(mesh, ObjectMesh):
        mesh = load_mesh(mesh)
    pieces = decompose(mesh, options.decomposition, cache_dir=options.cache_dir)
    spec = mujoco.MjSpec()
    spec.option.timestep = options.timestep
    spec.option.gravity = [0.0, 0.0, 0.0]
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = options.impratio
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    mass, com = _object_body(spec, mesh, pieces, options)
    _mount_hand(spec, hand.xml_path, options.friction)
    model = spec.compile()
    joint_ids = np.array(
        [model.joint(HAND_PREFIX + name).id for name in hand.joint_names], dtype=np.int64
    )
    body = model.body("object").id
    contacts = [model.geom(HAND_PREFIX + name).id for name in hand.contact_names]
    return HoldScene(
        model=model,
        object_body=body,
        object_qpos=model.jnt_qposadr[model.body_jntadr[body]] + np.arange(7),
        joint_qpos=model.jnt_qposadr[joint_ids],
        joint_ctrl=_joint_ctrl(model, joint_ids),
        joint_dof=model.jnt_dofadr[joint_ids],
        contact_geoms=np.array(contacts, dtype=np.int64),
        object_geoms=np.nonzero(model.geom_bodyid == body)[0],
        mass=mass,
        com=com,
    )


def _nearest_on_object(scene: HoldScene, data: Any, geom: int) -> tuple[float, np.ndarray]:
    """(signed distance, ``(6,)`` segment hand point -> object point) of a geom to the object."""
    import mujoco

    best, segment = np.inf, np.zeros(6)
    for piece in scene.object_geoms:
        fromto = np.zeros(6)
        dist = mujoco.mj_geomDistance(scene.model, data, geom, piece, _REACH_M, fromto)
        if dist < best:
            best, segment = dist, fromto
    return best, segment


def inward(dist: float, segment: np.ndarray, com: np.ndarray) -> np.ndarray:
    """Unit direction into the object at a hand geom, from ``mj_geomDistance``'s result.

    The segment runs hand -> object while the geoms are apart and object surface -> out of the
    object while they overlap: signed by the distance it is the inward normal either way. Only
    when the geoms just touch (no segment) does it fall back to the direction of the com.
    """
    towards = np.sign(dist) * (segment[3:] - segment[:3])
    if abs(dist) <= 1e-6 or np.linalg.norm(towards) < 1e-9:
        towards = com - segment[:3]
    return towards / max(np.linalg.norm(towards), 1e-12)


def ramp_schedule(settle_steps: int, chunk: int = 5) -> list[tuple[float, int]]:
    """``(fraction of the squeeze, steps)`` pieces of the settle: the targets move from the pose
    to the squeeze in ``chunk``-step increments over the first half, then stay there."""
    ramp = settle_steps // (2 * chunk)
    pieces = [(k / ramp, chunk) for k in range(1, ramp + 1)]
    rest = settle_steps - ramp * chunk
    return pieces + ([(1.0, rest)] if rest or not pieces else [])


def _squeeze_targets(scene: HoldScene, data: Any, joints: np.ndarray, depth: float) -> np.ndarray:
    """Joint targets moving each contact geom ``depth`` past the object surface (damped LSQ)."""
    import mujoco

    rows, goals = [], []
    jacp = np.zeros((3, scene.model.nv))
    for geom in scene.contact_geoms:
        dist, seg = _nearest_on_object(scene, data, geom)
        if dist >= _REACH_M:  # nothing to press on within reach
            continue
        towards = inward(dist, seg, data.xipos[scene.object_body])
        mujoco.mj_jac(scene.model, data, jacp, None, seg[:3], scene.model.geom_bodyid[geom])
        rows.append(jacp[:, scene.joint_dof].copy())
        goals.append((max(dist, 0.0) + depth) * towards)
    if not rows:
        return joints.copy()
    jac, goal = np.concatenate(rows), np.concatenate(goals)
    step = np.linalg.solve(jac.T @ jac + _DAMPING * np.eye(len(joints)), jac.T @ goal)
    low, high = scene.model.jnt_range[scene.model.dof_jntid[scene.joint_dof]].T
    return np.clip(joints + step, low, high)


def _turn_deg(quat: np.ndarray) -> float:
    """Rotation angle (degrees) of a unit quaternion w, x, y, z."""
    return float(np.degrees(2.0 * np.arctan2(np.linalg.norm(quat[1:]), abs(quat[0]))))


def _run_direction(scene: HoldScene, data: Any, start: Any, force: np.ndarray, opts: HoldOptions):
    """From state ``start``, push the object with ``force`` for ``hold_s``; (max shift, max turn)
    relative to the object's pose in ``start``."""
    import mujoco

    mujoco.mj_setState(scene.model, data, start, mujoco.mjtState.mjSTATE_INTEGRATION)
    mujoco.mj_kinematics(scene.model, data)
    com0 = data.xipos[scene.object_body].copy()
    inverse = np.array(data.xquat[scene.object_body]) * [1, -1, -1, -1]
    data.xfrc_applied[scene.object_body, :3] = force
    steps = max(1, round(_CHECK_EVERY_S / opts.timestep))
    shift = turn = 0.0
    relative = np.zeros(4)
    for _ in range(max(1, round(opts.hold_s / (steps * opts.timestep)))):
        mujoco.mj_step(scene.model, data, nstep=steps)
        shift = max(shift, float(np.linalg.norm(data.xipos[scene.object_body] - com0)))
        mujoco.mju_mulQuat(relative, data.xquat[scene.object_body], inverse)
        turn = max(turn, _turn_deg(relative))
        if shift >= opts.max_shift_m and turn >= opts.max_turn_deg:
            break
    return shift, turn


def _settle(scene: HoldScene, data: Any, pose: tuple, opts: HoldOptions) -> np.ndarray:
    """Place object and hand for one grasp, squeeze for ``settle_s``; returns the state."""
    import mujoco

    wrist_pos, wrist_quat, joints = pose
    mujoco.mj_resetData(scene.model, data)
    data.qpos[scene.object_qpos] = [0, 0, 0, 1, 0, 0, 0]
    data.mocap_pos[0] = wrist_pos
    data.mocap_quat[0] = wrist_quat / np.linalg.norm(wrist_quat)
    data.qpos[scene.joint_qpos] = joints
    mujoco.mj_forward(scene.model, data)
    driven = scene.joint_ctrl >= 0
    targets = _squeeze_targets(scene, data, joints, opts.squeeze)
    settle_steps = round(opts.settle_s / opts.timestep)
    # The targets move from the pose to the squeeze over the first half of the settle time: a jump
    # would swing the fingers (underdamped servos) into the object and knock it before all touch.
    for share, steps in ramp_schedule(settle_steps):
        data.ctrl[scene.joint_ctrl[driven]] = (joints + (targets - joints) * share)[driven]
        if steps:
            mujoco.mj_step(scene.model, data, nstep=steps)
    kind = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(scene.model, kind))
    mujoco.mj_getState(scene.model, data, state, kind)
    return state


def _poses(hand: Any, poses: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flatten and check a HandPose into (B, 3), (B, 4), (B, J) float64 arrays."""
    j = len(hand.joint_names)
    arrays = []
    for name, size in (("wrist_pos", 3), ("wrist_quat", 4), ("joints", j)):
        a = np.asarray(getattr(poses, name), dtype=np.float64)
        if a.ndim == 0 or a.shape[-1] != size:
            raise ValueError(f"poses.{name} must have shape (..., {size}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"poses.{name} contains NaN or inf")
        arrays.append(a.reshape(-1, size))
    if len({len(a) for a in arrays}) != 1:
        raise ValueError("poses.wrist_pos, wrist_quat and joints must share their batch shape")
    if np.any(np.linalg.norm(arrays[1], axis=-1) < 1e-9):
        raise ValueError("poses.wrist_quat has a zero quaternion")
    return arrays[0], arrays[1], arrays[2]


def hold_test(
    hand: Any, mesh: ObjectMesh | str, poses: Any, options: HoldOptions | None = None
) -> HoldResult:
    """Run the hold test (module docstring) on each grasp of ``poses`` (a ``HandPose``, batch ``B``).

    Args:
      hand: a :class:`jaxgws.hands.Hand` (its ``xml_path``, joint names, ranges, open pose).
      mesh: the object, an :class:`~jaxgws.geometry.mesh.ObjectMesh` or anything ``load_mesh`` accepts.
      poses: wrist poses (object frame) and joint values, leading batch shape ``(...)`` flattened.
      options: the protocol; default ``HoldOptions()``.

    Returns:
      :class:`HoldResult` with ``B = prod(batch shape)`` rows.
    """
    import mujoco

    options = HoldOptions() if options is None else options
    pos, quat, joints = _poses(hand, poses)
    scene = build_scene(hand, mesh, options)
    data = mujoco.MjData(scene.model)
    shift = np.zeros((len(pos), len(DIRECTIONS)))
    turn = np.zeros_like(shift)
    settle = np.zeros(len(pos))
    weight = scene.mass * options.gravity
    for b in range(len(pos)):
        start = _settle(scene, data, (pos[b], quat[b], joints[b]), options)
        settle[b] = np.linalg.norm(data.xipos[scene.object_body] - scene.com)
        for k, direction in enumerate(DIRECTIONS):
            shift[b, k], turn[b, k] = _run_direction(
                scene, data, start, weight * direction, options
            )
    holds = np.all((shift < options.max_shift_m) & (turn < options.max_turn_deg), axis=1)
    return HoldResult(holds=holds, shift_m=shift, turn_deg=turn, settle_shift_m=settle)
