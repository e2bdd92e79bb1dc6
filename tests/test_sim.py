"""The output in a real physics engine: NVIDIA Newton 1.9 on CPU (through Warp) loads every fractured sample prop.

Each seed variant, with its bond joints, on a ground plane under the authored PhysicsScene, stands whole and still
for 1 s; so does the intact variant; a heavy ball dropped on a prop breaks bonds through their authored break
limits. Newton imports fixed joints but ignores physics:breakForce and physics:breakTorque, so the harness
(tests/sim_helpers.py) breaks a bond itself when the constraint wrench the solver applied to it passes the limit
read from the file. Needs the `sim` extra, which `make test` installs; skipped (with the reason) without it.
"""
import warnings

import numpy as np
import pytest

pytest.importorskip("newton", reason="NVIDIA Newton is not installed: pip install -e '.[sim]' (make test does)")

import usd_helpers  # noqa: F401,E402  (puts samples/ on sys.path)
import sim_helpers  # noqa: E402
from sim_helpers import (BALL_DENSITY, BALL_SECONDS, BALL_SPEED, MAX_REST_DISPLACEMENT, MAX_REST_SPEED,  # noqa: E402
                         REST_SECONDS)

PROPS = ("Hourglass", "Table", "Mug", "Creature")
SEEDS = (0, 1)


@pytest.fixture(scope="module")
def fractured(tmp_path_factory):
    """The sample props as `make demo` builds them, fractured with seeds 0 and 1 and a PhysicsScene, grouped by
    the default clustering (`physics`: seed 0 from `volume-impacts`, seed 1 from `impacts`)."""
    import usdfrac
    from build_samples import build_scene

    folder = tmp_path_factory.mktemp("sim")
    scene = build_scene(folder / "props.usda", seeds=SEEDS)
    output = folder / "props.fractured.usda"
    # two jobs: the bytes do not depend on them
    report = usdfrac.process(str(scene), output=str(output), physics_scene=True, jobs=2)
    assert report.exit_code == 0, [(p.prim, p.issues) for p in report.prims]
    return output


def load(fractured, name, variant, **ball):
    stage = sim_helpers.open_variant(fractured, f"/World/{name}", variant)
    prop, state = sim_helpers.load_prop(stage, f"/World/{name}", **ball)
    assert_earth_gravity(prop)
    return prop, state


def require_mujoco():
    pytest.importorskip("mujoco", reason="MuJoCo is not installed: pip install -e '.[sim]' (make test does)")


def assert_earth_gravity(prop):
    """The PhysicsScene's Earth gravity (981 in the stage's centimetres) reached Newton, converted to metres."""
    np.testing.assert_allclose(prop.gravity, [0, -9.81 / prop.meters_per_unit, 0], rtol=1e-6)


def assert_rests(run, label, record_property):
    record_property("max_displacement_m", run.max_displacement)
    record_property("max_speed_m_s", run.max_speed)
    record_property("sim_wall_s", run.wall_time)
    print(f"{label}: max displacement {run.max_displacement * 1e3:.3f} mm, max speed {run.max_speed:.4f} m/s, "
          f"peak bond load {run.peak_load.max(initial=0):.3f} of its limit, {run.wall_time:.1f} s")
    assert run.max_displacement < MAX_REST_DISPLACEMENT, label
    assert run.max_speed < MAX_REST_SPEED, label
    assert not run.broken, f"{label}: bonds broke at rest: {run.broken}"


def variants(known: dict[tuple[str, int], str]) -> list:
    """(name, seed) of every prop and seed, those in `known` expected to fail (strict: a fix shows as a pass)."""
    return [pytest.param(name, seed, marks=pytest.mark.xfail(strict=True, reason=known[(name, seed)]))
            if (name, seed) in known else (name, seed) for name in PROPS for seed in SEEDS]


# Open (README, "Measured in Newton"): a creature whose legs break mid-shaft hangs its feet on chains of two joints,
# and the whole prop slides at a steady speed proportional to the step (XPBD leaves the feet a residual slip each
# step). Over seeds 0-5 of the four props (samples/rest_survey.py) it is the only one of 24 `impacts` variants; with
# `physics` the creature's seed_0 (`volume-impacts`: a hind leg in three, the foot on two joints) creeps too.
AT_REST_KNOWN = {("Creature", 0): "XPBD joint chains: the creature's seed_0 creeps 2.60 mm in 1 s (Newton 1.8: 1.99)",
                 ("Creature", 1): "XPBD joint chains: the creature's seed_1 creeps 1.42 mm in 1 s (Newton 1.8: 1.13)"}
