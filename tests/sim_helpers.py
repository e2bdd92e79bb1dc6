"""Load usdfrac's output into NVIDIA Newton 1.9 (CPU, through Warp) and simulate it: plain functions for the sim tests.

What Newton's USD importer (`ModelBuilder.add_usd`) does with the output, and what these helpers do about it:

- It reads the rigid bodies with their authored mass, centre of mass and inertia, the hull colliders and the
  PhysicsScene's gravity. It converts no units: it warns on `metersPerUnit != 1` ("not supported. Set
  metersPerUnit to 1.0 before import") and would simulate in stage units (centimetres for the samples), but its
  collision tolerances are absolute lengths meant in metres. So `load_prop` first converts the composed stage to
  SI in memory (`si_stage`: lengths, masses, inertias, gravity, joint frames and break limits rescaled), and the
  model is in metres, kilograms and seconds. In centimetres the contact manifold of a flat hull face on the ground
  plane degrades to a single point (see `si_stage`): the creature's feet rocked and it crept 1.04 mm in 1 s.
- It imports `PhysicsFixedJoint` but has no breakForce or breakTorque: its joints never break. `simulate` breaks
  a bond itself (turns its joint off) once the constraint wrench the solver applied to it passes the authored limit.
- Joint graphs: each bond carries MuJoCo's `MjcEqualityWeldAPI` (as MuJoCo's own USD exporter writes a weld), so
  the importer makes it a loop joint (`add_joint_fixed`, which also stops the two bodies colliding, as PhysX does
  for jointed bodies) between the fragments, each given a free joint, plus the weld row that SolverMuJoCo enforces
  with the bond's `mjc:solref`; `finalize` takes the model as it is. (Bare `PhysicsFixedJoint`s, as usdfrac wrote
  them before 0.8.0, became orphans that `finalize` refused, "joint(s) not belonging to any articulation", and
  SolverMuJoCo refused their bodies, "outside articulations and have no standalone joint to world".) So
  `load_prop` imports the bonds exactly as a user's `add_usd` does, and finds each by its path among the joints.
- Solver: XPBD. It integrates free rigid bodies in maximal coordinates, so fixed joints among them are plain
  constraints (a tree since 0.5.0: with a joint per bond the cycles overshot and flew apart at Newton's default
  relaxation, see collection.joint_tree); `Model.joint_enabled` turns a
  joint off mid-run; and it accumulates the constraint impulse of every joint. (Featherstone works in reduced
  coordinates, a tree with no loop closures, and does not support joint_enabled; SemiImplicit's joints and contacts
  are explicit penalty springs that need steps small enough for their stiffness.) Its public report,
  `ObservableKind.BODY_PARENT_F`, sums those impulses per child body; a fragment is the child of several bonds, so
  `bond_wrenches` reads the per-joint impulses before that sum.
- Or SolverMuJoCo (`simulate_in_mujoco`, MuJoCo's C solver or MuJoCo Warp): generalized coordinates, its own
  collisions, each bond the weld row the importer made with the authored `mjc:solref`; a weld is turned off once
  its constraint force or torque passes the bond's limit.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import warp as wp

VARIANT_SET = "fracture"
# The rest check (tests/test_sim.py, samples/rest_survey.py): a variant left on the ground this long stands whole
# when no bond breaks and no fragment moves further or faster than this.
REST_SECONDS = 1.0
MAX_REST_DISPLACEMENT = 1e-3  # m: no fragment moves more than 1 mm
MAX_REST_SPEED = 0.05  # m/s
# XPBD's iterations per step: Newton's default is 2, soft enough that the props sag and creep millimetres at rest
# (samples/rest_survey.py --newton-defaults); everything else is Newton's own setting.
ITERATIONS = 16


def open_variant(scene: str, prim_path: str, variant: str):
    """The scene with `variant` selected on `prim_path` (in the session layer: no file changes) and every other
    prop with a fracture variant set deactivated, so that one prop is simulated at a time."""
    from pxr import Usd

    stage = Usd.Stage.Open(str(scene))
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for prim in stage.Traverse():
            if prim.GetVariantSets().HasVariantSet(VARIANT_SET) and prim.GetPath() != prim_path:
                prim.SetActive(False)
        stage.GetPrimAtPath(prim_path).GetVariantSets().GetVariantSet(VARIANT_SET).SetVariantSelection(variant)
    return stage


@dataclass(frozen=True)
class Bond:
    """An authored breakable fixed joint, as the file says (lengths and forces in stage units)."""

    path: str
    body0: str
    body1: str
    pose0: tuple  # ((x, y, z), (qx, qy, qz, qw)): the joint frame in body0's frame
    pose1: tuple  # the same in body1's frame
    break_force: float
    break_torque: float


def read_bonds(stage, prim_path: str) -> list[Bond]:
    from pxr import Usd, UsdPhysics

    bonds = []
    for prim in Usd.PrimRange(stage.GetPrimAtPath(prim_path)):
        if not prim.IsA(UsdPhysics.FixedJoint):
            continue
        joint = UsdPhysics.FixedJoint(prim)
        body0, body1 = (str(rel.GetTargets()[0]) for rel in (joint.GetBody0Rel(), joint.GetBody1Rel()))
        poses = []
        for position, rotation in ((joint.GetLocalPos0Attr(), joint.GetLocalRot0Attr()),
                                   (joint.GetLocalPos1Attr(), joint.GetLocalRot1Attr())):
            q = rotation.Get()
            poses.append((tuple(position.Get()), (*q.GetImaginary(), q.GetReal())))
        bonds.append(Bond(str(prim.GetPath()), body0, body1, poses[0], poses[1],
                          float(joint.GetBreakForceAttr().Get()), float(joint.GetBreakTorqueAttr().Get())))
    return bonds


@dataclass
class Prop:
    """One prop's Newton model and what the tests read from it."""

    model: object  # newton.Model, in metres, kilograms and seconds (`si_stage`)
    bodies: np.ndarray  # the prop's rigid bodies: its fragments, or the intact object
    corners: np.ndarray  # (len(bodies), 8, 3) each body's collider bounding-box corners, in its body frame
    bonds: list[Bond]
    bond_joints: np.ndarray  # (len(bonds),) the Newton joint of each bond
    ball: int | None  # the ball's body, if any
    meters_per_unit: float  # of the model: 1
    gravity: np.ndarray  # as Newton read it from the PhysicsScene, model units / s^2