# The bonds are a tree whose joints hold whole cuts (collection.joint_tree), so a hit breaks one only where the load
# across a whole cut passes its limit (before 0.5.0 a joint per bond broke small bonds in cycles, which took a
# cycle's strain whatever their area). Over seeds 0-5 of the four props the ball breaks 20 of 24 `physics` variants
# from above and 21 from the side, 22 from one or the other (Newton 1.9; 1.8: 21); the hourglass's seed 4 and the
# mug's seed 1 hold.
BALL_ABOVE_KNOWN = {("Hourglass", 0): "from above the ball loads the hourglass's neck in compression: peak 0.53",
                    ("Mug", 1): "the mug's seed_1 keeps 0.83 of its mass in one fragment: peak load 0.23"}
# From the side the hourglass's seed_0 neck reached 0.97 of its limit in Newton 1.8 and breaks in 1.9 (peak 1.03).
BALL_SIDE_KNOWN = {("Mug", 1): "the ball knocks the mug's seed_1 (0.83 of it one fragment) away whole"}


@pytest.mark.parametrize(("name", "seed"), variants(AT_REST_KNOWN))
def test_seed_variant_stands_whole_at_rest(fractured, name, seed, record_property):
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    prop, state = load(fractured, name, f"seed_{seed}")
    pairs = np.array([[prop.model.joint_parent.numpy()[j], prop.model.joint_child.numpy()[j]]
                      for j in prop.bond_joints]).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(prop.model.body_count,) * 2)
    labels = connected_components(graph, directed=False)[1]
    assert len(prop.bodies) >= 2 and len(set(labels[prop.bodies])) == 1  # the bonds hold every fragment
    assert_rests(sim_helpers.simulate(prop, state, REST_SECONDS), f"{name} seed_{seed}", record_property)


# Newton's own XPBD settings (2 iterations) are soft: at rest the props sag and creep by some millimetres. What this
# guards is that they do not explode: before the bonds became a tree (collection.joint_tree) the cyclic bond graphs
# flew apart at these settings in 11 of 24 `impacts` variants of seeds 0-5 (3 cm to 16 m, up to 12 bonds broken).
STOCK_MAX_DISPLACEMENT = 0.01  # m


@pytest.mark.parametrize(("name", "seed"), variants({}))
def test_seed_variant_holds_together_with_newtons_own_solver_settings(fractured, name, seed):
    prop, state = load(fractured, name, f"seed_{seed}")
    run = sim_helpers.simulate(prop, state, REST_SECONDS, stock=True)
    print(f"{name} seed_{seed}, Newton's XPBD settings: max displacement {run.max_displacement * 1e3:.3f} mm, "
          f"peak bond load {run.peak_load.max(initial=0):.3f} of its limit")
    assert not run.broken and run.max_displacement < STOCK_MAX_DISPLACEMENT


@pytest.mark.parametrize("name", PROPS)
def test_intact_variant_rests(fractured, name, record_property):
    prop, state = load(fractured, name, "intact")
    assert len(prop.bodies) == 1 and not prop.bonds  # the tagged prim itself is the one rigid body
    assert_rests(sim_helpers.simulate(prop, state, REST_SECONDS), f"{name} intact", record_property)


def test_the_simulated_copy_is_the_prop_in_si_units(fractured):
    """`si_stage` (Newton takes metres: see tests/sim_helpers.py) rescales every length, inertia, joint frame
    and break limit of the centimetre stage, and leaves masses (kilogramsPerUnit = 1) and rotations alone."""
    from pxr import Usd, UsdGeom, UsdPhysics

    stage = sim_helpers.open_variant(fractured, "/World/Creature", "seed_1")
    si = sim_helpers.si_stage(stage)
    s = UsdGeom.GetStageMetersPerUnit(stage)
    assert s == 0.01 and UsdGeom.GetStageMetersPerUnit(si) == 1 and UsdPhysics.GetStageKilogramsPerUnit(si) == 1
    for bounds, si_bounds in zip(sim_helpers.collider_bounds(stage, "/World/Creature"),
                                 sim_helpers.collider_bounds(si, "/World/Creature")):
        np.testing.assert_allclose(si_bounds, bounds * s, rtol=1e-6, atol=1e-7)
    bodies = [p for p in Usd.PrimRange(stage.GetPrimAtPath("/World/Creature")) if p.HasAPI(UsdPhysics.MassAPI)]
    assert len(bodies) == 8
    for prim in bodies:
        cm, m = UsdPhysics.MassAPI(prim), UsdPhysics.MassAPI(si.GetPrimAtPath(prim.GetPath()))
        assert m.GetMassAttr().Get() == cm.GetMassAttr().Get()
        np.testing.assert_allclose(m.GetCenterOfMassAttr().Get(), np.array(cm.GetCenterOfMassAttr().Get()) * s,
                                   rtol=1e-6)
        np.testing.assert_allclose(m.GetDiagonalInertiaAttr().Get(),
                                   np.array(cm.GetDiagonalInertiaAttr().Get()) * s**2, rtol=1e-6)
        assert m.GetPrincipalAxesAttr().Get() == cm.GetPrincipalAxesAttr().Get()
    bonds, si_bonds = sim_helpers.read_bonds(stage, "/World/Creature"), sim_helpers.read_bonds(si, "/World/Creature")
    assert [(b.path, b.body0, b.body1) for b in bonds] == [(b.path, b.body0, b.body1) for b in si_bonds]
    for bond, si_bond in zip(bonds, si_bonds):
        np.testing.assert_allclose(si_bond.pose0[0], np.array(bond.pose0[0]) * s, rtol=1e-6)
        assert si_bond.pose1[1] == bond.pose1[1]
        np.testing.assert_allclose([si_bond.break_force, si_bond.break_torque],
                                   [bond.break_force * s, bond.break_torque * s**2], rtol=1e-6)
    gravity = UsdPhysics.Scene(si.GetPrimAtPath("/PhysicsScene")).GetGravityMagnitudeAttr().Get()
    assert gravity == pytest.approx(9.81, rel=1e-6)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("name", PROPS)
def test_every_hull_resting_on_the_ground_gets_a_contact_patch(fractured, name, seed):
    """At the start, every hull with a face of 1 cm^2 or more on the ground plane touches it at 3 or more contact
    points, not at one (a foot balanced on one point rocks and walks; Newton merges the contacts of a face a few
    mm wide, like the mug's 0.004 cm^2 slivers, into one by design). Fed the centimetre stage unconverted, Newton 1.8
    gave the creature's seed_1 feet one point each at the prop's place in the scene, and it crept 1.04 mm."""
    import newton
    from scipy.spatial import ConvexHull

    prop, state = load(fractured, name, f"seed_{seed}")
    model = prop.model
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    pipeline.collide(state, contacts)
    count = int(contacts.rigid_contact_count.numpy()[0])
    pairs = np.stack([contacts.rigid_contact_shape0.numpy()[:count], contacts.rigid_contact_shape1.numpy()[:count]])
    ground = int(np.flatnonzero(model.shape_body.numpy() == -1)[0])
    on_ground = pairs[:, (pairs == ground).any(axis=0)]
    hulls = np.where(on_ground[0] == ground, on_ground[1], on_ground[0])  # the other shape of each ground contact
    assert len(hulls)
    lowest = {}
    body_q = state.body_q.numpy()
    for shape in np.flatnonzero(model.shape_type.numpy() == newton.GeoType.CONVEX_MESH):
        body = model.shape_body.numpy()[shape]
        if body not in prop.bodies:
            continue
        points = model.shape_source[shape].vertices * model.shape_scale.numpy()[shape]
        local = sim_helpers._rotate(model.shape_transform.numpy()[shape:shape + 1, 3:], points[None])[0]
        local = local + model.shape_transform.numpy()[shape, :3]
        world = sim_helpers._rotate(body_q[body:body + 1, 3:], local[None])[0] + body_q[body, :3]
        lowest[shape] = world
    up = int(model.up_axis)
    floor = min(world[:, up].min() for world in lowest.values())
    resting = []
    for shape, world in lowest.items():  # hulls with a face of 1 cm^2 or more on the floor (model units: metres)
        face = np.delete(world[world[:, up] - floor < 1e-6], up, axis=1)
        if len(face) >= 3 and ConvexHull(face).volume >= 1e-4:
            resting.append(shape)
    assert resting
    for shape in resting:
        assert np.count_nonzero(hulls == shape) >= 3, (name, seed, model.shape_label[shape])


def ball_radius(fractured, name):
    return sim_helpers.ball_radius(fractured, f"/World/{name}")