def si_stage(stage):
    """An in-memory copy of the composed `stage` (variant selections and deactivations applied) converted to SI:
    metersPerUnit = kilogramsPerUnit = 1, every length, mass, inertia, gravity, joint frame and break limit
    rescaled. Newton asks for this ("USD stages with non-unit linear units are not supported. Set metersPerUnit to
    1.0 before import") and converts nothing itself, and its collision tolerances are absolute lengths in metres:
    the contact-manifold code (newton/_src/geometry/multicontact.py) certifies a contact face flat to EPS = 1e-5
    and merges clipped vertices within 3.2e-3. Fed centimetres, the first is 1e-7 m, finer than float32 resolves
    at a prop 2.4 m from the origin (1.5e-5 cm), and a flat foot's hull on the ground plane often gets one contact
    point instead of four. The file itself is untouched."""
    from pxr import Gf, Usd, UsdGeom, UsdPhysics, Vt

    length, mass = UsdGeom.GetStageMetersPerUnit(stage), UsdPhysics.GetStageKilogramsPerUnit(stage)
    si = Usd.Stage.Open(stage.Flatten())
    UsdGeom.SetStageMetersPerUnit(si, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(si, 1.0)

    def scale(attribute, factor):
        value = attribute.Get() if attribute and attribute.HasAuthoredValue() else None
        if value is None:
            return
        if isinstance(value, Vt.Vec3fArray):
            attribute.Set(Vt.Vec3fArray.FromNumpy((np.asarray(value, dtype=np.float64) * factor).astype(np.float32)))
        else:
            attribute.Set(type(value)(value * factor))

    for prim in si.TraverseAll():
        if prim.IsA(UsdGeom.Xformable) and UsdGeom.Xformable(prim).GetOrderedXformOps():
            xformable = UsdGeom.Xformable(prim)
            matrix = Gf.Matrix4d(xformable.GetLocalTransformation())
            matrix.SetTranslateOnly(matrix.ExtractTranslation() * length)
            resets = xformable.GetResetXformStack()
            xformable.ClearXformOpOrder()
            xformable.MakeMatrixXform().Set(matrix)
            xformable.SetResetXformStack(resets)
        if prim.IsA(UsdGeom.PointBased):
            scale(UsdGeom.PointBased(prim).GetPointsAttr(), length)
        if prim.IsA(UsdGeom.Boundable):
            scale(UsdGeom.Boundable(prim).GetExtentAttr(), length)
        if prim.HasAPI(UsdPhysics.MassAPI):
            api = UsdPhysics.MassAPI(prim)
            scale(api.GetMassAttr(), mass)
            scale(api.GetCenterOfMassAttr(), length)
            scale(api.GetDiagonalInertiaAttr(), mass * length**2)
        if prim.IsA(UsdPhysics.Scene):
            scale(UsdPhysics.Scene(prim).GetGravityMagnitudeAttr(), length)
        if prim.IsA(UsdPhysics.Joint):
            joint = UsdPhysics.Joint(prim)
            scale(joint.GetLocalPos0Attr(), length)
            scale(joint.GetLocalPos1Attr(), length)
            scale(joint.GetBreakForceAttr(), mass * length)
            scale(joint.GetBreakTorqueAttr(), mass * length**2)
    return si


# The hit check (tests/test_sim.py, samples/rest_survey.py --hits): a steel ball, half the prop's narrower horizontal
# extent across and at most BALL_MAX_RADIUS (4-7 kg on the samples), dropped from just above it or thrown from the
# side at SIDE_HIT_HEIGHT of its height, where a hit bends it; simulated for BALL_SECONDS.
BALL_SECONDS = 0.25
BALL_SPEED = 5.0  # m/s at release: from above, a drop from about 1.3 m
BALL_DENSITY = 7800.0  # kg/m^3, steel
BALL_MAX_RADIUS = 0.06  # m
SIDE_HIT_HEIGHT = 0.85


def load_prop(stage, prim_path: str, *, ball_radius: float | None = None, ball_density: float = 7800.0,
              ball_speed: float = 5.0, ball_from: str = "above", mujoco: bool = False) -> tuple[Prop, object]:
    """Import the prop at `prim_path` (its variant already selected), converted to SI (`si_stage`), with Newton's
    USD importer (the bonds too: see the module docstring), stand it on a ground plane at its lowest collider point
    and, with `ball_radius` (in `stage`'s units), start a ball of `ball_density` (kg/m^3) moving at `ball_speed` (m/s):
    `ball_from` "above" just over its top centre, moving down; "side" just beside it along +x at
    SIDE_HIT_HEIGHT of its height, moving along -x. With `mujoco` the builder first registers SolverMuJoCo's
    attributes, so that the import reads the authored `mjc:` softness (`simulate_in_mujoco`). Returns the prop (in
    metres, kilograms and seconds) and its initial state."""
    import newton
    from pxr import UsdGeom, UsdPhysics

    if ball_radius is not None:
        ball_radius *= UsdGeom.GetStageMetersPerUnit(stage)
    stage = si_stage(stage)
    meters = UsdGeom.GetStageMetersPerUnit(stage)
    kilograms = UsdPhysics.GetStageKilogramsPerUnit(stage)
    up = "XYZ".index(UsdGeom.GetStageUpAxis(stage))
    builder = newton.ModelBuilder()
    if mujoco:
        newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
    builder.rigid_gap = 0.01 / meters  # contact detection distance: 1 cm (Newton's default is 0.1 m)
    bonds = read_bonds(stage, prim_path)
    builder.add_usd(stage, apply_up_axis_from_stage=True)
    label_body = {label: b for b, label in enumerate(builder.body_label)}
    bodies = np.array(sorted(b for label, b in label_body.items() if label == prim_path
                             or label.startswith(prim_path + "/")))
    lower, upper = collider_bounds(stage, prim_path)
    builder.add_ground_plane(height=float(lower[up]))
    corners = np.stack([_body_corners(stage, builder.body_label[b]) for b in bodies])
    # Jointed fragments do not collide (the importer's add_joint_fixed filters the pair), so the joints carry
    # compression too; the filter is fixed at finalize, so a pair whose joint broke stays filtered. Touching
    # fragments whose bond was folded into a cut (no joint of their own) collide like any bodies.
    label_joint = {label: j for j, label in enumerate(builder.joint_label)}
    bond_joints = [label_joint[bond.path] for bond in bonds]
    ball = None
    if ball_radius is not None:
        center = (lower + upper) / 2
        if ball_from == "above":
            center[up], direction = upper[up] + 1.05 * ball_radius, up
        else:
            across = next(k for k in range(3) if k != up)  # x in a Y-up or Z-up stage
            center[up] = lower[up] + SIDE_HIT_HEIGHT * (upper[up] - lower[up])
            center[across], direction = upper[across] + 1.05 * ball_radius, across
        ball = builder.add_body(xform=wp.transform(wp.vec3(*center), wp.quat_identity()), label="ball")
        density = ball_density * meters**3 / kilograms  # kg/m^3 -> stage mass unit / stage unit^3
        builder.add_shape_sphere(ball, radius=ball_radius, cfg=newton.ModelBuilder.ShapeConfig(density=density))
    model = builder.finalize(device="cpu")
    state = model.state()
    if ball is not None:
        body_qd = state.body_qd.numpy()
        body_qd[ball, direction] = -ball_speed / meters
        state.body_qd.assign(body_qd)
    prop = Prop(model, bodies, corners, bonds, np.array(bond_joints, dtype=int), ball, meters,
                np.asarray(model.gravity.numpy(), dtype=float).ravel()[:3])
    return prop, state


def ball_radius(scene: str, prim_path: str) -> float:
    """The hit check's ball radius for the prop at `prim_path`, in the scene's units: half its narrower horizontal
    extent (so it lands on the prop: it does not fit in the mug), at most BALL_MAX_RADIUS."""
    from pxr import UsdGeom

    stage = open_variant(scene, prim_path, "intact")
    lower, upper = collider_bounds(stage, prim_path)
    up = "XYZ".index(UsdGeom.GetStageUpAxis(stage))
    return min(float(np.min(np.delete(upper - lower, up)) / 2), BALL_MAX_RADIUS / UsdGeom.GetStageMetersPerUnit(stage))


def hit(scene: str, prim_path: str, variant: str, ball_from: str, *, stock: bool = False,
        engine: str = "xpbd") -> tuple[Prop, Run]:
    """The hit check on one variant: the ball from `ball_from` ("above" or "side"), simulated BALL_SECONDS with
    `engine`: "xpbd" (`simulate`), or "mujoco" or "mujoco-warp" (`simulate_in_mujoco`)."""
    prop, state = load_prop(open_variant(scene, prim_path, variant), prim_path,
                            ball_radius=ball_radius(scene, prim_path), ball_density=BALL_DENSITY,
                            ball_speed=BALL_SPEED, ball_from=ball_from, mujoco=engine != "xpbd")
    if engine == "xpbd":
        return prop, simulate(prop, state, BALL_SECONDS, stock=stock)
    return prop, simulate_in_mujoco(prop, state, BALL_SECONDS, warp=engine == "mujoco-warp")


def came_apart(run: Run) -> bool:
    """A hit broke bonds and moved fragments apart."""
    return bool(run.broken) and float(run.final_displacement.max()) > MAX_REST_DISPLACEMENT


def rests(run: Run) -> bool:
    """The rest check: no bond broke, and no fragment moved further or faster than the bars."""
    return run.max_displacement < MAX_REST_DISPLACEMENT and run.max_speed < MAX_REST_SPEED and not run.broken


@wp.kernel
def _joint_impulse_to_wrench(joint_impulse: wp.array[wp.spatial_vector], joint_enabled: wp.array[bool],
                             joint_type: wp.array[int], joint_child: wp.array[int], dt: float,
                             joint_wrench: wp.array[wp.spatial_vector]):
    """Drop-in for XPBD's convert_joint_impulse_to_parent_f (same arguments) that keeps one wrench per joint
    instead of summing them per child body."""
    tid = wp.tid()
    joint_wrench[tid] = joint_impulse[tid] * (1.0 / dt)


@contextmanager
def bond_wrenches(solver):
    """Observables whose `body_parent_f` holds, per JOINT, the wrench XPBD applied through it in the last step
    (world frame, torque about the child body's centre of mass), while the context is open.

    SolverXPBD accumulates every joint's constraint impulse (`joint_impulse`, one per joint) and its only public
    report, BODY_PARENT_F, sums them per child body with the kernel `convert_joint_impulse_to_parent_f`. Newton
    has no per-joint report, so for the duration this swaps that kernel in `newton`'s XPBD module for one with
    the same arguments that writes each joint's own wrench; the array is sized per joint. `test_sim` checks that
    summing these per child gives exactly Newton's own BODY_PARENT_F."""
    from newton._src.solvers.xpbd import solver_xpbd

    observables = solver.observables(kinds={solver.ObservableKind.BODY_PARENT_F})
    observables.body_parent_f = wp.zeros(solver.model.joint_count, dtype=wp.spatial_vector, device="cpu")
    stock = solver_xpbd.convert_joint_impulse_to_parent_f
    solver_xpbd.convert_joint_impulse_to_parent_f = _joint_impulse_to_wrench
    try:
        yield observables
    finally:
        solver_xpbd.convert_joint_impulse_to_parent_f = stock


def make_solver(model, *, iterations: int = ITERATIONS, stock: bool = False):
    """XPBD with Newton's own settings but `iterations`, or with `stock` all Newton's own (2 iterations): what a
    user who does not tune the solver gets."""
    import newton

    return newton.solvers.SolverXPBD(model) if stock else newton.solvers.SolverXPBD(model, iterations=iterations)


@dataclass
class Run:
    """What one simulation measured, in metres and seconds."""

    max_displacement: float  # the farthest any collider bounding-box corner of a prop body got from its start
    max_speed: float  # the largest speed of such a corner at any step
    broken: list[str]  # bond paths, in the order they broke
    peak_load: np.ndarray  # per bond: the largest max(|force| / breakForce, |torque| / breakTorque) while it held
    wall_time: float  # wall-clock seconds of the stepping loop
    final_displacement: np.ndarray  # per prop body: how far its centre of mass ended from where it started


class _Watch:
    """What `simulate` and `simulate_in_mujoco` measure over a run: how far and fast the prop's collider corners
    move, and each bond's load against its authored limits (a bond breaks in the step after its load passes 1).
    Made just before the stepping loop, whose wall-clock time it takes."""

    def __init__(self, prop: Prop, state):
        body_q = state.body_q.numpy()
        self.prop = prop
        self.start, self.start_com = _corner_positions(prop, body_q), _com_positions(prop, body_q)
        self.limits = np.array([[bond.break_force, bond.break_torque] for bond in prop.bonds]).reshape(-1, 2)
        self.holding = np.ones(len(prop.bonds), dtype=bool)
        self.peak = np.zeros(len(prop.bonds))
        self.broken = []
        self.max_displacement = self.max_speed = 0.0
        self.began = time.perf_counter()

    def moved(self, body_q: np.ndarray, body_qd: np.ndarray) -> None:
        displacement = np.linalg.norm(_corner_positions(self.prop, body_q) - self.start, axis=-1).max()
        self.max_displacement = max(self.max_displacement, float(displacement))
        self.max_speed = max(self.max_speed, float(_corner_speeds(self.prop, body_q, body_qd).max()))

    def breaking(self, force: np.ndarray, torque: np.ndarray) -> np.ndarray:
        """The holding bonds whose |force| / breakForce or |torque| / breakTorque passed 1 in this step: they
        break (the caller turns their joints off)."""
        load = (np.stack([force, torque], axis=1) / self.limits).max(axis=1)
        self.peak = np.where(self.holding, np.maximum(self.peak, load), self.peak)
        breaking = self.holding & (load > 1.0)
        self.holding &= ~breaking
        self.broken += [self.prop.bonds[k].path for k in np.flatnonzero(breaking)]
        return breaking

    def run(self, state) -> Run:
        wall = time.perf_counter() - self.began
        final = np.linalg.norm(_com_positions(self.prop, state.body_q.numpy()) - self.start_com, axis=1)
        m = self.prop.meters_per_unit
        return Run(self.max_displacement * m, self.max_speed * m, self.broken, self.peak, wall, final * m)


def simulate(prop: Prop, state, seconds: float, *, dt: float = 1.0 / 1200.0, iterations: int = ITERATIONS,
             stock: bool = False) -> Run:
    """Step XPBD for `seconds` and break a bond (turn its joint off) in the step after the wrench the solver
    applied through it passes its authored breakForce or breakTorque (torque taken about the joint's anchor)."""
    import newton

    model = prop.model
    solver = make_solver(model, iterations=iterations, stock=stock)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    following = model.state()
    watch = _Watch(prop, state)
    with bond_wrenches(solver) as observables:
        for _ in range(int(round(seconds / dt))):
            state.clear_forces()
            pipeline.collide(state, contacts)
            solver.step(state, following, None, contacts, dt, observables=observables)
            state, following = following, state
            body_q = state.body_q.numpy()
            watch.moved(body_q, state.body_qd.numpy())
            if not len(prop.bonds):
                continue
            wrench = observables.body_parent_f.numpy()[prop.bond_joints]
            breaking = watch.breaking(*_anchor_wrench(prop, body_q, wrench))
            if breaking.any():
                enabled = model.joint_enabled.numpy()
                enabled[prop.bond_joints[breaking]] = False
                model.joint_enabled.assign(enabled)
    return watch.run(state)


def simulate_in_mujoco(prop: Prop, state, seconds: float, *, dt: float = 1.0 / 1200.0, warp: bool = False) -> Run:
    """Step Newton's SolverMuJoCo (MuJoCo's C solver, or with `warp` MuJoCo Warp on the CPU; MuJoCo's own
    collisions, Newton's settings) for `seconds`, the prop loaded with `load_prop(..., mujoco=True)`, and break a
    bond (turn its weld off) in the step after the weld's constraint force or torque passes the authored
    breakForce or breakTorque: MuJoCo's welds do not break by themselves."""
    import mujoco
    import newton

    model = prop.model
    solver = newton.solvers.SolverMuJoCo(model, use_mujoco_cpu=not warp)
    # Each bond's weld row in MuJoCo, through Newton's equality constraint of the same label (the bond's path).
    labels = list(model.mujoco.equality_constraint_label)
    newton_eq = solver.mjc_eq_to_newton_eq.numpy()[0]
    weld_of_bond = {labels[e]: w for w, e in enumerate(newton_eq) if e >= 0}
    welds = np.array([weld_of_bond[bond.path] for bond in prop.bonds], dtype=int)
    enabled = model.mujoco.equality_constraint_enabled.numpy()
    control, following = model.control(), model.state()
    # MuJoCo steps joint coordinates: the ball's start velocity (load_prop sets body_qd) goes into its free joint.
    newton.eval_ik(model, state, state.joint_q, state.joint_qd)
    watch = _Watch(prop, state)
    for _ in range(int(round(seconds / dt))):
        state.clear_forces()
        solver.step(state, following, control, None, dt)
        state, following = following, state
        watch.moved(state.body_q.numpy(), state.body_qd.numpy())
        # A weld's six constraint rows: three of force at its anchor, three of torque (torquescale 1).
        kind, owner, force = _constraint_rows(solver, warp)
        rows = np.flatnonzero(kind == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
        wrench = np.zeros((solver.mj_model.neq, 6))
        for weld in np.unique(owner[rows]):
            wrench[weld] = force[rows[owner[rows] == weld]][:6]
        breaking = watch.breaking(np.linalg.norm(wrench[welds, :3], axis=1), np.linalg.norm(wrench[welds, 3:], axis=1))
        if breaking.any():
            enabled[newton_eq[welds[breaking]]] = False
            model.mujoco.equality_constraint_enabled.assign(enabled)
            solver.notify_model_changed(newton.ModelFlags.CONSTRAINT_PROPERTIES)
    # MuJoCo's C solver resets its state when an acceleration blows up, which would read as a calm run.
    blown = None if warp else solver.mj_data.warning[mujoco.mjtWarning.mjWARN_BADQACC]
    if blown is not None and blown.number:
        raise RuntimeError(f"MuJoCo went unstable (acceleration not finite at DOF {blown.lastinfo}) and reset its "
                           f"state {blown.number} time(s)")
    return watch.run(state)


def _constraint_rows(solver, warp: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MuJoCo's constraint rows of the last step (world 0): type, the id of what each row constrains, and force."""
    if not warp:
        data = solver.mj_data
        return data.efc_type[:data.nefc], data.efc_id[:data.nefc], data.efc_force[:data.nefc]
    data = solver.mjw_data
    count = int(data.nefc.numpy()[0])
    return (data.efc.type.numpy()[0, :count], data.efc.id.numpy()[0, :count], data.efc.force.numpy()[0, :count])


def _anchor_wrench(prop: Prop, body_q: np.ndarray, wrench: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|force| and |torque about the joint's anchor| of per-joint wrenches given about the child's centre of mass."""
    model = prop.model
    child = model.joint_child.numpy()[prop.bond_joints]
    pose = body_q[child]
    anchor_local = model.joint_X_c.numpy()[prop.bond_joints][:, :3]
    anchor = pose[:, :3] + _rotate(pose[:, 3:], anchor_local[:, None, :])[:, 0]
    com = pose[:, :3] + _rotate(pose[:, 3:], model.body_com.numpy()[child][:, None, :])[:, 0]
    force, torque = wrench[:, :3], wrench[:, 3:]
    torque_at_anchor = torque + np.cross(com - anchor, force)
    return np.linalg.norm(force, axis=1), np.linalg.norm(torque_at_anchor, axis=1)


def _collider_points(root, *, relative_to=None) -> np.ndarray:
    """All points of the collider meshes under `root`, in world space or in `relative_to`'s frame."""
    from pxr import Usd, UsdGeom, UsdPhysics

    cache = UsdGeom.XformCache()
    points = []
    for prim in Usd.PrimRange(root):
        if prim.HasAPI(UsdPhysics.CollisionAPI) and prim.IsA(UsdGeom.Mesh):
            local = np.asarray(UsdGeom.Mesh(prim).GetPointsAttr().Get(), dtype=np.float64)
            matrix = (cache.ComputeRelativeTransform(prim, relative_to)[0] if relative_to is not None
                      else cache.GetLocalToWorldTransform(prim))
            matrix = np.asarray(matrix, dtype=np.float64)  # row vectors: p' = p M
            points.append(local @ matrix[:3, :3] + matrix[3, :3])
    return np.concatenate(points)


def collider_bounds(stage, prim_path: str) -> tuple[np.ndarray, np.ndarray]:
    """World-space lower and upper corners of the colliders under `prim_path`."""
    points = _collider_points(stage.GetPrimAtPath(prim_path))
    return points.min(axis=0), points.max(axis=0)


def _body_corners(stage, body_path: str) -> np.ndarray:
    """The 8 corners of the body's colliders' bounding box, in the body's frame."""
    body = stage.GetPrimAtPath(body_path)
    points = _collider_points(body, relative_to=body)
    lo, hi = points.min(axis=0), points.max(axis=0)
    return np.array([[(lo, hi)[i >> k & 1][k] for k in range(3)] for i in range(8)])


def _rotate(quaternions: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """Rotate (n, m, 3) vectors by (n, 4) quaternions (x, y, z, w)."""
    q, w = quaternions[:, None, :3], quaternions[:, None, 3:]
    t = 2 * np.cross(q, vectors)
    return vectors + w * t + np.cross(q, t)


def _corner_positions(prop: Prop, body_q: np.ndarray) -> np.ndarray:
    pose = body_q[prop.bodies]
    return pose[:, None, :3] + _rotate(pose[:, 3:], prop.corners)


def _com_positions(prop: Prop, body_q: np.ndarray) -> np.ndarray:
    pose = body_q[prop.bodies]
    return pose[:, :3] + _rotate(pose[:, 3:], prop.model.body_com.numpy()[prop.bodies][:, None, :])[:, 0]


def _corner_speeds(prop: Prop, body_q: np.ndarray, body_qd: np.ndarray) -> np.ndarray:
    """Speeds of the bounding-box corners; body_qd is (velocity of the centre of mass, angular velocity), world."""
    velocity, omega = body_qd[prop.bodies, None, :3], body_qd[prop.bodies, None, 3:]
    arm = _corner_positions(prop, body_q) - _com_positions(prop, body_q)[:, None, :]
    return np.linalg.norm(velocity + np.cross(omega, arm), axis=-1)