def hit(fractured, name, seed, ball_from, record_property, engine="xpbd"):
    prop, run = sim_helpers.hit(fractured, f"/World/{name}", f"seed_{seed}", ball_from, engine=engine)
    assert_earth_gravity(prop)
    record_property("bonds_broken", len(run.broken))
    record_property("sim_wall_s", run.wall_time)
    print(f"{name} seed_{seed}: ball of {prop.model.body_mass.numpy()[prop.ball]:.2f} kg from {ball_from} broke "
          f"{len(run.broken)} of {len(prop.bonds)} bonds, peak load {run.peak_load.max():.3f}, {run.wall_time:.1f} s")
    assert run.broken, f"{name} seed_{seed}: no bond broke (peak load {run.peak_load.max():.3f} of the limit)"
    assert sim_helpers.came_apart(run)


@pytest.mark.parametrize(("name", "seed"), variants(BALL_ABOVE_KNOWN))
def test_heavy_ball_from_above_breaks_bonds_at_their_authored_limits(fractured, name, seed, record_property):
    hit(fractured, name, seed, "above", record_property)


@pytest.mark.parametrize(("name", "seed"), variants(BALL_SIDE_KNOWN))
def test_heavy_ball_from_the_side_breaks_bonds_at_their_authored_limits(fractured, name, seed, record_property):
    hit(fractured, name, seed, "side", record_property)


def test_bonds_as_strong_as_the_ball_hold(fractured):
    """The same drop on the table (which breaks 6 of its 7 bonds) with every authored limit raised 1000-fold breaks
    nothing: bonds break because the solver's wrench passed the limit read from the file, not because they were
    struck."""
    name = "Table"
    prop, state = load(fractured, name, "seed_0", ball_radius=ball_radius(fractured, name),
                       ball_density=BALL_DENSITY, ball_speed=BALL_SPEED)
    prop.bonds = [sim_helpers.Bond(b.path, b.body0, b.body1, b.pose0, b.pose1, b.break_force * 1e3,
                                   b.break_torque * 1e3) for b in prop.bonds]
    run = sim_helpers.simulate(prop, state, BALL_SECONDS)
    assert not run.broken and 0 < run.peak_load.max() < 1


def test_bond_wrenches_are_newtons_own_report_per_joint(fractured):
    """The per-joint wrenches `bond_wrenches` reads, summed per child body, equal XPBD's public BODY_PARENT_F."""
    import newton

    prop, state = load(fractured, "Mug", "seed_0", ball_radius=ball_radius(fractured, "Mug"),
                       ball_density=BALL_DENSITY, ball_speed=BALL_SPEED)
    model = prop.model
    solver = sim_helpers.make_solver(model)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    following = model.state()
    for _ in range(30):  # until the ball loads the bonds
        pipeline.collide(state, contacts)
        solver.step(state, following, None, contacts, 1 / 1200)
        state, following = following, state
    public = solver.observables(kinds={solver.ObservableKind.BODY_PARENT_F})
    after = []
    for reading in (None, sim_helpers.bond_wrenches(solver)):  # the same step twice, from copies of one state
        before, result = model.state(), model.state()
        before.body_q.assign(state.body_q)
        before.body_qd.assign(state.body_qd)
        pipeline.collide(before, contacts)
        if reading is None:
            solver.step(before, result, None, contacts, 1 / 1200, observables=public)
        else:
            with reading as per_joint:
                solver.step(before, result, None, contacts, 1 / 1200, observables=per_joint)
        after.append(result)
    np.testing.assert_array_equal(after[0].body_q.numpy(), after[1].body_q.numpy())
    summed = np.zeros((model.body_count, 6))
    np.add.at(summed, model.joint_child.numpy(), per_joint.body_parent_f.numpy())
    expected = public.body_parent_f.numpy()
    assert np.abs(expected[prop.bodies]).max() > 0
    np.testing.assert_allclose(summed, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())


def test_newtons_usd_importer_and_the_authored_bonds(fractured):
    """What Newton 1.9's own USD import does with the mug's bonds (a tree over its fragments), as the README states
    it: as authored (MjcEqualityWeldAPI on each), loop joints at the authored frames plus MuJoCo welds with the
    authored softness, which `finalize` and SolverMuJoCo take as they are; without that schema, orphans."""
    import newton
    from newton import JointType
    from pxr import Usd, UsdPhysics

    from usdfrac.author import MJC_PRIORITY, MJC_SOLREF, MJC_WELD_API, MJC_WELD_SOLIMP

    require_mujoco()
    prim = "/World/Mug"
    stage = sim_helpers.open_variant(fractured, prim, "seed_0")
    bonds = sim_helpers.read_bonds(stage, prim)
    assert len(bonds) == 7  # a tree over the 8 fragments (collection.joint_tree)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        builder = newton.ModelBuilder()
        newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
        builder.add_usd(stage, apply_up_axis_from_stage=True)
        model = builder.finalize(device="cpu")
        solver = newton.solvers.SolverMuJoCo(model, use_mujoco_cpu=True)
    # Nothing authored is deprecated or ignored: MuJoCo 4.1 dropped per-geom solmix, which the hulls authored up to
    # 0.8.1 (Newton 1.9 warned that it ignored it, and a creature's light feet sank into the ground's softness).
    assert not [str(w.message) for w in caught if issubclass(w.category, newton.NewtonDeprecationWarning)]
    # Every geom is a hull of the prop (no ground here): each contact takes its solref, over the scene's.
    np.testing.assert_array_equal(solver.mj_model.geom_priority, MJC_PRIORITY)
    np.testing.assert_allclose(solver.mj_model.geom_solref, [MJC_SOLREF] * solver.mj_model.ngeom)
    types = model.joint_type.numpy()
    fixed = np.flatnonzero(types == JointType.FIXED)
    assert len(fixed) == len(bonds) and np.count_nonzero(types == JointType.FREE) == 8
    # The loop joint holds the anchor (localPos1 on body1) where body0's frame has it (localPos0).
    child_frames = {builder.joint_label[j]: model.joint_X_c.numpy()[j][:3] for j in fixed}
    for bond in bonds:
        np.testing.assert_allclose(child_frames[bond.path], bond.pose1[0], atol=1e-4)
    welds = np.flatnonzero(solver.mjc_eq_to_newton_eq.numpy()[0] >= 0)
    assert len(welds) == len(bonds)
    np.testing.assert_allclose(solver.mj_model.eq_solref[welds], [MJC_SOLREF] * len(bonds))
    np.testing.assert_allclose(solver.mj_model.eq_solimp[welds], [MJC_WELD_SOLIMP] * len(bonds), rtol=1e-6)
    # Bare PhysicsFixedJoints (usdfrac before 0.8.0): orphan joints, which finalize refuses.
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for bond in bonds:
            stage.GetPrimAtPath(bond.path).RemoveAppliedSchema(MJC_WELD_API)
    builder = newton.ModelBuilder()
    builder.add_usd(stage, apply_up_axis_from_stage=True)
    with pytest.raises(ValueError, match="not belonging to any articulation"):
        builder.finalize(device="cpu")
    # Without excludeFromArticulation, under an articulation root, the importer makes the bonds an articulation
    # tree, which wants every body0 the parent from one root; bonds name their lower group body0, so some point the
    # other way and it refuses them.
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        UsdPhysics.ArticulationRootAPI.Apply(stage.GetPrimAtPath(f"{prim}/Fracture"))
        for bond in bonds:
            UsdPhysics.Joint(stage.GetPrimAtPath(bond.path)).GetExcludeFromArticulationAttr().Set(False)
    with pytest.raises(ValueError, match="Reversed joints are not supported"):
        newton.ModelBuilder().add_usd(stage, apply_up_axis_from_stage=True)


# Newton's SolverMuJoCo (MuJoCo's C solver; newton[sim]'s mujoco packages, in usdfrac's `sim` extra). Its welds and
# contacts are soft, mass-normalised springs: at MuJoCo's default softness (0.02 s) a heavy group held on a light one
# sags by the load's acceleration on the light one times 0.02 s squared, and the table's seed_0 flew 0.64 m apart
# at rest (the hourglass's and creature's seed_0 0.49 m). The bonds and colliders author MuJoCo's schema with the
# stiffest softness the step allows (author.MJC_SOLREF, MJC_WELD_SOLIMP).
MUJOCO_BALL_SIDE_KNOWN = {("Mug", 1): "from the side the ball knocks the mug's seed_1 (0.83 of it one fragment) away "
                                      "whole: peak load 0.35"}


def load_in_mujoco(fractured, name, variant):
    require_mujoco()
    prop, state = sim_helpers.load_prop(sim_helpers.open_variant(fractured, f"/World/{name}", variant),
                                        f"/World/{name}", mujoco=True)
    assert_earth_gravity(prop)
    return prop, state


@pytest.mark.parametrize(("name", "seed"), variants({}))
def test_seed_variant_stands_whole_at_rest_in_newtons_mujoco_solver(fractured, name, seed, record_property):
    prop, state = load_in_mujoco(fractured, name, f"seed_{seed}")
    run = sim_helpers.simulate_in_mujoco(prop, state, REST_SECONDS)
    assert_rests(run, f"{name} seed_{seed} in MuJoCo", record_property)
    assert 0 < run.peak_load.max() < 0.5  # the welds carry the prop


@pytest.mark.parametrize("name", PROPS)
def test_intact_variant_rests_in_newtons_mujoco_solver(fractured, name, record_property):
    prop, state = load_in_mujoco(fractured, name, "intact")
    assert_rests(sim_helpers.simulate_in_mujoco(prop, state, REST_SECONDS), f"{name} intact in MuJoCo",
                 record_property)


def test_at_mujocos_default_softness_the_table_comes_apart_at_rest(fractured):
    """The authored softness is what holds the table's seed_0 in MuJoCo: with the bonds' and colliders' mjc:solref
    and mjc:solimp blocked (MuJoCo's 0.02 s and 0.9-0.95), the top sinks on its cut legs and the prop moves
    centimetres in its second at rest."""
    from pxr import Usd

    require_mujoco()
    stage = sim_helpers.open_variant(fractured, "/World/Table", "seed_0")
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for prim in Usd.PrimRange(stage.GetPrimAtPath("/World/Table")):
            for name in ("mjc:solref", "mjc:solimp"):
                if prim.HasAttribute(name):
                    prim.GetAttribute(name).Block()
    prop, state = sim_helpers.load_prop(stage, "/World/Table", mujoco=True)
    run = sim_helpers.simulate_in_mujoco(prop, state, REST_SECONDS)
    print(f"Table seed_0 at MuJoCo's default softness: {run.max_displacement * 1e3:.1f} mm")
    assert run.max_displacement > 10 * MAX_REST_DISPLACEMENT


@pytest.mark.parametrize(("name", "seed"), variants({}))
def test_heavy_ball_from_above_breaks_bonds_in_newtons_mujoco_solver(fractured, name, seed, record_property):
    require_mujoco()
    hit(fractured, name, seed, "above", record_property, engine="mujoco")


@pytest.mark.parametrize(("name", "seed"), variants(MUJOCO_BALL_SIDE_KNOWN))
def test_heavy_ball_from_the_side_breaks_bonds_in_newtons_mujoco_solver(fractured, name, seed, record_property):
    require_mujoco()
    hit(fractured, name, seed, "side", record_property, engine="mujoco")


@pytest.mark.slow  # ~50 s: MuJoCo Warp compiles its kernels for the CPU
def test_the_table_rests_and_breaks_in_mujoco_warp_on_the_cpu(fractured, record_property):
    """The same with MuJoCo Warp (SolverMuJoCo's default backend) on the CPU: the numbers of the C solver's."""
    prop, state = load_in_mujoco(fractured, "Table", "seed_0")
    run = sim_helpers.simulate_in_mujoco(prop, state, REST_SECONDS, warp=True)
    assert_rests(run, "Table seed_0 in MuJoCo Warp", record_property)
    hit(fractured, "Table", 0, "above", record_property, engine="mujoco-warp")


def test_newtons_own_palletizer_crate_rests_whole_and_as_fragments(tmp_path):
    """NVIDIA Newton's palletizer scene, as shipped in its package: crate_0 is a rigid body of 12 kg holding one
    collider Cube. Tagged, fractured and loaded back into Newton with the rest of the scene, its fragments weigh the
    12 kg together and stand whole at rest beside the still (kinematic, disabled) empty body of the crate itself;
    before, that body fell through the ground at 9.8 m/s in the seed variant."""
    from pathlib import Path

    import newton
    import usdfrac
    from usdfrac.author import tag

    scene = Path(newton.__file__).parent / "examples/assets/palletizer_scene.usda"
    tagged = tmp_path / "palletizer.usda"
    prim = "/pick_scene/PickBoxes/crate_0"
    tag(str(scene), [prim], output=str(tagged), cell_count=16, group_count=4, seeds=[0], clustering="impacts")
    output = tmp_path / "palletizer.fractured.usda"
    report = usdfrac.process(str(tagged), output=str(output), physics_scene=True, cache=False)
    assert report.exit_code == 0 and {i.code for i in report.all_issues} == {"source-rigid-body"}, report.to_json()
    for variant in ("intact", "seed_0"):
        prop, state = sim_helpers.load_prop(sim_helpers.open_variant(str(output), prim, variant), prim)
        masses = prop.model.body_mass.numpy()
        fragments = [b for b in prop.bodies if "/Fracture/Group_" in prop.model.body_label[b]]
        assert len(fragments) == (4 if variant == "seed_0" else 0)
        assert masses[fragments or prop.bodies].sum() == pytest.approx(12.0, rel=1e-5)
        run = sim_helpers.simulate(prop, state, REST_SECONDS)
        print(f"palletizer crate_0 {variant}: max displacement {run.max_displacement * 1e3:.3f} mm")
        assert run.max_displacement < MAX_REST_DISPLACEMENT and run.max_speed < MAX_REST_SPEED and not run.broken


@pytest.mark.slow  # ~70 s: the drone's fracture at the default 64 cells, and 1 s of XPBD for 8 bodies
def test_newtons_crazyflie_stands_whole_at_rest(tmp_path):
    """NVIDIA Newton's crazyflie, its body tagged: its four motors are shells of their own 9e-5 m (8.4e-4 of its
    size) from the frame, where no face of either lies wholly within the gap (the motors' long sides run past their
    mounts). Unbonded, their hulls overlapped the frame's and the seed variant flew apart at rest (58-211 mm per
    fragment in 1 s); bridged by pillars (`usdfrac.repair._pillars`), the drone is one solid and rests."""
    from pathlib import Path

    import newton
    import usdfrac
    from usdfrac.author import tag

    scene = Path(newton.__file__).parent / "examples/assets/crazyflie.usd"
    tagged, output, prim = tmp_path / "crazyflie.usda", tmp_path / "crazyflie.fractured.usda", "/root/body"
    tag(str(scene), [prim], output=str(tagged), seeds=[0])
    assert usdfrac.process(str(tagged), output=str(output), physics_scene=True, cache=False).exit_code == 0
    prop, state = sim_helpers.load_prop(sim_helpers.open_variant(str(output), prim, "seed_0"), prim)
    run = sim_helpers.simulate(prop, state, REST_SECONDS)
    assert run.max_displacement < MAX_REST_DISPLACEMENT and run.max_speed < MAX_REST_SPEED and not run.broken


def test_newtons_cube_cylinder_bottle_weighs_what_newton_gives_its_source(tmp_path):
    """Newton's own test asset cube_cylinder: a bottle whose density (800 kg/m^3) is its collider's bound physics
    material's. Newton gives the source body 1.2 kg; the intact variant and the fragments weighed 1.5 kg
    (usdfrac's 1,000 kg/m^3) until the material's density was read."""
    from pathlib import Path

    import newton
    import usdfrac
    from pxr import Usd
    from usdfrac.author import tag

    scene = Path(newton.__file__).parent / "tests/assets/cube_cylinder.usda"
    tagged, output, prim = tmp_path / "cube_cylinder.usda", tmp_path / "fractured.usda", "/World/Cylinder_dynamic"
    source, _ = sim_helpers.load_prop(Usd.Stage.Open(str(scene)), prim)
    expected = float(source.model.body_mass.numpy()[source.bodies].sum())
    assert expected == pytest.approx(1.2, rel=1e-3)
    tag(str(scene), [prim], output=str(tagged), seeds=[0], cell_count=12, group_count=3, clustering="impacts")
    assert usdfrac.process(str(tagged), output=str(output), cache=False).exit_code == 0
    for variant in ("intact", "seed_0"):
        prop, _ = sim_helpers.load_prop(sim_helpers.open_variant(str(output), prim, variant), prim)
        masses = prop.model.body_mass.numpy()[prop.bodies]
        # seed_0: 3 fragments. Newton 1.9 on OpenUSD 26.11 skips the source body that the variant disables (1.8
        # loaded it too, kept still by the variant's kinematicEnabled: author.STILL_BODY)
        assert len(prop.bodies) == (1 if variant == "intact" else 3)
        assert masses.sum() == pytest.approx(expected, rel=1e-5)


def _ant_link_drift(scene, link: str, variant: str, engine: str = "xpbd") -> tuple[float, float, np.ndarray]:
    """Newton's importer on the ant with `variant` selected on `link`, as a user calls it (Newton 1.8 needed
    bodies_follow_joint_ordering=False: by default it dropped the bodies that an excludeFromArticulation joint
    alone ties to an articulation's link, and made that joint's other end the world; 1.9 keeps them), 1 s of XPBD
    (or with `engine` "mujoco" SolverMuJoCo) on a ground plane. Returns how far any fragment moved relative to its
    link (m), how far the torso fell, and the final body poses (all finite or not)."""
    import newton
    import warp as wp

    stage = sim_helpers.open_variant(str(scene), link, variant)
    builder = newton.ModelBuilder()
    if engine == "mujoco":
        newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
    builder.add_usd(stage, apply_up_axis_from_stage=True)
    builder.add_ground_plane()
    model = builder.finalize(device="cpu")
    state, after = model.state(), model.state()
    newton.eval_fk(model, model.joint_q, model.joint_qd, state)
    start = state.body_q.numpy().copy()
    control = model.control()
    if engine == "mujoco":
        solver, pipeline, contacts = newton.solvers.SolverMuJoCo(model, use_mujoco_cpu=True), None, None
    else:
        solver, pipeline = sim_helpers.make_solver(model), newton.CollisionPipeline(model)
        contacts = pipeline.contacts()
    for _ in range(1200):
        state.clear_forces()
        if pipeline is not None:
            pipeline.collide(state, contacts)
        solver.step(state, after, control, contacts, 1.0 / 1200.0)
        state, after = after, state
    end = state.body_q.numpy()
    labels = list(model.body_label)

    def relative(poses, body, to):
        frame = wp.transform_inverse(wp.transform(wp.vec3(*poses[to, :3]), wp.quat(*poses[to, 3:])))
        return np.array(wp.transform_point(frame, wp.vec3(*poses[body, :3])))

    drift = max((np.linalg.norm(relative(end, b, labels.index(link)) - relative(start, b, labels.index(link)))
                 for b, label in enumerate(labels) if label.startswith(link + "/Fracture/")), default=0.0)
    torso = labels.index("/ant/torso")
    return float(drift), float(start[torso, 2] - end[torso, 2]), end


@pytest.mark.slow  # ~65 s: Newton compiles its articulation kernels, 2 s of XPBD and 2 s of MuJoCo for the ant
def test_newtons_ant_with_a_fractured_leg_stands_on_it(tmp_path):
    """NVIDIA Newton's ant, its front left leg (a rigid body that two revolute joints name) tagged. Before, the seed
    variant kept the leg still (disabled, kinematic) and Newton's importer refused the scene ("both bodies
    unresolved" for the knee). Now the fragment at the hip joint is the leg's body and the other fragments hang on
    their bonds: the ant falls and lands as the intact one does, its leg whole."""
    import importlib.util
    from pathlib import Path

    import newton
    import usdfrac
    from pxr import Usd, UsdPhysics
    from usdfrac.author import tag

    scene = Path(newton.__file__).parent / "examples/assets/ant.usda"
    link = "/ant/front_left_leg"
    tagged = tmp_path / "ant.usda"
    tag(str(scene), [link], output=str(tagged), cell_count=16, group_count=4, seeds=[0], clustering="impacts")
    output = tmp_path / "ant.fractured.usda"
    report = usdfrac.process(str(tagged), output=str(output), cache=False)
    assert report.exit_code == 0 and [i.code for i in report.all_issues] == ["source-rigid-body"], report.to_json()
    stage = Usd.Stage.Open(str(output))
    stage.GetPrimAtPath(link).GetVariantSets().SetSelection("fracture", "seed_0")
    parsed = UsdPhysics.UsdPhysicsLoadStageFromPrimRange(stage, ["/ant"])
    bodies = [str(path) for kind, (paths, _) in parsed.items() if kind == UsdPhysics.ObjectType.RigidBody
              for path in paths]
    assert link in bodies and sum(path.startswith(link + "/Fracture/Group_") for path in bodies) == 3
    engines = ("xpbd", "mujoco") if importlib.util.find_spec("mujoco") else ("xpbd",)
    for engine in engines:  # and the same in Newton's SolverMuJoCo, where installed
        falls = {}
        for variant in ("intact", "seed_0"):
            drift, falls[variant], poses = _ant_link_drift(output, link, variant, engine)
            print(f"ant {variant} ({engine}): fragments moved {drift * 1e3:.3f} mm against the leg, the torso fell "
                  f"{falls[variant] * 1e3:.1f} mm")
            assert np.isfinite(poses).all() and drift < 1e-4
        assert falls["seed_0"] == pytest.approx(falls["intact"], abs=0.005)
